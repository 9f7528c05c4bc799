#!/usr/bin/env bash
# Export benchmark: wall time and peak RSS of the `export` stage on one long scene.
#   tools/export-bench/run.sh FRAMES BINARY [BINARY ...]
# Runs the whole recipe once with the first binary (the inputs, and a warm-up export), then times `--only export --force` with each
# binary in turn (twice, interleaved), so the figures compare in one run on one machine.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
frames="$1"; shift
recipe="$here/recipe.yaml"
"$1" run "$recipe" --set synthetic.frames="$frames" -q >/dev/null
for round in 1 2; do
  for bin in "$@"; do
    out=$( { /usr/bin/time -f "%e %M" "$bin" run "$recipe" --set synthetic.frames="$frames" --only export --force -q >/dev/null; } 2>&1 | tail -1)
    read -r secs kib <<<"$out"
    echo "RESULT frames=$frames binary=$bin round=$round seconds=$secs peak_rss_mib=$((kib / 1024))"
  done
done
