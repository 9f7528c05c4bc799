# The export benchmark: one long synthetic walk-through, exported in overlapping chunks.
# `run.sh` runs the `export` stage alone with each binary it is given and reports the wall
# time and the peak resident memory; the scene's length is `--set synthetic.frames=N`.
name: export-bench
workdir: ../../work/export-bench
seed: 3
stages:
  synthetic:
    kind: synthetic
    with: {scenes: 1, frames: 200, width: 320, height: 240, kinds: [room], test_scenes: 1}
  ingest:
    kind: ingest
    inputs: {manifest: synthetic.frames}
  sample:
    kind: sample
    inputs: {manifest: ingest}
    with: {strategy: chunks, views: 16, overlap: 4}
  teacher:
    kind: teacher
    inputs: {samples: sample, manifest: ingest}
    with: {model: ground_truth, samples_per_part: 4}
  export:
    kind: export
    inputs: {teacher: teacher}
    with: {align: chunks, gauge: first_camera, conf_threshold: 0.0}
