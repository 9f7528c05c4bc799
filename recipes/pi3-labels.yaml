# pi3 pseudo-labels for your own images: manifest CSV + the pi3 weights -> the training cache
# (the paper's pseudo-label pipeline, Fig. `fig:pipeline`: sample -> teacher -> filter -> cache).
#   ott3r run recipes/pi3-labels.yaml
#   ott3r query recipes/pi3-labels.yaml "SELECT scene, count(*) AS views, avg(valid_fraction) FROM cache GROUP BY scene"
# Replace the two placeholder paths below (the manifest CSV and model.safetensors) with yours;
# relative paths are relative to this file's folder (recipes/).
name: pi3-labels
# Where the datasets land; `s3://bucket/prefix` shares one workdir between machines
# (deploy/slurm, deploy/k8s spread the teacher with `--shard i/n`).
workdir: ../work/pi3-labels
# Seeds the strided samples' jitter; part of the fingerprint of `sample`.
seed: 7
stages:
  # The manifest table: one row per image, every row checked (schemas/manifest.md).
  ingest:
    kind: ingest                       # CSV(s) -> the manifest table
    inputs:
      # Placeholder: your CSV with columns image, scene, dataset (split, frame optional).
      manifest: ../data/my-images/manifest.csv   # a folder of CSVs works too
    with:
      on_error: fail                   # stop on a bad row, reported as file.csv:LINE; `skip` sends it to `ingest.rejected`
      check_files: true                # every image must exist; its size comes from its header
      split: train                     # split of rows without a `split` column: all of it is training data
  # Dataset distillation (paper 3.2): long sequences thinned, short ones kept whole.
  distill:
    kind: distill                      # a scene of T frames keeps every ceil(T / max_frames)-th frame
    inputs: {manifest: ingest}         # the checked manifest
    with:
      max_frames: 200                  # 1000 frames -> stride 5; 20 frames -> kept whole
  # Multi-view samples (paper 3.2, "Dataset Distillation and Sampling Strategies").
  sample:
    kind: sample                       # groups of N views per scene
    inputs: {manifest: distill}        # the distilled manifest
    with:
      views: 20                        # N = 20 views per sample, as the reference
      strategy: mixed                  # Bresenham interleaving of strided (hard) and temporal (easy) samples
      hard_ratio: 0.5                  # r = 0.5: every other sample strided; without strided ones pose is not learned (Tab. `tab:abl_loss`)
      jitter: 0.35                     # strided positions jittered by +-35% of the bin width (paper, Training)
      retry_jitter: 0.40               # the reference's +-40% redraw when indices collide
      max_samples: 10                  # min(10, floor(T / 20)) samples per scene: 200 kept frames -> 10 x 20 views
      short_scenes: skip               # scenes under 20 frames are left out, as the reference (`fewer` keeps them as one sample)
  # The teacher: pi3 on every sample, at the pipeline's 518x224 (paper 4.1: all at 518x224).
  teacher:
    kind: teacher                      # local points, confidence logits, camera-to-world poses per view
    inputs: {samples: sample}          # pi3 needs only the images (no manifest ground truth)
    with:
      model: pi3                       # the 959M-parameter pi3 network
      # Placeholder: pi3's released checkpoint (CC BY-NC 4.0), yours to download; nothing downloads it.
      weights: ../weights/pi3/model.safetensors   # its content is part of the fingerprint
      resolution: 518x224              # W x H (multiples of 14) of the OTT3R pipeline; images are resized to it
      batch_size: 1                    # samples per forward pass (20 views each)
      samples_per_part: 8              # the unit of resume and of `--shard i/n` (8 x 20 = 160 images)
      device: cpu                      # `wgpu` (or `wgpu:N`) in a `--features wgpu` build; the reference ran on GPUs
      precision: f32                   # `bf16` on a GPU that computes in it (the reference's autocast); f32 on CPUs
  # Quality filtering (paper 3.2): which pixels the student trains on.
  filter:
    kind: filter                       # bit-packed validity masks; a new threshold reruns only filter + cache
    inputs: {teacher: teacher}         # the teacher's views
    with:
      conf_threshold: 0.1              # keep sigmoid(conf) > 0.1 (paper: tau = 0.1)
      edge: depth                      # and drop depth edges, the reference's rule
      rtol: 0.03                       # an edge: (max z - min z) / z > 3% over the window (paper: 3%)
      kernel: 3                        # a 3x3 window
  # The training cache (paper 3.2, "Quality Filtering, Storage"): what `train` reads.
  cache:
    kind: quantize                     # log-depth + rays + confidence coded, poses exact, queryable metadata
    inputs: {teacher: teacher, filter: filter}   # labels and their masks
    with:
      level: 3                         # zstd level of the coded maps (1..19)
