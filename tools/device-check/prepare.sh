#!/usr/bin/env bash
# Run HERE (the dev machine, with Rust and internet to the package registries), before a
# session's one device call: builds the GPU binaries the device check needs (the GPU machine
# has no Rust toolchain) and fetches the Vulkan loader, into `.devkit/` (git-ignored; name it in
# the device call's `carry`). See README.md beside this file.
set -euo pipefail
cd "$(dirname "$0")/../.."
root=$PWD
kit=$root/.devkit
target=${CARGO_TARGET_DIR:-$root/target}
rm -rf "$kit" && mkdir -p "$kit/bin" "$kit/gl"

# Release builds with the wgpu backend: the pi3 bench, the training-step bench and the nn test
# suite (golden parity on every built backend, device-pool test).
export CARGO_TARGET_DIR=$target
msg=$(mktemp)
cargo build --release -p ott3r-nn --features wgpu --bench pi3 --bench train_step --message-format=json >"$msg"
cargo test --release -p ott3r-nn --features wgpu --no-run --message-format=json >>"$msg"
# The executables cargo just built, by target name (bench and test binaries carry a hash).
python3 - "$msg" "$kit/bin" <<'PY'
import json, shutil, sys
msg, out = sys.argv[1], sys.argv[2]
want = {("bench", "pi3"): "pi3", ("bench", "train_step"): "train_step", ("test", "suite"): "nn_suite", ("lib", "ott3r_nn"): "nn_unit"}
got = {}
for line in open(msg):
    try:
        m = json.loads(line)
    except ValueError:
        continue
    if m.get("reason") != "compiler-artifact" or not m.get("executable"):
        continue
    t = m["target"]
    key = (t["kind"][0], t["name"])
    if key in want:
        got[want[key]] = m["executable"]
missing = set(want.values()) - set(got)
if missing:
    sys.exit(f"prepare: cargo built no executable for {sorted(missing)}")
for name, exe in got.items():
    shutil.copy(exe, f"{out}/{name}")
PY
rm -f "$msg"
strip "$kit"/bin/*
xz -T0 -6 "$kit"/bin/*

# The Vulkan loader and EGL/GL dispatch libraries the GPU image may lack (its NVIDIA driver
# brings the ICD itself), as the device README advises.
(cd "$kit/gl" && apt-get download libvulkan1 >/dev/null)
du -sh "$kit"/bin/* "$kit"/gl/*
echo "prepared $kit ($(du -sh "$kit" | cut -f1)); the device call: carry [\".devkit\"], command 'bash tools/device-check/run.sh'"
