//! The COLMAP baseline stage against a stand-in `colmap` executable (a shell script with
//! COLMAP's subcommands and output layout): the plumbing, the text-model reading, the
//! failure accounting and the not-installed error, without COLMAP itself.

use crate::common;
use common::*;
use ott3r_stages::io::image::{encode_png, PngPixels};

/// Registers every image but the last with its exact pose: camera k sits at (k, 0, 0) with
/// the identity rotation, so world-to-camera is t = (-k, 0, 0). `FAKE_COLMAP_FAIL=1` makes the
/// mapper fail.
const FAKE: &str = r##"#!/bin/sh
cmd=$1; shift
arg() { key=$1; shift; while [ $# -gt 0 ]; do [ "$1" = "$key" ] && { echo "$2"; return; }; shift; done; }
case $cmd in
  feature_extractor) touch "$(arg --database_path "$@")" ;;
  exhaustive_matcher) ;;
  mapper)
    [ "$FAKE_COLMAP_FAIL" = 1 ] && { echo "mapper: no good initial image pair" >&2; exit 1; }
    out=$(arg --output_path "$@"); mkdir -p "$out/0"; ls "$(arg --image_path "$@")" | sort | sed '$d' > "$out/0/names" ;;
  model_converter)
    in=$(arg --input_path "$@"); out=$(arg --output_path "$@")
    : > "$out/cameras.txt"; : > "$out/points3D.txt"
    { echo "# fake"; i=0; while read -r n; do k=$(echo "$n" | cut -c1-3 | sed 's/^0*//'); k=${k:-0}
        i=$((i+1)); echo "$i 1 0 0 0 -$k 0 0 1 $n"; echo; done < "$in/names"; } > "$out/images.txt" ;;
  *) echo "unknown command $cmd" >&2; exit 2 ;;
esac
"##;

fn setup(dir: &std::path::Path, binary: &str) {
    let mut csv = String::from("image,scene,dataset,split,frame,pose\n");
    for k in 0..4 {
        let px: Vec<u8> = (0..28 * 28 * 3).map(|i| (i * 7 + k * 31) as u8).collect();
        std::fs::write(
            dir.join(format!("f{k}.png")),
            encode_png(28, 28, PngPixels::Rgb8(&px)).unwrap(),
        )
        .unwrap();
        csv += &format!("f{k}.png,s,d,test,{k},1 0 0 {k} 0 1 0 0 0 0 1 0\n");
    }
    std::fs::write(dir.join("m.csv"), csv).unwrap();
    let fake = dir.join("fake-colmap");
    std::fs::write(&fake, FAKE).unwrap();
    let mut perm = std::fs::metadata(&fake).unwrap().permissions();
    std::os::unix::fs::PermissionsExt::set_mode(&mut perm, 0o755);
    std::fs::set_permissions(&fake, perm).unwrap();
    std::fs::write(
        dir.join("r.yaml"),
        format!(
            "name: colmap-test\nworkdir: work\nstages:\n  ingest: {{kind: ingest, inputs: {{manifest: ./m.csv}}}}\n  sample: {{kind: sample, inputs: {{manifest: ingest}}, with: {{strategy: temporal, views: 4, max_samples: 1}}}}\n  colmap: {{kind: colmap, inputs: {{samples: sample, ground_truth: ingest}}, with: {{binary: {binary}}}}}\n"
        ),
    )
    .unwrap();
}

#[test]
fn colmap_baseline_scores_registered_views_and_counts_the_rest_as_failures() {
    let d = tempfile::tempdir().unwrap();
    setup(d.path(), "./fake-colmap");
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let q = ok(ott3r(d.path(), &["query", "r.yaml", "SELECT views, registered, rra30, rta30, rot_err_median_deg < 0.0001 AS exact, status, seconds >= 0 AS timed FROM colmap", "--format", "csv"]));
    // 3 of 4 views registered exactly: the 3 of 6 pairs among them are right (errors at the
    // acos rounding floor, ~1e-6 degrees), the 3 with the unregistered view wrong.
    assert_eq!(
        q, "views,registered,rra30,rta30,exact,status,timed\n4,3,50.0,50.0,true,ok,true\n",
        "{q}"
    );
    // eval's columns and COLMAP's own, as the reference declares them.
    assert_eq!(assert_outputs_as_declared(&d.path().join("r.yaml"), &[]), 4);

    // A failed mapper is a failed reconstruction, not a failed stage.
    let o = ott3r_env(
        d.path(),
        &["run", "r.yaml", "--force"],
        &[("FAKE_COLMAP_FAIL", "1")],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let q = ok(ott3r(d.path(), &["query", "r.yaml", "SELECT registered, rra30, status LIKE '%mapper%failed%no good initial image pair%' AS why FROM colmap", "--format", "csv"]));
    assert_eq!(q, "registered,rra30,why\n0,0.0,true\n", "{q}");
}

#[test]
fn a_missing_colmap_binary_is_a_clear_error() {
    let d = tempfile::tempdir().unwrap();
    setup(d.path(), "/nonexistent/colmap");
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("is not installed") && stderr(&o).contains("apt install colmap"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn missing_skip_runs_without_colmap_and_says_so() {
    let d = tempfile::tempdir().unwrap();
    setup(d.path(), "no-such-colmap-on-path, missing: skip");
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("is not installed: skipped"),
        "{}",
        stderr(&o)
    );
    let q = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "SELECT count(*) AS n FROM colmap",
            "--format",
            "csv",
        ],
    ));
    assert_eq!(q, "n\n0\n");
}
