#!/usr/bin/env bash
# One stage of a recipe spread over a SLURM job array, against one object-store workdir.
#
#   ott3r run recipes/pi3-labels.yaml --only ingest --only distill --only sample   # upstream, once
#   jid=$(sbatch --parsable --array=0-15 --requeue -c 8 --gres=gpu:1 deploy/slurm/shard-array.sbatch recipes/pi3-labels.yaml teacher)
#   sbatch --dependency=afterany:$jid -c 8 --gres=gpu:1 deploy/slurm/commit.sbatch recipes/pi3-labels.yaml
#
# No resources are fixed here: give `-c`, `--gres`, `--mem`, `--partition`, `--time` to sbatch
# as your cluster wants them (a CPU-only cluster: no `--gres`; the recipe's `device:` decides
# whether a GPU is needed, and a missing one is a named error). ott3r's threads follow `-c`
# (SLURM_CPUS_PER_TASK) unless RAYON_NUM_THREADS is set.
#
# Preemption: on SIGTERM (scancel, preemption, `scontrol requeue`) ott3r takes no further
# part, finishes the one in flight (at most OTT3R_TERM_GRACE seconds, default 20: keep it
# under the cluster's KillWait) and exits 75; with `--requeue` and `RequeueExit=75` in
# slurm.conf the task goes back to the queue and redoes only what is not recorded. A task
# whose node died leaves its lock behind; the next run takes it over once it has not been
# renewed for OTT3R_LOCK_LEASE seconds (default 120).
#
# Array task k computes the parts with index mod N = k and records them; none commits. N is
# the number of tasks in the array and k the task's position in it (0-based), so
# `--array=0-15`, `--array=1-16` and `--array=0-15%4` (at most 4 at once) all mean 16 shards.
# The commit job then finds every part recorded, computes only what a failed task left
# undone, writes the stage's commit, and runs whatever is downstream. A task that dies can
# simply be resubmitted: committed parts are skipped, the part in flight is redone.
#
# The workdir must be shared by all tasks: `workdir: s3://bucket/prefix` in the recipe, or
# WORKDIR=s3://bucket/prefix in the environment (sbatch passes it on), with AWS_ACCESS_KEY_ID,
# AWS_SECRET_ACCESS_KEY, AWS_REGION (and AWS_ENDPOINT, AWS_ALLOW_HTTP=true for a non-AWS
# S3). The recipe's relative paths (manifest CSV, weights) resolve against the recipe's
# folder on the node, so it must be on a shared filesystem. Arguments after STAGE go to
# `ott3r run` unchanged (e.g. `--set teacher.batch_size=4`); give the commit job the same.
#SBATCH --job-name=ott3r-shard
#SBATCH --output=ott3r-shard-%A_%a.log
set -euo pipefail
RECIPE=${1:?usage: shard-array.sbatch RECIPE STAGE [ott3r run args...]}
STAGE=${2:?usage: shard-array.sbatch RECIPE STAGE [ott3r run args...]}
shift 2
: "${SLURM_ARRAY_TASK_ID:?run this with sbatch --array=A-B}"
: "${SLURM_ARRAY_TASK_MIN:?run this with sbatch --array=A-B}"
: "${SLURM_ARRAY_TASK_MAX:?run this with sbatch --array=A-B}"
STEP=${SLURM_ARRAY_TASK_STEP:-1}
# Shard index and count from the array's range (A-B or A-B:STEP), whatever its first index.
I=$(( (SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN) / STEP ))
N=$(( (SLURM_ARRAY_TASK_MAX - SLURM_ARRAY_TASK_MIN) / STEP + 1 ))
if [ -n "${SLURM_ARRAY_TASK_COUNT:-}" ] && [ "$SLURM_ARRAY_TASK_COUNT" -ne "$N" ]; then
  echo "shard-array.sbatch: the array is not a plain range A-B[:STEP] ($SLURM_ARRAY_TASK_COUNT tasks, range says $N)" >&2
  exit 2
fi
SET_WORKDIR=()
if [ -n "${WORKDIR:-}" ]; then SET_WORKDIR=(--set "workdir=$WORKDIR"); fi
OTT3R=${OTT3R:-ott3r}
echo "ott3r shard $I/$N of stage $STAGE (array task $SLURM_ARRAY_TASK_ID)" >&2
exec "$OTT3R" --no-progress run "$RECIPE" --only "$STAGE" --shard "$I/$N" ${SET_WORKDIR[@]+"${SET_WORKDIR[@]}"} "$@"
