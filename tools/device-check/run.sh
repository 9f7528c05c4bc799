#!/usr/bin/env bash
# Run ON THE GPU MACHINE (device tool), from the repository root, after prepare.sh here:
#   run(command="bash tools/device-check/run.sh", carry=[".devkit"], timeout_s=560)
# Every step has its own time cap, and the whole script a deadline (DEADLINE_S, default 540 s:
# a step gets at most what is left, and steps with under 10 s left are skipped), so the script
# ends inside the call's limit and always leaves what it measured in $OUT: log.txt
# (everything), results.jsonl (the RESULT lines of both implementations) and smi.csv
# (nvidia-smi's memory.used every 100 ms, both implementations). STEP_SCALE=0.5 halves the
# caps for a hurried rerun. The GPU backends measured are those the binaries carry
# (`.devkit/backends`, written by prepare.sh: `wgpu cuda` by default); BACKENDS=cuda limits
# the benchmarks to some of them (the parity test always covers every built backend).
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-/tmp/device-check-out}
mkdir -p "$OUT"
log=$OUT/log.txt
exec > >(tee -a "$log") 2>&1
scale=${STEP_SCALE:-1}
deadline=$((SECONDS + ${DEADLINE_S:-540}))
cap() { python3 -c "print(int($1 * $scale))"; }
step() { # step NAME SECONDS CMD...: run CMD under a time cap, keep its RESULT lines
  local name=$1 secs left; secs=$(cap "$2"); shift 2
  left=$((deadline - SECONDS))
  if [ "$left" -lt 10 ]; then
    echo "=== $name: skipped, the deadline is reached"
    return
  fi
  [ "$secs" -gt "$left" ] && secs=$left
  echo "=== $name (cap ${secs}s) $(date +%T)"
  local t0=$SECONDS
  timeout -k 5 "$secs" "$@" 2>&1 | tee "$OUT/step.txt"
  local rc=${PIPESTATUS[0]}
  grep '^RESULT ' "$OUT/step.txt" | sed "s/^RESULT //" >>"$OUT/results.jsonl"
  echo "=== $name: rc $rc, $((SECONDS - t0)) s"
}

# Binaries (built on the dev machine by prepare.sh) and the Vulkan loader.
kit=.devkit
[ -f $kit/bin.tar.xz ] || { echo "no $kit/bin.tar.xz: run tools/device-check/prepare.sh here and carry .devkit"; exit 2; }
mkdir -p /tmp/kit && python3 - $kit/bin.tar.xz /tmp/kit <<'PY'
import sys, tarfile
kw = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
tarfile.open(sys.argv[1], "r:xz").extractall(sys.argv[2], **kw)
PY
chmod +x /tmp/kit/*
backends=${BACKENDS:-$(cat $kit/backends 2>/dev/null || echo wgpu)}
echo "=== GPU backends: $backends (built: $(cat $kit/backends 2>/dev/null || echo wgpu))"
if ! ldconfig -p | grep -q libvulkan.so.1; then for f in $kit/gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
if [ -z "${VK_DRIVER_FILES:-}" ] && [ -f /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json ]; then
  export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
fi
export OTT3R_GOLDEN=$PWD/tests/golden
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import torch; print('torch', torch.__version__, torch.cuda.get_device_name(0))"
nvidia-smi --query-gpu=timestamp,memory.used --format=csv,noheader,nounits -lms 100 >"$OUT/smi.csv" &
smi=$!

# 1. Correctness on the real GPU: golden parity (f32, every output and intermediate within
#    1e-5 x max|ref|) on every built backend (cpu, wgpu, cuda), the device-pool tests, bf16.
#    The first pass on each GPU backend compiles its kernels (cuda: through LLVM to PTX).
step parity 75 /tmp/kit/nn_suite golden_parity --nocapture
step device_pool 20 /tmp/kit/nn_unit device::tests --nocapture

# 2. Throughput at N = 20 (images/s), then memory at N = 32/64/128, ours (burn, per backend)
#    and PyTorch (tools/torch_pi3, same network, SDPA kernels), f32 and bf16, 518x224, random
#    weights. N = 20 of every backend comes first, so a call that runs short keeps the issue's
#    headline figure.
# Vulkan drivers may store bf16 without computing in it (burn then refuses it): ours falls
# back to f16, the other half-precision type, and says so in the log.
declare -A half
for b in $backends; do
  half[$b]=bf16
  if ! timeout 30 /tmp/kit/pi3 --device "$b" --precision bf16 --preset tiny --views 1 --repeats 1 --warmup 0 >/dev/null 2>&1; then
    half[$b]=f16
    echo "=== $b refuses bf16 here: ours runs f16 where torch runs bf16"
  fi
done
for dt in f32 bf16; do
  for b in $backends; do
    odt=$dt; [ $dt = bf16 ] && odt=${half[$b]}
    step "ours $b $odt N=20" 55 /tmp/kit/pi3 --device "$b" --precision $odt --views 20 --repeats 3
  done
  step "torch $dt N=20" 35 python3 tools/torch_pi3/bench.py --device cuda --dtype $dt --views 20 --repeats 3
done
# f32 attention is composed from matmul + softmax on GPUs (cubecl's flash kernels would round it
# to f16), so ours in f32 at N = 128 does 18 global layers of ~2,900 score pieces: a longer cap.
for dt in f32 bf16; do
  big=70; [ $dt = f32 ] && big=100
  for b in $backends; do
    odt=$dt; [ $dt = bf16 ] && odt=${half[$b]}
    step "ours $b $odt N=32,64,128" $big /tmp/kit/pi3 --device "$b" --precision $odt --views 32,64,128 --repeats 1
  done
  step "torch $dt N=32,64,128" 35 python3 tools/torch_pi3/bench.py --device cuda --dtype $dt --views 32,64,128 --repeats 1
done

# 3. The student's training step (ott3r_base, 518x224) against PyTorch on the same GPU
#    (tools/torch_train/bench.py: the same network, batch, losses, clip and AdamW), at 8 and
#    32 views, f32 and bf16 (the Rust bench runs an f32 row, then a bf16 row). N = 8 of every
#    side first, so a call that runs short keeps the smaller comparison. At N = 32 the
#    composed f32 attention of burn's autodiff keeps every head's [L, L] scores for the
#    backward (L = 32 x 597): an out-of-memory error there is a result, logged as such.
for n in 8 32; do
  for b in $backends; do
    OTT3R_BENCH_VIEWS=$n OTT3R_BENCH_DEVICES=$b OTT3R_BENCH_PRESETS=ott3r_base OTT3R_BENCH_BF16=1 \
      OTT3R_BENCH_STEPS=2 step "train step $b N=$n" 60 /tmp/kit/train_step
  done
  for dt in f32 bf16; do
    step "torch train step $dt N=$n" 40 python3 tools/torch_train/bench.py --device cuda \
      --preset ott3r_base --dtype $dt --views $n --steps 2
  done
done

kill $smi 2>/dev/null
rm -f "$OUT/step.txt"
echo "=== done $(date +%T); results: $OUT/results.jsonl"
