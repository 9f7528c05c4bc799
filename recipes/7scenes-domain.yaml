# The paper's domain specialisation on 7-Scenes (Tab. `tab:7scenes`, "OTT3R (domain)"): pi3
# pseudo-labels for the training split -> an ott3r_base student trained from scratch on them
# -> the student and the pi3 teacher scored the same way on the held-out test sequences.
#   ott3r run recipes/7scenes-domain.yaml
#   ott3r query recipes/7scenes-domain.yaml "SELECT avg(acc), avg(comp), avg(abs_rel_median) FROM student_eval"
# Placeholders: the 7-Scenes folder (each seq-XX.zip unzipped in place) and pi3's weights.
name: 7scenes-domain
# Where the datasets land (or `s3://bucket/prefix`, shared by sharded teacher runs).
workdir: ../work/7scenes-domain
# Seeds the strided jitter and the student's initialisation and batches.
seed: 7
stages:
  # The dataset from its own layout: <scene>/seq-XX/frame-NNNNNN.{color.png,depth.png,pose.txt}.
  dataset:
    kind: dataset                      # manifest with depth (mm), poses, intrinsics + empty clouds/masks outputs
    with:
      format: 7scenes                  # Microsoft RGB-D 7-Scenes, raw release
      root: ../data/7scenes            # placeholder: the folder holding chess/, fire/, heads/, ...
      check_files: true                # open every image header and depth map size
      # split from each scene's TrainSplit.txt / TestSplit.txt (26K training frames)
  # Training samples: the training split only (paper 4.1: "from scratch on pseudo-labels
  # generated from the 7-Scenes training split"); no distillation, all 26K frames are labelled.
  sample:
    kind: sample                       # groups of N views per sequence
    inputs: {manifest: dataset.manifest}   # the dataset's manifest
    with:
      where: "split = 'train'"         # the test sequences stay unseen until evaluation
      views: 20                        # N = 20 views, as the reference
      strategy: mixed                  # strided (wide baseline) and temporal samples interleaved
      hard_ratio: 0.5                  # r = 0.5; temporal-only training collapses completion 9x (Tab. `tab:abl_loss`)
      jitter: 0.35                     # +-35% of the bin width (paper, Training)
      max_samples: 50                  # floor(1000 / 20) = 50 per sequence: 1,300 samples, each frame once (26K images)
  # pi3 pseudo-labels (the "26K-image domain-specific cache in under 10 minutes", paper 3.2).
  teacher:
    kind: teacher                      # local points, confidence logits, poses per view
    inputs: {samples: sample}          # pi3 reads only the images
    with:
      model: pi3                       # the 959M-parameter teacher
      weights: ../weights/pi3/model.safetensors   # placeholder: your copy of pi3's model.safetensors
      resolution: 518x224              # the pipeline's W x H (paper: everything at 518x224)
      samples_per_part: 8              # unit of resume and of `--shard i/n`
      device: cpu                      # `wgpu` (or `wgpu:N`) in a `--features wgpu` build; the reference ran on GPUs
  # The paper's quality filter.
  filter:
    kind: filter                       # validity masks
    inputs: {teacher: teacher}         # the pseudo-labels
    with:
      conf_threshold: 0.1              # sigmoid(conf) > 0.1 (tau = 0.1)
      edge: depth                      # no depth-edge pixels
      rtol: 0.03                       # 3% relative depth change over 3x3
  # The training cache.
  cache:
    kind: quantize                     # what `train` reads
    inputs: {teacher: teacher, filter: filter}   # labels + masks
  # The domain student (paper 4.1, Training: 7-Scenes specialisation, about 23 h on 2 GPUs).
  train:
    kind: train                        # distils the student with the OTT3R losses
    inputs: {cache: cache}             # the 7-Scenes training cache
    with:
      model: ott3r_base                # the 102M student (12-block 512-d decoder, 4-block heads)
      # "from scratch": not from the general student, but with a pretrained encoder. The paper
      # uses DUNE's ViT-S/14; any DINOv2-layout safetensors file works (DUNE's .pth converted,
      # or dinov2_vits14_reg); without these two lines the encoder starts random.
      encoder_init: ../weights/dune/dune_vits14.safetensors  # your converted encoder weights
      encoder_prefix: ""               # key prefix of the ViT tensors in that file (DINOv2 layout: none)
      steps: 40625                     # 500 epochs x 1,300 samples / 16 per step (paper: 500 epochs)
      lr: 0.00005                      # the reference's 5e-5 for this run (the paper names only the minimum)
      min_lr: 0.000001                 # cosine floor 1e-6 (paper)
      warmup_steps: 300                # the reference's linear warmup for this run
      weight_decay: 0.01               # AdamW, betas 0.9 / 0.95 (paper)
      grad_clip: 1.0                   # global norm clip (paper)
      # Paper: batch 2 per GPU x 4 accumulation x 2 GPUs = 16. On the CPU 2 x 8 accumulation
      # gives the same effective 16; on two GPUs (a `--features wgpu` build) write
      # `devices: [wgpu:0, wgpu:1]`, `accumulation: 4`, `precision: bf16`.
      batch_size: 2                    # samples per micro-batch
      accumulation: 8                  # micro-batches per optimizer step: 16 samples per step
      views: 20                        # all 20 views, randomly permuted (pose cannot be read from the order)
      split: train                     # train on the training split (the whole cache)
      # The cache holds no test sequence, so validation watches 4 fixed training samples;
      # held-out scores come from the eval stages below.
      val_split: train                 # a fit monitor, not a held-out score
      val_samples: 4                   # fixed samples, fixed views
      val_every: 1000                  # validation loss every 1000 steps
      checkpoint_every: 1000           # a killed run resumes from the last of these, bit-exactly
      normal_weight: 1.0               # lambda_normal (paper)
      camera_weight: 0.1               # lambda_cam (paper; the reference's base config uses 0.2)
      conf_weight: 0.05                # lambda_conf (paper)
      conf_mode: hybrid                # the hybrid confidence loss (Tab. `tab:abl_loss`)
  # ---- Evaluation (paper 4.2, Multi-view Reconstruction; pi3's protocol) ----
  # Keyframes: every 20th frame of each test sequence (paper: "keyframe interval is 20").
  eval_frames:
    kind: distill                      # thins each sequence with a fixed stride
    inputs: {manifest: dataset.manifest}   # all of 7-Scenes, with ground truth
    with:
      where: "split = 'test'"          # the held-out test sequences
      stride: 20                       # keyframe interval 20: 1000 frames -> 50 keyframes
  # One sample per test sequence holding all its keyframes, in order.
  eval_sample:
    kind: sample                       # the evaluation inputs
    inputs: {manifest: eval_frames}    # the keyframes
    with:
      strategy: temporal               # consecutive keyframes, no jitter
      views: 50                        # 1000-frame sequences: all 50 keyframes in one sample
      max_samples: 1                   # one sample per sequence
      short_scenes: fewer              # 500-frame stairs sequences: one sample of their 25 keyframes
  # The domain student on the keyframes.
  student:
    kind: teacher                      # any model's predictions are written like the teacher's
    inputs: {samples: eval_sample, student: train}   # the trained student's weights
    with:
      model: student                   # the `train` stage's student.safetensors + student.json
      resolution: 518x224              # same input size as the teacher (paper: evaluation at 518x224)
      batch_size: 1                    # one 50-view sample per forward pass
      samples_per_part: 1              # one test sequence per part
  # Every predicted pixel is scored (no confidence or edge filtering), as in the demo.
  student_filter:
    kind: filter                       # masks that keep everything
    inputs: {teacher: student}         # the student's predictions
    with:
      conf_threshold: 0.0              # keep every confidence
      edge: none                       # keep edges
  student_cache:                       # the student's predictions as a cache
    kind: quantize                     # eval reads predictions from a cache
    inputs: {teacher: student, filter: student_filter}   # predictions + keep-all masks
  # Depth AbsRel / delta1, relative pose, and Sim3 + ICP accuracy / completion / NC in metres.
  # The 518x224 predictions meet 7-Scenes' 640x480 depth by nearest-neighbour sampling of the
  # ground truth under each prediction pixel (schemas/eval.md).
  student_eval:
    kind: eval                         # the paper's metrics per sample
    inputs: {predictions: student_cache, ground_truth: dataset.manifest}   # vs 7-Scenes' depth and poses
    with:
      split: test                      # the test sequences
      icp_threshold: 0.1               # ICP correspondences within 0.1 m (pi3's protocol)
      max_points: 20000                # correspondences per sample, every k-th valid pixel
  # The reference point: the pi3 teacher on the same keyframes, scored the same way
  # (paper: pi3 1.52 / 2.03 cm accuracy / completion; domain student 6.16 / 2.84).
  pi3_eval_labels:
    kind: teacher                      # pi3 predictions on the keyframes
    inputs: {samples: eval_sample}     # the same evaluation samples
    with:
      model: pi3                       # the teacher
      weights: ../weights/pi3/model.safetensors   # placeholder, as above
      resolution: 518x224              # same input size as the student
      samples_per_part: 1              # one test sequence per part
  pi3_filter:                          # pi3's keep-all masks
    kind: filter                       # keep every pixel, like the student's
    inputs: {teacher: pi3_eval_labels} # pi3's predictions
    with:
      conf_threshold: 0.0              # no confidence filtering
      edge: none                       # no edge filtering
  pi3_cache:                           # pi3's predictions as a cache
    kind: quantize                     # predictions as a cache
    inputs: {teacher: pi3_eval_labels, filter: pi3_filter}   # predictions + keep-all masks
  pi3_eval:                            # pi3's scores: the reference point
    kind: eval                         # the same metrics (same resolution caveat as student_eval)
    inputs: {predictions: pi3_cache, ground_truth: dataset.manifest}   # vs the same ground truth
    with:
      split: test                      # the test sequences
      icp_threshold: 0.1               # 0.1 m
      max_points: 20000                # same point budget as the student
