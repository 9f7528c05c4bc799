# The demo: runs on a fresh machine, on the CPU, with no download.
#   cargo run --release -- run recipes/demo.yaml
# Synthetic scenes -> manifest -> distilled manifest -> multi-view samples -> ground-truth
# teacher -> pixel filter -> training cache -> tiny student training -> evaluation (trained
# student vs untrained vs the ground-truth upper bound) -> export of the trained student's
# reconstruction of the test scene (PLY, COLMAP model, depth maps, preview). The run ends by
# printing where the exported files are.
name: demo
# Relative to this file: the datasets land in work/demo/ at the repository root.
workdir: ../work/demo
# Every random choice (scene layout, camera paths, sample jitter) derives from this seed.
seed: 7
stages:
  # Procedural rooms (walk-throughs) and object orbits with exact depth, poses, intrinsics.
  synthetic:
    kind: synthetic
    with:
      scenes: 4          # one part each: a killed run resumes per scene
      frames: 48
      width: 112       # small, so the tiny student trains 600 steps in about two CPU minutes
      height: 84
      kinds: [room, object]
      test_every: 4      # scenes 3, 7, ... are the test split: adding scenes keeps it (and every existing scene's part)
  # The manifest table; here straight from synthetic's rows (a user's CSV works the same:
  # `inputs: {manifest: ./my_images.csv}`, or a folder of CSVs).
  ingest:
    kind: ingest
    inputs: {manifest: synthetic.frames}
  # Dataset distillation: scenes longer than 32 frames keep every ceil(T/32)-th frame.
  distill:
    kind: distill
    inputs: {manifest: ingest}
    with:
      max_frames: 32
  # 8-view samples, half temporal (small baseline), half strided (wide baseline).
  sample:
    kind: sample
    inputs: {manifest: distill}
    with:
      views: 8
      strategy: mixed
      hard_ratio: 0.5
      max_samples: 4
  # Dense labels per view. `ground_truth` reads the synthetic depth, intrinsics and poses
  # (confidence 1 where depth is valid); with pi3 weights, `model: pi3` is the real teacher.
  teacher:
    kind: teacher
    inputs: {samples: sample, manifest: distill}
    with:
      model: ground_truth
      samples_per_part: 4   # the unit of resume and of `--shard i/n`
  # Which pixels to train on: sigmoid(conf) > 0.1 and not a depth edge (3x3, rtol 0.03).
  # Changing a threshold reruns this stage and the cache, never the teacher.
  filter:
    kind: filter
    inputs: {teacher: teacher}
    with:
      conf_threshold: 0.1
      edge: depth
      rtol: 0.03
  # The training cache: `ott3r query recipes/demo.yaml "SELECT scene, count(*),
  # avg(valid_fraction) FROM cache GROUP BY scene"`.
  cache:
    kind: quantize
    inputs: {teacher: teacher, filter: filter}
  # The paper's metrics on the test scene: here the predictions are the ground-truth
  # teacher's cache, so this is the upper bound (quantization error only); a trained
  # student's cache goes through the same stage.
  eval:
    kind: eval
    inputs: {predictions: cache, ground_truth: distill}
    with:
      split: test
      icp_threshold: 0.1
  # The tiny student distilled from the cache on the CPU: AdamW, warmup + cosine, clipping;
  # checkpoints every 100 steps (a killed run resumes there); `ott3r query recipes/demo.yaml
  # "SELECT step, total, val_total FROM train"` shows the curve. The stage's summary compares
  # the mean loss of the last 100 steps with that of the first 100 (`last_to_first`).
  train:
    kind: train
    inputs: {cache: cache}
    with:
      model: tiny
      steps: 600
      warmup_steps: 10
      lr: 0.001
      min_lr: 0.0001
      views: 4
      checkpoint_every: 100
      val_every: 100
      val_samples: 2
  # The trained student and an untrained one (same preset and init seed) run as teachers on
  # every sample, then cache and eval: the held-out comparison. Their filters keep every
  # pixel (threshold 0, no edge test), so eval scores the raw predictions.
  student:
    kind: teacher
    inputs: {samples: sample, student: train}
    with: {model: student, resolution: 112x84, batch_size: 2}
  student_filter:
    kind: filter
    inputs: {teacher: student}
    with: {conf_threshold: 0.0, edge: none}
  student_cache:
    kind: quantize
    inputs: {teacher: student, filter: student_filter}
  student_eval:
    kind: eval
    inputs: {predictions: student_cache, ground_truth: distill}
  untrained:
    kind: teacher
    inputs: {samples: sample}
    with: {model: student, preset: tiny, resolution: 112x84, batch_size: 2}
  untrained_filter:
    kind: filter
    inputs: {teacher: untrained}
    with: {conf_threshold: 0.0, edge: none}
  untrained_cache:
    kind: quantize
    inputs: {teacher: untrained, filter: untrained_filter}
  untrained_eval:
    kind: eval
    inputs: {predictions: untrained_cache, ground_truth: distill}
  # What a user takes away: the trained student on every frame of the test scene, in
  # 8-frame chunks sharing 2 frames, chained into one world by Sim3 on the shared frames and
  # exported (what `ott3r infer` does on a folder of images): points.ply, sparse/0 (COLMAP
  # text model), depth/ and confidence/ maps, cameras.json, preview.png under work/demo/export/.
  export_sample:
    kind: sample
    inputs: {manifest: distill}
    with: {strategy: chunks, views: 8, overlap: 2, where: "split = 'test'"}
  export_student:
    kind: teacher
    inputs: {samples: export_sample, student: train}
    with: {model: student, resolution: 112x84, batch_size: 2}
  # After 600 CPU steps the student's confidences average about 0.11, at the default
  # threshold, and its depth is not smooth enough for the 3% edge test, so the demo keeps
  # every pixel. With pi3 or a trained student use
  # `conf_threshold: 0.1, edge: depth` (the `filter` defaults).
  export_filter:
    kind: filter
    inputs: {teacher: export_student}
    with: {conf_threshold: 0.0, edge: none}
  export:
    kind: export
    inputs: {teacher: export_student, masks: export_filter}
    with: {align: chunks, gauge: first_camera}
  # The classical baseline: COLMAP's sparse SfM on the same test samples, poses scored like
  # `eval` (unregistered views count as failures), wall time per sample. Skipped with a warning
  # where COLMAP is not installed (Debian: `apt install colmap`); installing it reruns this.
  colmap:
    kind: colmap
    inputs: {samples: sample, ground_truth: distill}
    with: {split: test, missing: skip}
  # Latency and peak memory of the trained student against the number of views (one warm-up
  # pass, then the median of 3), the paper's efficiency table; rerun with --force to re-measure.
  bench:
    kind: bench
    inputs: {student: train}
    with: {views: [2, 8, 32], resolution: 224x168, repeats: 3}
  # The comparison: report.md with the summary and per-scene tables, PNG figures (metric bars,
  # error histograms, accuracy vs completion, latency and memory) and the export's preview, in
  # work/demo/report/.
  # Each input's name is its label in the report.
  report:
    kind: report
    inputs:
      ground_truth: eval        # the upper bound: the ground-truth teacher through the cache
      trained: student_eval     # the tiny student after `train`
      untrained: untrained_eval # the same preset and init seed, untrained
      colmap: colmap            # the classical baseline (absent where COLMAP is not installed)
      reconstruction: export    # its preview.png
      efficiency: bench         # latency and memory against views
      truth: distill            # ground-truth depth for the export's error maps
    with:
      title: "ott3r demo: tiny student vs untrained vs ground truth (synthetic test scene)"
