//! Writing one scene's files as its frames are placed, so that memory does not grow with the
//! scene: each frame's depth and confidence maps are stored as soon as it is placed, its kept
//! points go to a spool file on disk (the PLY body) and into two bounded regular subsamples
//! (COLMAP's `points3D.txt` and the preview), and only its metadata stays until the scene
//! ends. What is held per frame is [`Placed`]: a few hundred bytes.

use std::collections::HashMap;
use std::io::{BufWriter, Seek, Write};

use pipeline::dataset::FileRecord;
use pipeline::stage::{Context as _, StageContext, StageError, StageResult};
use rayon::prelude::*;
use serde_json::json;

use super::files::{common_parent, depth_files, fit_pinhole, relative_name};
use super::frames::{FirstCameraGauge, Frame, Placed};
use super::preview;
use super::{ExportParams, Gauge};
use crate::io::colmap;
use crate::io::error::ReadError;
use crate::io::image::{decode_rgb, Rgb8};
use crate::tables::manifest::Intrinsics;

/// The preview renders at most about this many points (enough for a 320-pixel tile), from a
/// subsample that holds at most twice as many (about 100 MB) however long the scene.
const PREVIEW_POINTS: usize = 2_000_000;
const PREVIEW_SLACK: usize = 2;
/// `points3D.txt`'s subsample holds at most 8 x `max_points3d` observations (50 MB at the
/// default 100,000) and keeps at least 4/5 of `max_points3d`.
const POINTS3D_SLACK: usize = 8;

/// Every `s`-th item of a stream whose length is known only at its end, with at most `cap`
/// items: it holds the items at multiples of a power-of-two step, doubling the step whenever
/// more than `slack x cap` are held, and at the end keeps the multiples of the smallest
/// multiple `s` of that step with `ceil(seen / s) <= cap`. The step doubles only when it was
/// below `seen / (slack cap)`, so it stays below `2 / slack` of `ceil(seen / cap)` and `s` is
/// within `1 + 2 / slack` of it: with slack 8, at least 4/5 of `cap` items come out of a
/// stream longer than `cap`, with slack 2 at least half. Memory: `slack x cap` items.
pub struct Thinning<T> {
    cap: usize,
    slack: usize,
    step: u64,
    seen: u64,
    held: Vec<(u64, T)>,
}

impl<T> Thinning<T> {
    pub fn new(cap: usize, slack: usize) -> Self {
        Thinning {
            cap,
            slack: slack.max(1),
            step: 1,
            seen: 0,
            held: Vec::new(),
        }
    }
    pub fn offer(&mut self, x: T) {
        if self.cap > 0 && self.seen.is_multiple_of(self.step) {
            self.held.push((self.seen, x));
            if self.held.len() > self.slack * self.cap {
                self.step *= 2;
                let s = self.step;
                self.held.retain(|(j, _)| j % s == 0);
            }
        }
        self.seen += 1;
    }
    pub fn seen(&self) -> u64 {
        self.seen
    }
    /// The subsample, in stream order.
    pub fn finish(self) -> Vec<T> {
        if self.cap == 0 {
            return Vec::new();
        }
        let target = self.seen.div_ceil(self.cap as u64).max(1);
        let s = target.div_ceil(self.step) * self.step;
        self.held
            .into_iter()
            .filter(|(j, _)| j % s == 0)
            .map(|(_, x)| x)
            .collect()
    }
}

/// One kept pixel offered to `points3D.txt`.
struct Observation {
    /// Index of its frame in placement order.
    frame: usize,
    /// Pixel centre at the source image's resolution (COLMAP's convention).
    u: f64,
    v: f64,
    xyz: [f64; 3],
    rgb: [u8; 3],
}

/// What [`SceneWriter::finish`] hands back.
pub struct SceneFiles {
    pub stored: Vec<FileRecord>,
    /// The frames in (frame, image) order.
    pub frames: Vec<Placed>,
    /// Points in `points.ply`.
    pub points: u64,
    /// Points in `fused.ply` (None without `fuse_voxel`).
    pub fused_points: Option<u64>,
    pub note: Option<String>,
}

pub struct SceneWriter<'a> {
    ctx: &'a StageContext<'a>,
    p: &'a ExportParams,
    label: String,
    folder: String,
    names: HashMap<String, String>,
    gauge: Option<FirstCameraGauge>,
    ply: BufWriter<std::fs::File>,
    ply_points: u64,
    points3d: Thinning<Observation>,
    preview: Thinning<([f32; 3], [u8; 3])>,
    placed: Vec<Placed>,
    stored: Vec<FileRecord>,
    image_error: Option<String>,
    /// The voxel grid of `fused.ply`, made when the first frames arrive (its edge follows the
    /// first frame's depth).
    fuser: Option<super::fuse::Fuser>,
}

impl<'a> SceneWriter<'a> {
    /// `names` maps each image of the scene to the file stem of its per-frame files.
    pub fn new(
        ctx: &'a StageContext<'a>,
        p: &'a ExportParams,
        label: String,
        folder: String,
        names: HashMap<String, String>,
    ) -> StageResult<Self> {
        // Beside the workdir when it is local (the cloud can be larger than /tmp), else in the
        // system's temporary folder. Anonymous: the file goes when the writer does.
        let spool = match ctx.store.local_path(&format!("{}/_work", ctx.stage)) {
            Some(dir) => std::fs::create_dir_all(&dir).and_then(|_| tempfile::tempfile_in(&dir)),
            None => tempfile::tempfile(),
        }
        .with_context(|| format!("cannot create the spool file for `{folder}/points.ply`"))?;
        Ok(SceneWriter {
            ctx,
            p,
            label,
            folder,
            names,
            gauge: None,
            ply: BufWriter::with_capacity(1 << 20, spool),
            ply_points: 0,
            points3d: Thinning::new(p.max_points3d, POINTS3D_SLACK),
            preview: Thinning::new(
                if p.preview_tiles > 0 {
                    PREVIEW_POINTS
                } else {
                    0
                },
                PREVIEW_SLACK,
            ),
            placed: Vec::new(),
            stored: Vec::new(),
            image_error: None,
            fuser: None,
        })
    }

    fn store(&mut self, rel: &str, bytes: bytes::Bytes) -> StageResult<()> {
        self.stored.push(self.ctx.put_artifact(rel, bytes)?);
        Ok(())
    }

    /// Writes the files of newly placed frames and keeps their metadata.
    pub fn add(&mut self, mut frames: Vec<Frame>) -> StageResult<()> {
        self.apply_gauge(&mut frames);
        let work = self.prepare_frames(&frames)?;
        self.start_fuser(&frames, &work)?;
        let mut buf = Vec::new();
        let mut fuse = Vec::new();
        for (f, w) in frames.into_iter().zip(work) {
            self.write_frame(f, w, &mut buf, &mut fuse)?;
        }
        // A sample's frames overlap: merged together, they probe the grid once per voxel the
        // sample touches (at most the sample's kept pixels are held, 40 bytes each).
        if let Some(fu) = &mut self.fuser {
            fu.add_frame(&fuse);
        }
        Ok(())
    }

    fn apply_gauge(&mut self, frames: &mut [Frame]) {
        if self.p.gauge == Gauge::FirstCamera && self.gauge.is_none() {
            // The first sample holds the scene's first frame (samples come by first frame).
            if let Some(first) = frames
                .iter()
                .min_by(|a, b| a.info.order().cmp(&b.info.order()))
            {
                self.gauge = Some(FirstCameraGauge::new(&first.info.pose));
            }
        }
        if let Some(g) = &self.gauge {
            for f in frames {
                f.info.pose = g.apply(&f.info.pose);
            }
        }
    }

    /// Per frame, in parallel: the image, the intrinsics and the encoded maps.
    fn prepare_frames(&self, frames: &[Frame]) -> StageResult<Vec<FrameWork>> {
        let folder = &self.folder;
        let depth_maps = self.p.depth_maps;
        let names = &self.names;
        frames
            .par_iter()
            .map(|f| -> StageResult<_> {
                let name = names.get(&f.info.image).cloned().ok_or_else(|| {
                    StageError::new(format!(
                        "frame `{}` is not in the scene's index",
                        f.info.image
                    ))
                })?;
                let k = fit_pinhole(f, true)
                    .or_else(|| fit_pinhole(f, false))
                    .ok_or_else(|| {
                        StageError::new(format!(
                            "frame `{}`: too few pixels with positive depth to fit intrinsics on",
                            f.info.image
                        ))
                    })?;
                let files = if depth_maps {
                    depth_files(
                        f,
                        &format!("{folder}/depth/{name}"),
                        &format!("{folder}/confidence/{name}.png"),
                    )
                    .map_err(StageError::from_source)?
                } else {
                    Vec::new()
                };
                Ok(FrameWork {
                    name,
                    k,
                    files,
                    image: decode_rgb(&f.info.image),
                    median_depth: median_kept_depth(f),
                })
            })
            .collect()
    }

    fn start_fuser(&mut self, frames: &[Frame], work: &[FrameWork]) -> StageResult<()> {
        if self.p.fuse_voxel > 0.0 && self.fuser.is_none() {
            // The first frame with a kept pixel sets the scale (samples come by first frame).
            let first = frames
                .iter()
                .zip(work)
                .filter_map(|(f, w)| w.median_depth.map(|z| (f, z)))
                .min_by(|a, b| a.0.info.order().cmp(&b.0.info.order()));
            if let Some((f, z)) = first {
                self.fuser = Some(
                    super::fuse::Fuser::new(self.p.fuse_voxel * z)
                        .with_context(|| format!("frame `{}`", f.info.image))?,
                );
            }
        }
        Ok(())
    }

    /// Stores one frame's maps, spools its points and offers them to the subsamples (and the
    /// fusion's batch `fuse`); `buf` is scratch for the PLY body.
    fn write_frame(
        &mut self,
        f: Frame,
        work: FrameWork,
        buf: &mut Vec<u8>,
        fuse: &mut Vec<([f64; 3], [u8; 3], f32)>,
    ) -> StageResult<()> {
        let FrameWork {
            name,
            k,
            files,
            image,
            median_depth,
        } = work;
        for (rel, b) in files {
            self.store(&rel, b)?;
        }
        if let (Err(e), None) = (&image, &self.image_error) {
            self.image_error = Some(e.to_string());
        }
        let (w, h) = (f.info.width as usize, f.info.height as usize);
        let (sx, sy) = (
            f.info.image_width as f64 / w as f64,
            f.info.image_height as f64 / h as f64,
        );
        let color = |i: usize| match &image {
            Ok(im) => im.nearest(i % w, i / w, w, h),
            Err(_) => [160, 160, 160],
        };
        let at = self.placed.len();
        let mut n = 0u64;
        buf.clear();
        for (j, (i, p)) in f.world_points().enumerate() {
            n += 1;
            let c = color(i);
            if self.fuser.is_some() {
                fuse.push((p, c, f.conf[i]));
            }
            self.points3d.offer(Observation {
                frame: at,
                u: ((i % w) as f64 + 0.5) * sx,
                v: ((i / w) as f64 + 0.5) * sy,
                xyz: p,
                rgb: c,
            });
            if j % self.p.ply_stride == 0 {
                let p32 = p.map(|v| v as f32);
                crate::io::ply::push_vertex(buf, p32, Some(c), &[f.conf[i]]);
                self.ply_points += 1;
                self.preview.offer((p32, c));
            }
        }
        self.ply
            .write_all(buf)
            .with_context(|| format!("writing the spool of `{}/points.ply`", self.folder))?;
        self.placed.push(Placed {
            info: f.info,
            k,
            name,
            points: n,
            median_depth,
        });
        Ok(())
    }

    /// Writes the cloud, the COLMAP model, `cameras.json` and the preview.
    pub fn finish(self) -> StageResult<SceneFiles> {
        let SceneWriter {
            ctx,
            p,
            label,
            folder,
            ply,
            ply_points,
            points3d,
            preview,
            placed,
            mut stored,
            image_error,
            fuser,
            ..
        } = self;
        let order = placement_order(&placed);
        let mut rank = vec![0usize; order.len()];
        for (r, &k) in order.iter().enumerate() {
            rank[k] = r;
        }
        stored.push(put_points_ply(ctx, &folder, ply, ply_points)?);
        let placed = reordered(placed, &order);

        let mut files = colmap_files(&folder, &placed, points3d.finish(), &rank);
        files.push((format!("{folder}/cameras.json"), cameras_json(&placed)?));
        let ns = super::nerfstudio::transforms_json(&placed, p.depth_maps);
        files.push((
            format!("{folder}/transforms.json"),
            serde_json::to_vec_pretty(&ns)
                .map_err(StageError::from_source)?
                .into(),
        ));
        if p.preview_tiles > 0 {
            files.push((
                format!("{folder}/preview.png"),
                preview_png(p, preview, &placed)?,
            ));
        }
        // Without a kept pixel in any frame there is no grid and no `fused.ply` (the note on the
        // empty cloud below says why).
        let fused_points = match fuser {
            Some(fu) => {
                let (ply, n) = fused_ply(fu)?;
                files.push((format!("{folder}/fused.ply"), ply));
                Some(n)
            }
            None => None,
        };
        for (rel, b) in files {
            stored.push(ctx.put_artifact(&rel, b)?);
        }
        Ok(SceneFiles {
            stored,
            frames: placed,
            points: ply_points,
            fused_points,
            note: scene_note(&label, image_error, ply_points),
        })
    }
}

/// What [`SceneWriter::add`] prepares for one frame off the writer's thread.
struct FrameWork {
    name: String,
    k: Intrinsics,
    files: Vec<(String, bytes::Bytes)>,
    image: Result<Rgb8, ReadError>,
    median_depth: Option<f64>,
}

fn median_kept_depth(f: &Frame) -> Option<f64> {
    let mut z: Vec<f32> = f
        .local_points
        .iter()
        .zip(&f.mask)
        .filter(|(_, &m)| m)
        .map(|(p, _)| p[2])
        .collect();
    (!z.is_empty()).then(|| {
        let mid = z.len() / 2;
        f64::from(*z.select_nth_unstable_by(mid, f32::total_cmp).1)
    })
}

/// Indices of `placed` in frame order.
fn placement_order(placed: &[Placed]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..placed.len()).collect();
    order.sort_by(|&a, &b| placed[a].info.order().cmp(&placed[b].info.order()));
    order
}

fn reordered(placed: Vec<Placed>, order: &[usize]) -> Vec<Placed> {
    let mut slots: Vec<Option<Placed>> = placed.into_iter().map(Some).collect();
    order
        .iter()
        .map(|&k| slots[k].take().expect("each frame once"))
        .collect()
}

/// points.ply: the header, now that the count is known, then the spool.
fn put_points_ply(
    ctx: &StageContext,
    folder: &str,
    ply: BufWriter<std::fs::File>,
    points: u64,
) -> StageResult<FileRecord> {
    let spool_err = |e: std::io::Error| {
        StageError::with_source(
            format!("reading back the spool of `{folder}/points.ply`"),
            e,
        )
    };
    let mut spool = ply.into_inner().map_err(|e| spool_err(e.into_error()))?;
    spool.rewind().map_err(spool_err)?;
    let header = crate::io::ply::ply_header(points as usize, true, &["confidence"]);
    let mut reader = std::io::Read::chain(std::io::Cursor::new(header.into_bytes()), spool);
    ctx.put_artifact_reader(&format!("{folder}/points.ply"), &mut reader)
}

/// COLMAP text model at the source images' resolution; `rank` maps an observation's frame to
/// its place in `placed`.
fn colmap_files(
    folder: &str,
    placed: &[Placed],
    observations: Vec<Observation>,
    rank: &[usize],
) -> Vec<(String, bytes::Bytes)> {
    let common = common_parent(placed.iter().map(|f| f.info.image.as_str()));
    let mut cams = Vec::new();
    let mut ims = Vec::new();
    for f in placed {
        let (i, k) = (&f.info, &f.k);
        let (sx, sy) = (
            i.image_width as f64 / i.width as f64,
            i.image_height as f64 / i.height as f64,
        );
        cams.push(colmap::ColmapCamera {
            width: i.image_width,
            height: i.image_height,
            fx: k.fx * sx,
            fy: k.fy * sy,
            cx: (k.cx + 0.5) * sx,
            cy: (k.cy + 0.5) * sy,
        });
        ims.push(colmap::ColmapImage {
            name: relative_name(&i.image, &common),
            world_to_cam: i.pose.inverse(),
            points2d: Vec::new(),
        });
    }
    let mut pts3d = Vec::new();
    for o in observations {
        let k = rank[o.frame];
        let id = pts3d.len() as u64 + 1;
        ims[k].points2d.push((o.u, o.v, id));
        pts3d.push(colmap::ColmapPoint {
            xyz: o.xyz,
            rgb: o.rgb,
            track: vec![(k, ims[k].points2d.len() - 1)],
        });
    }
    vec![
        (
            format!("{folder}/sparse/0/cameras.txt"),
            colmap::cameras_txt(&cams).into_bytes().into(),
        ),
        (
            format!("{folder}/sparse/0/images.txt"),
            colmap::images_txt(&ims).into_bytes().into(),
        ),
        (
            format!("{folder}/sparse/0/points3D.txt"),
            colmap::points3d_txt(&pts3d).into_bytes().into(),
        ),
    ]
}

fn cameras_json(placed: &[Placed]) -> StageResult<bytes::Bytes> {
    let cam_json: Vec<serde_json::Value> = placed
        .iter()
        .map(|f| {
            let (i, k) = (&f.info, &f.k);
            json!({
                "image": i.image, "name": f.name, "frame": i.frame, "sample_id": i.sample_id, "view": i.view,
                "width": i.width, "height": i.height, "image_width": i.image_width, "image_height": i.image_height,
                "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
                "camera_to_world": i.pose.matrix(),
                "chain_scale": i.chain_scale,
                "chain_residual": i.chain_residual,
            })
        })
        .collect();
    let doc = json!({
        "convention": "camera_to_world maps OpenCV camera coordinates (x right, y down, z forward) to the world: x_world = R x_cam + t. intrinsics are at the maps' width x height with pixel centres at integer coordinates (u = fx x / z + cx); COLMAP's sparse/0 uses the images' resolution and centres at +0.5.",
        "frames": cam_json,
    });
    Ok(serde_json::to_vec_pretty(&doc)
        .map_err(StageError::from_source)?
        .into())
}

fn preview_png(
    p: &ExportParams,
    preview: Thinning<([f32; 3], [u8; 3])>,
    placed: &[Placed],
) -> StageResult<bytes::Bytes> {
    let (px, pc): (Vec<[f64; 3]>, Vec<[u8; 3]>) = preview
        .finish()
        .into_iter()
        .map(|(p, c)| (p.map(f64::from), c))
        .unzip();
    let spec = preview::PreviewSpec {
        tiles: p.preview_tiles,
        tile_width: p.preview_width,
    };
    Ok(preview::render(&px, &pc, placed, &spec)
        .map_err(StageError::from_source)?
        .into())
}

/// `fused.ply` and its number of points.
fn fused_ply(fu: super::fuse::Fuser) -> StageResult<(bytes::Bytes, u64)> {
    let fused = fu.finish();
    let ply = crate::io::ply::write_ply(
        &fused.points,
        Some(&fused.colors),
        &[("confidence", &fused.conf)],
    )
    .map_err(StageError::from_source)?;
    Ok((ply.into(), fused.points.len() as u64))
}

fn scene_note(label: &str, image_error: Option<String>, ply_points: u64) -> Option<String> {
    match image_error {
        Some(e) => Some(format!("`{label}`: colours are grey where images do not decode ({e})")),
        None if ply_points == 0 => Some(format!("`{label}`: no pixel is kept (the filter or `conf_threshold` dropped all): the cloud and points3D.txt are empty")),
        None => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_keeps_a_regular_subsample_of_at_most_cap() {
        for (n, cap, slack) in [
            (0u64, 10usize, 8usize),
            (7, 10, 8),
            (10, 10, 8),
            (11, 10, 8),
            (1000, 10, 8),
            (12345, 100, 8),
            (99_999, 1000, 8),
            (5, 0, 8),
            (99_999, 1000, 2),
            (12345, 77, 2),
        ] {
            let mut t = Thinning::new(cap, slack);
            for j in 0..n {
                t.offer(j);
            }
            assert_eq!(t.seen(), n);
            let kept = t.finish();
            assert!(kept.len() <= cap, "n {n} cap {cap}: {} kept", kept.len());
            if cap > 0 && n > 0 {
                let s = if kept.len() > 1 {
                    kept[1] - kept[0]
                } else {
                    n.max(1)
                };
                assert_eq!(kept[0], 0);
                assert!(
                    kept.windows(2).all(|w| w[1] - w[0] == s),
                    "n {n} cap {cap}: not regular"
                );
                // At least 1 / (1 + 2 / slack) of what the ideal step ceil(n / cap) gives.
                let ideal = n.div_ceil(n.div_ceil(cap as u64)) as usize;
                assert!(
                    kept.len() * (slack + 2) >= ideal * slack,
                    "n {n} cap {cap} slack {slack}: {} kept, ideal {ideal}",
                    kept.len()
                );
            }
        }
    }
}
