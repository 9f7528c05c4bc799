# The paper's domain specialisation on real images, sized for a 2-core CPU: a student trained
# from scratch on one 7-Scenes sequence's sensor depth and KinectFusion poses, scored on the
# held-out sequence against the untrained student and COLMAP.
#   ott3r run recipes/7scenes-gt.yaml --set dataset.root=/path/to/7scenes
#   ott3r query recipes/7scenes-gt.yaml "SELECT step, val_abs_rel, val_rra15, val_rot_err_median FROM train WHERE val_rra15 IS NOT NULL"
# The report (work/7scenes-gt/report/report.md) has the held-out table and the learning curves.
# With pi3 weights, change one line of `teacher` (`model: pi3` and `weights:`): the same
# resolution makes the pi3 cache line up pixel for pixel with this ground-truth one.
name: 7scenes-gt
workdir: ../work/7scenes-gt             # relative to this file: work/7scenes-gt/ at the repository root
seed: 7                                 # sample jitter, student initialisation, batch order
stages:
  # The raw 7-Scenes layout: <scene>/seq-XX/frame-NNNNNN.{color.jpg|color.png,depth.png,pose.txt}
  # and TrainSplit.txt / TestSplit.txt per scene. A missing root is a named error.
  dataset:
    kind: dataset                       # manifest with depth (mm), poses, intrinsics
    with:
      format: 7scenes                   # Microsoft RGB-D 7-Scenes, raw release (or its JPEG redistribution)
      root: ../data/7scenes             # placeholder: `--set dataset.root=DIR` (relative to this file, or absolute)
  # 8-view samples of every sequence, half strided (wide baseline) half temporal (30 Hz:
  # 8 consecutive frames are a quarter of a second): floor(T / 8) per sequence, each frame once.
  sample:
    kind: sample                        # groups of N views per sequence
    inputs: {manifest: dataset.manifest} # train and test sequences alike (split kept per row)
    with:
      views: 8                          # N = 8 (the reference uses 20; 8 fits the CPU)
      strategy: mixed                   # strided and temporal samples interleaved
      hard_ratio: 0.5                   # r = 0.5: half strided (the paper: without them pose is not learned)
      max_samples: 1000                 # no cap: passes x floor(T / 8) samples per sequence
      passes: 8                         # 8 draws per training frame budget: 392 training samples from the 392 frames before the holdout (1 pass: held-out rotation worse than one pose for all)
      passes_split: train               # the test sequence keeps one pass: 12 held-out samples, each frame once
      holdout_tail: 0.2                 # the last 20% of each training sequence (8 frames apart) is split `val`: train's early stopping, neither trained nor tested on
  # Sensor depth and poses as labels at the training resolution (depth resampled edge-aware,
  # intrinsics scaled, the image stretched as pi3's preprocessing does).
  teacher:
    kind: teacher                       # the labels
    inputs: {samples: sample, manifest: dataset.manifest} # ground truth reads depth and poses from the manifest
    with:
      model: ground_truth               # or `model: pi3` with `weights: .../model.safetensors`
      resolution: 112x84                # 640x480 / 5.7: the 4:3 frame in 8 x 6 patches (168x126: 2.3x the step time, no better held-out depth per CPU minute)
      samples_per_part: 16              # unit of resume and of `--shard i/n`
  filter:
    kind: filter                        # which pixels to train on
    inputs: {teacher: teacher}          # the labels
    with: {conf_threshold: 0.1, edge: depth, rtol: 0.03} # the paper's filter (sensor holes are already invalid)
  cache:
    kind: quantize                      # the training cache
    inputs: {teacher: teacher, filter: filter} # labels + masks
  # The student from scratch on the training sequence; the test sequence's samples are the
  # validation set (held-out scores every `val_every` steps in the log and the report).
  train:
    kind: train                         # distils the student with the OTT3R losses
    inputs: {cache: cache}              # train and test samples; `split` picks the training ones
    with:
      model: tiny                       # 1.8M parameters: the size 30 CPU minutes can train
      steps: 1500                       # about 6 minutes on 2 cores (0.18 s per 8-view step at 112x84); 4500 steps selected no better weights on `val`
      lr: 0.001                         # peak learning rate (small model, short schedule)
      min_lr: 0.0001                    # cosine floor
      warmup_steps: 30                  # linear warmup
      views: 8                          # all views of a sample, in random order: 56 pairs for the camera loss
      split: train                      # the training sequence
      val_split: test                   # held-out: the test sequence
      val_samples: 12                   # every test sample (floor(100 / 8))
      val_views: 8                      # whole samples, as eval scores them
      val_every: 50                     # held-out scores every 50 steps (the learning curves)
      select_split: val                 # early stopping: output the weights of the best validation on the training sequences' held-out tail
      select_by: [abs_rel, rot_err_median] # each relative to its first validation, summed (depth and rotation weigh alike)
      checkpoint_every: 50              # a killed run resumes here
      camera_weight: 1.0                # lambda_cam: the paper's 0.1 starves the camera term at this size (docs/results/2026-12-18-7scenes.md, "Pose")
  # The trained and the untrained student on every sample; eval scores the test split against
  # the full-resolution sensor depth and poses.
  student:
    kind: teacher                       # the trained student's predictions
    inputs: {samples: sample, student: train} # its weights from `train`
    with: {model: student, resolution: 112x84, batch_size: 2, where: "split = 'test'"} # the training resolution; only the samples eval scores
  student_filter:
    kind: filter                        # keep every pixel: eval scores the raw predictions
    inputs: {teacher: student}          # the predictions
    with: {conf_threshold: 0.0, edge: none} # no filtering
  student_cache:
    kind: quantize                      # eval reads predictions from a cache
    inputs: {teacher: student, filter: student_filter} # predictions + keep-all masks
  student_eval:
    kind: eval                          # depth, relative pose, Sim3 + ICP reconstruction
    inputs: {predictions: student_cache, ground_truth: dataset.manifest} # vs the 640x480 sensor depth and poses
    with: {split: test, icp_threshold: 0.1} # the held-out sequence; ICP within 10 cm
  # The same student, its camera head's poses refined by photometric alignment of its own
  # depth (`pose_refine`, a departure from the paper: docs/results/2026-12-24-7scenes-photometric-pose.md): the head does not learn
  # relative motion on this data, the depth does.
  aligned:
    kind: teacher                       # the trained student's predictions, poses refined
    inputs: {samples: sample, student: train} # the same weights
    with: {model: student, resolution: 112x84, batch_size: 2, pose_refine: photometric, where: "split = 'test'"} # consecutive views aligned
  aligned_filter:
    kind: filter                        # keep every pixel
    inputs: {teacher: aligned}          # the refined predictions
    with: {conf_threshold: 0.0, edge: none} # no filtering
  aligned_cache:
    kind: quantize                      # as a cache
    inputs: {teacher: aligned, filter: aligned_filter} # predictions + masks
  aligned_eval:
    kind: eval                          # the same metrics
    inputs: {predictions: aligned_cache, ground_truth: dataset.manifest} # same ground truth
    with: {split: test, icp_threshold: 0.1} # same samples
  untrained:
    kind: teacher                       # the same preset and init seed, untrained
    inputs: {samples: sample}           # images only
    with: {model: student, preset: tiny, resolution: 112x84, batch_size: 2, where: "split = 'test'"} # as the trained one
  untrained_filter:
    kind: filter                        # keep every pixel
    inputs: {teacher: untrained}        # the untrained predictions
    with: {conf_threshold: 0.0, edge: none} # no filtering
  untrained_cache:
    kind: quantize                      # as a cache
    inputs: {teacher: untrained, filter: untrained_filter} # predictions + masks
  untrained_eval:
    kind: eval                          # the same metrics
    inputs: {predictions: untrained_cache, ground_truth: dataset.manifest} # same ground truth
    with: {split: test, icp_threshold: 0.1} # same samples
  # COLMAP's sparse SfM on the same test samples at the images' full resolution (unregistered
  # views count as failures; seconds per sample recorded). Skipped with a warning where COLMAP
  # is not installed.
  colmap:
    kind: colmap                        # the classical baseline
    inputs: {samples: sample, ground_truth: dataset.manifest} # same samples, scored like eval
    with: {split: test, missing: skip}  # `missing: fail` to insist on COLMAP
  bench:
    kind: bench                         # student latency and memory (images/s against COLMAP's)
    inputs: {student: train}            # the trained student
    with: {views: [8], resolution: 112x84, repeats: 3} # one 8-view sample, median of 3 passes
  report:
    kind: report                        # report.md: held-out table, figures, learning curves
    inputs:
      trained: student_eval             # the tiny student after `train`
      trained + photometric: aligned_eval # its poses refined by aligning its depth
      untrained: untrained_eval         # the same preset, untrained
      colmap: colmap                    # the classical baseline
      training: train                   # learning curves (training terms, held-out scores)
      efficiency: bench                 # latency against views
    with:
      title: "ott3r on 7-Scenes: tiny student from sensor depth vs untrained vs COLMAP (held-out sequence)" # heading
