# COLMAP's sparse SfM on a Strecha multi-view scene (fountain-P11: 11 photos, 3072x2048) at full
# resolution, scored against the laser-scan cameras like every other pose estimate here
# (RRA / RTA / AUC over all view pairs, unregistered views count as failures).
#   python3 tools/strecha/manifest.py /path/to/fountain-P11 work/strecha/fountain-P11.csv
#   ott3r run recipes/strecha-colmap.yaml
#   ott3r query recipes/strecha-colmap.yaml "SELECT * FROM colmap"
name: strecha-colmap
workdir: ../work/strecha                # relative to this file: work/strecha/ at the repository root
seed: 7                                 # unused by these stages; kept for `--set` experiments
stages:
  # The manifest CSV the tool writes (K and camera-to-world pose per image).
  ingest:
    kind: ingest                        # the manifest table
    inputs: {manifest: ../work/strecha/fountain-P11.csv} # placeholder: the tool's output (or `--set`)
  # Every image of the scene in one sample.
  sample:
    kind: sample                        # one group of views
    inputs: {manifest: ingest}          # the 11 photos
    with: {views: 11, strategy: temporal, max_samples: 1, short_scenes: fewer} # all of them, in order
  colmap:
    kind: colmap                        # feature extraction, exhaustive matching, mapping
    inputs: {samples: sample, ground_truth: ingest} # scored against the laser-scan cameras
    with: {split: test}                 # the tool writes split `test`; COLMAP must be installed
