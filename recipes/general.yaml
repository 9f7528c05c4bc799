# The paper's general student: pi3 pseudo-labels for a multi-dataset corpus (CO3D, MegaDepth,
# ARKitScenes, ScanNet++, Habitat, BlendedMVS; 667K images, 33K 20-view samples) -> the
# ott3r_base student with the paper's training settings (Tab. `tab:7scenes`, "OTT3R (general)").
#   ott3r run recipes/general.yaml --only ingest --only distill --only sample
#   sbatch --array=0-15 deploy/slurm/shard-array.sbatch recipes/general.yaml teacher   # pi3 over many GPUs
#   ott3r run recipes/general.yaml                                                     # commit + the rest
# Placeholders: the manifests folder (one CSV per dataset) and pi3's weights.
name: general
# Shared by every machine of a sharded teacher run when it is `s3://bucket/prefix`.
workdir: ../work/general
# Seeds the strided jitter, the student's initialisation and its batches.
seed: 7
stages:
  # All datasets in one manifest: adding a dataset = adding its CSV (paper 3.2, manifests).
  ingest:
    kind: ingest                       # CSVs -> the manifest table, every row checked
    inputs:
      # Placeholder folder with co3d.csv, megadepth.csv, arkitscenes.csv, scannetpp.csv,
      # habitat.csv, blendedmvs.csv (columns image, scene, dataset; split optional).
      manifest: ../data/manifests      # every *.csv in it
    with:
      on_error: skip                   # at 667K images a bad row should not stop the run: see `ingest.rejected`
      split: train                     # split of CSVs without a `split` column
      # The paper's training mix; other CSVs in the folder (an evaluation set) stay out.
      where: "dataset IN ('co3d', 'megadepth', 'arkitscenes', 'scannetpp', 'habitat', 'blendedmvs')"
  # Dataset distillation: stride grows with scene length (a multi-TB corpus -> 400 GB, paper 3.2).
  distill:
    kind: distill                      # every ceil(T / max_frames)-th frame
    inputs: {manifest: ingest}         # the checked manifest
    with:
      max_frames: 200                  # 1000-frame sequences thinned to 200, 20-frame scenes kept whole
  # Mixed sampling at r = 0.5 (paper 3.2; Fig. `fig:pipeline`).
  sample:
    kind: sample                       # groups of N views per scene
    inputs: {manifest: distill}        # the distilled manifest
    with:
      views: 20                        # N = 20, as the reference
      strategy: mixed                  # Bresenham interleaving: strided when floor((i+1) r) > floor(i r)
      hard_ratio: 0.5                  # half strided (wide baseline), half temporal (Tab. `tab:abl_loss`)
      jitter: 0.35                     # +-35% of the bin width (paper, Training)
      retry_jitter: 0.40               # the reference's redraw jitter when indices collide
      max_samples: 10                  # min(10, floor(T / 20)) per scene: ~1 sample per kept frame / 20
  # pi3 on every sample: 667K images in 3.5 h on 2 GPUs in the paper (Tab. `tab:cache_scaling`).
  teacher:
    kind: teacher                      # local points, confidence logits, poses per view
    inputs: {samples: sample}          # the images of each sample
    with:
      model: pi3                       # the 959M-parameter teacher
      weights: ../weights/pi3/model.safetensors   # placeholder: your copy of pi3's released weights
      resolution: 518x224              # the pipeline's W x H (paper 4.1)
      batch_size: 1                    # samples (of 20 views) per forward pass
      samples_per_part: 8              # 33K samples -> ~4,200 parts to spread with `--shard i/n`
      device: cpu                      # `wgpu` (or `wgpu:N`) in a `--features wgpu` build; the reference ran on GPUs
  # Quality filtering (paper 4.1: tau = 0.1, 3% depth edges).
  filter:
    kind: filter                       # validity masks; retuning reruns only filter + cache
    inputs: {teacher: teacher}         # the pseudo-labels
    with:
      conf_threshold: 0.1              # sigmoid(conf) > 0.1
      edge: depth                      # drop depth-edge pixels
      rtol: 0.03                       # 3% relative depth change over 3x3
  # The training cache: 283 GB for 667K images in the reference's format (paper 3.2).
  cache:
    kind: quantize                     # what `train` reads, queryable by split / dataset / scene
    inputs: {teacher: teacher, filter: filter}   # labels + masks
  # The general student (paper 4.1, Training: 200 epochs, about 8 days on 2 RTX 6000 Ada).
  train:
    kind: train                        # the OTT3R losses, AdamW, warmup + cosine
    inputs: {cache: cache}             # the multi-dataset cache
    with:
      model: ott3r_base                # the 102M student
      encoder_init: ../weights/dune/dune_vits14.safetensors  # DUNE's ViT-S/14 (paper), as DINOv2-layout safetensors
      steps: 412500                    # 200 epochs x 33,000 samples / 16 per step; rescale to your sample count
      lr: 0.0001                       # peak 1e-4 (paper)
      min_lr: 0.00001                  # cosine to 1e-5 (paper)
      warmup_steps: 1000               # linear warmup over 1000 steps (paper)
      weight_decay: 0.01               # AdamW, betas 0.9 / 0.95 (paper)
      grad_clip: 1.0                   # global norm clip 1.0
      # Paper: 2 per GPU x 4 accumulation x 2 GPUs = 16, bf16. On the CPU 2 x 8 keeps the
      # effective 16; on two GPUs (a `--features wgpu` build) write `devices: [wgpu:0, wgpu:1]`,
      # `accumulation: 4` and `precision: bf16` (16 again: 2 x 4 per device x 2 devices).
      batch_size: 2                    # samples per micro-batch
      accumulation: 8                  # 16 samples per optimizer step
      views: 20                        # all 20 views per sample, randomly permuted
      split: train                     # rows whose CSV split is `train`
      # Subsets without relabelling (paper 3.2), e.g. indoor only:
      #   where: "dataset IN ('arkitscenes', 'scannetpp', 'habitat')"
      val_split: test                  # held-out validation: rows whose CSV split is `test`
      val_samples: 16                  # the first 16 test samples, fixed views
      val_every: 2000                  # validation loss every 2000 steps
      checkpoint_every: 2000           # resumable checkpoints (a killed run resumes bit-exactly)
      normal_weight: 1.0               # lambda_normal (paper)
      camera_weight: 0.1               # lambda_cam (paper; the reference's base config uses 0.2)
      conf_weight: 0.05                # lambda_conf (paper)
      conf_mode: hybrid                # hybrid BCE / L1 confidence loss (Tab. `tab:abl_loss`)
