#!/usr/bin/env bash
# One stage of a recipe spread over a SLURM job array, against one object-store workdir.
#
#   sbatch --array=0-15 deploy/slurm/shard-array.sbatch recipes/pi3-labels.yaml teacher
#   sbatch --dependency=afterok:<array job id> deploy/slurm/commit.sbatch recipes/pi3-labels.yaml
#
# Every task computes the parts with index mod N = i (N = the array size) and records them;
# none commits. The commit job then finds every part recorded, computes nothing more, and
# writes the stage's commit (and runs whatever is downstream). A task that dies is simply
# resubmitted: committed parts are skipped, the part in flight is redone.
#
# The workdir must be shared by all tasks: `workdir: s3://bucket/prefix` in the recipe (or
# `--set workdir=...`), with AWS_* credentials in the environment (AWS_ENDPOINT for a
# non-AWS S3). Run the stages upstream of STAGE once, unsharded, before the array.
#SBATCH --job-name=ott3r-shard
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=8
#SBATCH --output=ott3r-shard-%A_%a.log
set -euo pipefail
RECIPE=${1:?usage: shard-array.sbatch RECIPE STAGE}
STAGE=${2:?usage: shard-array.sbatch RECIPE STAGE}
: "${SLURM_ARRAY_TASK_ID:?run this with sbatch --array=0-(N-1)}"
N=${SLURM_ARRAY_TASK_COUNT:-$(( SLURM_ARRAY_TASK_MAX + 1 ))}
OTT3R=${OTT3R:-ott3r}
exec "$OTT3R" --no-progress run "$RECIPE" --only "$STAGE" --shard "${SLURM_ARRAY_TASK_ID}/${N}"
