#!/usr/bin/env bash
# The unsharded run after a shard array: commits the sharded stage (computing any part a
# failed task left undone) and runs the rest of the recipe.
#   sbatch --dependency=afterany:<array job id> [-c N --gres=...] deploy/slurm/commit.sbatch RECIPE [ott3r run args...]
# `afterany` starts it even when some array tasks failed, so it finishes their parts on its
# own resources (give it the array's `-c` / `--gres`); use `afterok` to stop instead and resubmit the failed tasks. Pass the same WORKDIR
# and extra arguments as the array, or the fingerprints differ and the parts are not reused.
#SBATCH --job-name=ott3r-commit
#SBATCH --output=ott3r-commit-%j.log
set -euo pipefail
RECIPE=${1:?usage: commit.sbatch RECIPE [ott3r run args...]}
shift
SET_WORKDIR=()
if [ -n "${WORKDIR:-}" ]; then SET_WORKDIR=(--set "workdir=$WORKDIR"); fi
OTT3R=${OTT3R:-ott3r}
"$OTT3R" --no-progress run "$RECIPE" ${SET_WORKDIR[@]+"${SET_WORKDIR[@]}"} "$@"
# `status` takes the `--set` overrides only.
SETS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --set) SETS+=(--set "${2:?--set needs KEY=VALUE}"); shift 2 ;;
    --set=*) SETS+=("$1"); shift ;;
    *) shift ;;
  esac
done
"$OTT3R" status "$RECIPE" ${SET_WORKDIR[@]+"${SET_WORKDIR[@]}"} ${SETS[@]+"${SETS[@]}"}
