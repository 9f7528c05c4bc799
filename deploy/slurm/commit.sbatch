#!/usr/bin/env bash
# The unsharded run after a shard array: commits the sharded stage (computing any part a
# failed task left undone) and runs the rest of the recipe.
#   sbatch --dependency=afterok:<array job id> deploy/slurm/commit.sbatch RECIPE
#SBATCH --job-name=ott3r-commit
#SBATCH --gres=gpu:1
#SBATCH --output=ott3r-commit-%j.log
set -euo pipefail
RECIPE=${1:?usage: commit.sbatch RECIPE}
OTT3R=${OTT3R:-ott3r}
"$OTT3R" --no-progress run "$RECIPE"
"$OTT3R" status "$RECIPE"
