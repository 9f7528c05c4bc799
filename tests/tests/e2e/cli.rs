//! End-to-end: the `ott3r` CLI on recipes of `command` stages.

use crate::common;
use common::*;

#[test]
fn first_run_runs_everything_second_run_nothing() {
    let (d, _) = recipe_dir(CHAIN);
    let first = ok(ott3r(d.path(), &["run", "r.yaml", "--json"]));
    assert_eq!(ran(&first), vec!["frames", "strided", "listing"]);
    assert_eq!(parts_run(&first, "frames"), Some(4));
    let t = std::time::Instant::now();
    let second = ott3r(d.path(), &["run", "r.yaml", "--json"]);
    let secs = t.elapsed().as_secs_f64();
    assert!(
        stderr(&second).contains("nothing to do: 3 stages fresh"),
        "{}",
        stderr(&second)
    );
    assert!(ran(&ok(second)).is_empty());
    eprintln!("no-op run took {secs:.3} s");
    // The folder output's files are artifacts, listed in the dataset.
    let picked = std::fs::read_to_string(d.path().join("work/listing/files/picked.csv")).unwrap();
    assert_eq!(picked.lines().count(), 1 + 4 * 3, "{picked}");
}

#[test]
fn set_reruns_the_stage_and_downstream_only_and_status_says_why() {
    let (d, _) = recipe_dir(CHAIN);
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let out = ok(ott3r(
        d.path(),
        &["status", "r.yaml", "--set", "strided.parts=2"],
    ));
    assert!(
        out.contains("stale") && out.contains("param `parts` changed 1 -> 2"),
        "{out}"
    );
    let lines: Vec<&str> = out.lines().collect();
    assert!(
        lines[1].starts_with("frames") && lines[1].contains("fresh"),
        "{out}"
    );
    assert!(
        lines[3].starts_with("listing") && lines[3].contains("pending"),
        "{out}"
    );
    let rep = ok(ott3r(
        d.path(),
        &["run", "r.yaml", "--set", "strided.parts=2", "--json"],
    ));
    // strided now produces its rows twice, so listing changes too; frames is untouched.
    assert_eq!(ran(&rep), vec!["strided", "listing"]);
}

#[test]
fn query_returns_the_rows() {
    let (d, _) = recipe_dir(CHAIN);
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let out = ok(ott3r(
        d.path(),
        &["query", "r.yaml", "SELECT scene, count(*) AS n, max(frame) AS last FROM frames GROUP BY scene ORDER BY scene", "--format", "csv"],
    ));
    assert_eq!(
        out,
        "scene,n,last\nscene0,30,29\nscene1,30,29\nscene2,30,29\nscene3,30,29\n"
    );
    let out = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "SELECT frame FROM \"strided.out\" WHERE scene = 'scene2' ORDER BY frame",
            "--format",
            "json",
        ],
    ));
    assert_eq!(out.trim(), r#"[{"frame":0},{"frame":10},{"frame":20}]"#);
    let pq = d.path().join("q.parquet");
    ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "SELECT * FROM frames",
            "--out",
            pq.to_str().unwrap(),
        ],
    ));
    assert!(std::fs::metadata(&pq).unwrap().len() > 100);
    // The table format fits the terminal: full column names, one row per block when the
    // table is wider than COLUMNS; the whole table on a pipe.
    let wide = "SELECT scene AS the_scene_of_this_frame, frame AS the_frame_number_in_its_scene, frame * 2 AS twice_the_frame_number_for_a_test FROM frames ORDER BY scene, frame LIMIT 3";
    let narrow = ok(ott3r_env(
        d.path(),
        &["query", "r.yaml", wide],
        &[("COLUMNS", "50")],
    ));
    assert!(
        narrow.starts_with("3 rows x 3 columns, one row per block")
            && narrow.contains("twice_the_frame_number_for_a_test = 2"),
        "{narrow}"
    );
    assert!(narrow.lines().all(|l| l.chars().count() <= 50), "{narrow}");
    let piped = ok(ott3r(d.path(), &["query", "r.yaml", wide]));
    assert!(
        piped.contains("twice_the_frame_number_for_a_test") && piped.contains('┌'),
        "{piped}"
    );
    // What a text format cannot hold is refused by column, not a panic (binary as JSON) or a
    // nameless error (a list as CSV).
    for (sql, format, want) in [
        (
            "SELECT frame, CAST(scene AS BINARY) AS b FROM frames",
            "json",
            "--format json: `b` (binary) cannot be written as JSON",
        ),
        (
            "SELECT scene, ARRAY_AGG(frame) AS fs FROM frames GROUP BY scene",
            "csv",
            "--format csv: `fs` (list[",
        ),
    ] {
        let bad = ott3r(d.path(), &["query", "r.yaml", sql, "--format", format]);
        assert_eq!(bad.status.code(), Some(2), "{}", stderr(&bad));
        assert!(stderr(&bad).contains(want), "{}", stderr(&bad));
    }
    let bad = ott3r(d.path(), &["query", "r.yaml", "SELECT * FROM nosuch"]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(
        stderr(&bad).contains("tables: `frames`, `frames.out`"),
        "{}",
        stderr(&bad)
    );
}

#[test]
fn flipped_byte_is_caught_and_redone() {
    let (d, _) = recipe_dir(CHAIN);
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let f = d.path().join("work/frames/out/part-00002.parquet");
    let good = std::fs::read(&f).unwrap();
    let mut bad = good.clone();
    bad[good.len() / 3] ^= 0x10;
    std::fs::write(&f, &bad).unwrap();
    let st = ok(ott3r(d.path(), &["status", "r.yaml"]));
    assert!(
        st.contains("frames/out/part-00002.parquet`: content hash mismatch"),
        "{st}"
    );
    let rep = ok(ott3r(d.path(), &["run", "r.yaml", "--json"]));
    assert_eq!(parts_run(&rep, "frames"), Some(1));
    assert_eq!(
        ran(&rep),
        vec!["frames"],
        "redone part is identical: downstream stays fresh"
    );
    assert_eq!(std::fs::read(&f).unwrap(), good);
}

#[test]
fn truncated_part_is_caught_by_a_reading_stage() {
    let (d, _) = recipe_dir(CHAIN);
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let f = d.path().join("work/frames/out/part-00001.parquet");
    let good = std::fs::read(&f).unwrap();
    std::fs::write(&f, &good[..good.len() - 7]).unwrap();
    let st = ok(ott3r(d.path(), &["status", "r.yaml"]));
    assert!(st.contains("truncated or replaced"), "{st}");
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    assert_eq!(std::fs::read(&f).unwrap(), good);
}

#[test]
fn dag_text_and_dot() {
    let (d, _) = recipe_dir(CHAIN);
    let text = ok(ott3r(d.path(), &["dag", "r.yaml"]));
    let body: Vec<&str> = text.lines().skip(1).collect();
    assert_eq!(
        body,
        vec![
            "frames [command]",
            "└── strided [command] (frames <- frames.out)",
            "    └── listing [command] (picked <- strided.out)",
        ]
    );
    let dot = ok(ott3r(d.path(), &["dag", "r.yaml", "--dot"]));
    assert!(dot.starts_with("digraph \"chain\" {"));
    assert!(
        dot.contains("\"frames\" -> \"strided\" [label=\"out -> frames\"];"),
        "{dot}"
    );
}

#[test]
fn dry_run_says_what_and_why_and_writes_nothing() {
    let (d, _) = recipe_dir(CHAIN);
    let o = ott3r(d.path(), &["run", "r.yaml", "--dry-run"]);
    let err = stderr(&o);
    ok(o);
    assert!(
        err.contains("would run `frames`: missing: never run"),
        "{err}"
    );
    assert!(
        err.contains("would run `strided`: upstream `frames` reruns first"),
        "{err}"
    );
    assert!(!d.path().join("work/frames").exists());
}

#[test]
fn clean_removes_stages_no_longer_in_the_recipe() {
    let (d, r) = recipe_dir(CHAIN);
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    // Drop `listing` from the recipe.
    let cut = CHAIN.split("  listing:").next().unwrap();
    std::fs::write(&r, cut).unwrap();
    let o = ott3r(d.path(), &["clean", "r.yaml", "--dry-run"]);
    assert!(stderr(&o).contains("would remove"), "{}", stderr(&o));
    assert!(d.path().join("work/listing").exists());
    ok(ott3r(d.path(), &["clean", "r.yaml"]));
    assert!(!d.path().join("work/listing").exists());
    assert!(d.path().join("work/strided/_stage.json").exists());
    ok(ott3r(d.path(), &["clean", "r.yaml", "--stage", "strided"]));
    assert!(!d.path().join("work/strided").exists());
    let st = ok(ott3r(d.path(), &["status", "r.yaml"]));
    assert!(st.lines().nth(2).unwrap().contains("missing"), "{st}");
}

#[test]
fn committed_recipe_schema_is_current() {
    let committed = std::fs::read_to_string(repo_root().join("schemas/recipe.schema.json"))
        .expect("schemas/recipe.schema.json exists");
    let generated = ok(ott3r(&repo_root(), &["schema"]));
    assert!(
        committed == generated,
        "schemas/recipe.schema.json is out of date: run `cargo run -- schema > schemas/recipe.schema.json`"
    );
    let v: serde_json::Value = serde_json::from_str(&generated).unwrap();
    let kinds = v["$defs"]["StageDoc"]["properties"]["kind"]["enum"]
        .as_array()
        .unwrap();
    assert!(
        kinds.iter().any(|k| k == "command") && kinds.iter().any(|k| k == "export"),
        "{kinds:?}"
    );
}

/// The recipes that need no files of the user's: `ott3r dag` (the CLI's own validation)
/// accepts them. Every recipe, domain ones included, is validated in-process by `recipes.rs`.
#[test]
fn self_contained_recipes_pass_ott3r_dag() {
    for name in ["demo.yaml", "command-example.yaml"] {
        let p = repo_root().join("recipes").join(name);
        let o = ott3r(&repo_root(), &["dag", p.to_str().unwrap()]);
        assert!(o.status.success(), "{}: {}", p.display(), stderr(&o));
    }
}

#[test]
fn bad_recipes_exit_2_with_file_line_column_and_key() {
    let (d, _) = recipe_dir("name: t\nworkdir: w\nstages:\n  a:\n    kind: command\n    with:\n      argv: [\"true\"]\n      wieghts: 1\n");
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    insta::assert_snapshot!("cli_unknown_param", stderr(&o));
    let o = ott3r(d.path(), &["status", "nosuch.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    insta::assert_snapshot!(
        "cli_missing_recipe",
        stderr(&o).replace(d.path().to_str().unwrap(), "<dir>")
    );
    let o = ott3r(d.path(), &["run", "r.yaml", "--shard", "3/2"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("need 0 <= i < n"), "{}", stderr(&o));
}

#[test]
fn a_failing_command_names_stage_and_part_and_keeps_committed_parts() {
    let text = "name: t\nworkdir: w\nstages:\n  a:\n    kind: command\n    with:\n      output: csv\n      parts: 3\n      argv: [sh, -c, \"test {part} -ne 2 || exit 7; printf 'x\\n{part}\\n' > {output}\"]\n";
    let (d, _) = recipe_dir(text);
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("error: stage `a`: part 2: `sh` failed (exit status: 7)"),
        "{}",
        stderr(&o)
    );
    let st = ok(ott3r(d.path(), &["status", "r.yaml"]));
    assert!(st.contains("2 of 3 parts recorded"), "{st}");
}

/// `OTT3R_ALLOC` picks the allocator: `system` runs, an unknown value is refused by name with
/// exit status 2 before anything runs.
#[test]
fn the_allocator_variable_is_checked() {
    let (d, _) = recipe_dir(CHAIN);
    let bad = ott3r_env(d.path(), &["run", "r.yaml"], &[("OTT3R_ALLOC", "jemalloc")]);
    assert_eq!(bad.status.code(), Some(2), "{}", stderr(&bad));
    assert!(
        stderr(&bad).contains("OTT3R_ALLOC=`jemalloc`"),
        "{}",
        stderr(&bad)
    );
    assert!(!d.path().join("work").exists(), "nothing ran");
    ok(ott3r_env(
        d.path(),
        &["run", "r.yaml"],
        &[("OTT3R_ALLOC", "system")],
    ));
}

/// Every param of every kind is documented, and where its text says `Default X` (a number,
/// `true` / `false` or a backticked value), X is the default the schema carries.
#[test]
fn every_param_is_documented_with_the_default_it_has() {
    let text = std::fs::read_to_string(repo_root().join("schemas/recipe.schema.json")).unwrap();
    let schema: serde_json::Value = serde_json::from_str(&text).unwrap();
    let (mut undocumented, mut wrong, mut checked) = (Vec::new(), Vec::new(), 0);
    for (name, def) in schema["$defs"].as_object().unwrap() {
        let Some(props) = def["properties"]
            .as_object()
            .filter(|_| name.ends_with("Params"))
        else {
            continue;
        };
        for (param, p) in props {
            let desc = p["description"].as_str().unwrap_or("");
            if desc.trim().is_empty() {
                undocumented.push(format!("{name}.{param}"));
                continue;
            }
            let (Some(at), Some(default)) = (desc.find("Default "), p.get("default")) else {
                continue;
            };
            let rest = &desc[at + "Default ".len()..];
            let token = if let Some(r) = rest.strip_prefix('`') {
                r.split('`').next().unwrap_or("").to_string()
            } else {
                rest.split(|c: char| c.is_whitespace() || c == ',' || c == ';' || c == '(')
                    .next()
                    .unwrap_or("")
                    .trim_end_matches('.')
                    .to_string()
            };
            let documented_as = match default {
                // f32 params come back as the nearest f64 (0.1 -> 0.10000000149011612).
                serde_json::Value::Number(n) => token.parse::<f64>().ok().map(|t| {
                    let d = n.as_f64().unwrap();
                    (t - d).abs() <= 1e-6 * d.abs().max(1.0)
                }),
                serde_json::Value::Bool(b) => token.parse::<bool>().ok().map(|t| t == *b),
                serde_json::Value::String(s) => rest.starts_with('`').then(|| token == *s),
                serde_json::Value::Array(a) => rest.starts_with('`').then(|| {
                    let items: Vec<String> = a
                        .iter()
                        .map(|v| {
                            v.as_str()
                                .map(str::to_string)
                                .unwrap_or_else(|| v.to_string())
                        })
                        .collect();
                    token == format!("[{}]", items.join(", "))
                }),
                _ => None,
            };
            match documented_as {
                Some(true) => checked += 1,
                Some(false) => wrong.push(format!(
                    "{name}.{param}: the text says `{token}`, the schema {default}"
                )),
                None => {} // prose ("Default: all"), not a value
            }
        }
    }
    assert!(
        undocumented.is_empty(),
        "params without a description: {undocumented:?}"
    );
    assert!(
        wrong.is_empty(),
        "documented defaults that are not the defaults: {wrong:#?}"
    );
    assert!(
        checked >= 50,
        "only {checked} documented defaults checked: is the schema's layout what this test reads?"
    );
}

/// Output into a pipe that closes early (`| head`) ends quietly, with no panic.
#[test]
fn a_closed_pipe_ends_the_command_quietly() {
    let (d, _) = recipe_dir("name: p\nworkdir: work\nstages:\n  ingest:\n    kind: ingest\n    inputs: {manifest: ./m.csv}\n    with: {check_files: false}\n");
    let mut csv = String::from("image,scene,dataset,width,height\n");
    for i in 0..3000 {
        csv.push_str(&format!(
            "/data/a/long/path/to/the/images/of/this/scene/frame-{i:06}.png,s,d,64,48\n"
        ));
    }
    std::fs::write(d.path().join("m.csv"), csv).unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    // About 400 KB of CSV, far more than a pipe holds: the writes meet the closed pipe.
    let o = std::process::Command::new("sh")
        .current_dir(d.path())
        .arg("-c")
        .arg(format!("'{}' query r.yaml 'SELECT image, scene FROM ingest' --format csv | head -c 10 >/dev/null", bin()))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && err.trim().is_empty(),
        "nothing on stderr: {err}"
    );
}

/// `ott3r kinds KIND` prints the kind's inputs and every param with its type, default and
/// doc, from the same schema as `schemas/recipe.schema.json`, and every output with its
/// columns; an unknown kind lists the kinds.
#[test]
fn kinds_kind_prints_every_param_with_type_default_and_doc() {
    let d = tempfile::tempdir().unwrap();
    let out = ok(ott3r(d.path(), &["kinds", "train"]));
    assert!(out.starts_with("train (version "), "{out}");
    assert!(out.contains("inputs:\n  cache (required)"), "{out}");
    assert!(out.contains("\n  steps: integer = "), "{out}");
    assert!(out.contains("\n  lr: number = "), "{out}");
    assert!(
        out.contains("\noutputs (the first is the default):\n  log: one row per optimizer step"),
        "{out}"
    );
    assert!(
        out.contains("\n      step (UInt64): the optimizer step"),
        "{out}"
    );
    assert!(
        out.contains("\n      and: all Float64 and nullable"),
        "{out}"
    );
    // Every param of the committed schema's `train` is listed.
    let schema: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo_root().join("schemas/recipe.schema.json")).unwrap(),
    )
    .unwrap();
    let defs = &schema["$defs"];
    let variant = schema["$defs"]["StageDoc"]["allOf"]
        .as_array()
        .unwrap()
        .iter()
        .find(|v| v["if"]["properties"]["kind"]["const"] == "train")
        .unwrap();
    let with = &variant["then"]["properties"]["with"];
    let with = match with["$ref"].as_str() {
        Some(r) => &defs[r.trim_start_matches("#/$defs/")],
        None => with,
    };
    let names: Vec<&String> = with["properties"].as_object().unwrap().keys().collect();
    assert!(names.len() > 20, "{names:?}");
    for n in names {
        assert!(
            out.contains(&format!("\n  {n}: ")),
            "param `{n}` missing:\n{out}"
        );
    }
    let e = fails(ott3r(d.path(), &["kinds", "nosuch"]));
    assert!(
        e.contains("unknown kind `nosuch`") && e.contains("train"),
        "{e}"
    );
}
