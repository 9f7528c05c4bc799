"""Check pi3_torch.Pi3 against the reference's golden tensors (tests/golden/pi3_tiny).

    python check_golden.py            # golden root: $OTT3R_GOLDEN or ../../tests/golden

1. Tiny model from config.json, weights.safetensors loaded strictly, inputs run in float32 on
   CPU; every tensor of outputs.safetensors must be produced and satisfy
   max|ours - ref| <= 1e-5 * max|ref| (debug.decoder_pos: exactly equal, int64).
2. Same in float64 against outputs_fp64.safetensors at 1e-10 (when the file is there).
3. Full-size model built on the meta device: 958,696,732 parameters, and state_dict names,
   shapes, order and buffers equal full_checkpoint_keys.txt.
4. Permuting the views permutes every output (the model is view-equivariant).
Exit status 1 on any failure.
"""

import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pi3_torch import Pi3, released_config, tiny_config  # noqa: E402

try:
    from safetensors.torch import load_file
except ImportError:  # numpy-only safetensors install
    from safetensors.numpy import load_file as _np_load

    def load_file(path):
        return {k: torch.from_numpy(v) for k, v in _np_load(path).items()}

HERE = os.path.dirname(os.path.abspath(__file__))
GOLDEN = os.path.join(os.environ.get("OTT3R_GOLDEN", os.path.join(HERE, "..", "..", "tests", "golden")),
                      "pi3_tiny")

failures = []


def ratio(ours, ref):
    ref64, ours64 = ref.double(), ours.detach().double()
    return ((ours64 - ref64).abs().max() / ref64.abs().max().clamp_min(1e-300)).item()


def compare(outputs, golden, tol, label):
    worst = {}
    for name, ref in golden.items():
        if name not in outputs:
            print(f"{label} {name:32s} MISSING")
            failures.append(f"{label} {name} missing")
            continue
        ours = outputs[name]
        if tuple(ours.shape) != tuple(ref.shape):
            print(f"{label} {name:32s} shape {tuple(ours.shape)} != {tuple(ref.shape)}")
            failures.append(f"{label} {name} shape")
            continue
        if name == "debug.decoder_pos":
            ok = ours.dtype == torch.int64 and torch.equal(ours, ref)
            print(f"{label} {name:32s} {str(list(ref.shape)):18s} {'exact' if ok else 'DIFFERENT'}")
            if not ok:
                failures.append(f"{label} {name}")
            continue
        r = ratio(ours, ref)
        ok = r <= tol
        print(f"{label} {name:32s} {str(list(ref.shape)):18s} {r:.2e}{'' if ok else '  FAIL'}")
        if not ok:
            failures.append(f"{label} {name} {r:.2e}")
        group = name.split(".")[1].rstrip("0123456789") if name.startswith("debug.") else "outputs"
        worst[group] = max(worst.get(group, 0.0), r)
    print(f"{label} worst ratio per group: " + ", ".join(f"{g} {r:.1e}" for g, r in worst.items()))
    return worst


def golden_run(dtype, out_file, tol, label):
    model = Pi3(tiny_config(GOLDEN)).eval()
    model.load_state_dict(load_file(os.path.join(GOLDEN, "weights.safetensors")), strict=True)
    model.to(dtype)
    imgs = load_file(os.path.join(GOLDEN, "inputs.safetensors"))["imgs"].to(dtype)
    with torch.no_grad():
        out = model(imgs, debug=True)
    compare(out, load_file(os.path.join(GOLDEN, out_file)), tol, label)
    return model, imgs, out


def check_full_layout():
    with torch.device("meta"):
        model = Pi3(released_config())
    sd = model.state_dict()
    buffers = {n for n, _ in model.named_buffers()}
    want, total = [], None
    with open(os.path.join(GOLDEN, "full_checkpoint_keys.txt")) as f:
        for line in f:
            name, rest = line.split(" ", 1)
            if name == "total_parameters":
                total = int(rest)
            elif "[" in rest:
                shape = json.loads(rest[:rest.index("]") + 1])
                want.append((name, shape, "buffer" in rest))
    have = [(n, list(t.shape), n in buffers) for n, t in sd.items()]
    n_params = sum(p.numel() for p in model.parameters())
    cfg_total = json.load(open(os.path.join(GOLDEN, "config.json")))["num_parameters_full"]
    ok_keys = have == want
    ok_count = n_params == total == cfg_total == 958_696_732
    print(f"full size: {n_params:,} parameters (keys file {total:,}, config {cfg_total:,}) "
          f"{'ok' if ok_count else 'FAIL'}; state_dict {len(have)} entries vs {len(want)}: "
          f"{'names, shapes, order, buffers equal' if ok_keys else 'DIFFERENT'}")
    if not ok_keys:
        for a, b in zip(have, want):
            if a != b:
                print("  first difference: ours", a, "file", b)
                break
        failures.append("full-size key layout")
    if not ok_count:
        failures.append("full-size parameter count")


def check_permutation(model, imgs, out):
    perm = torch.arange(imgs.shape[1]).roll(1)  # [2, 0, 1] for the golden 3 views
    with torch.no_grad():
        pout = model(imgs[:, perm])
    worst = 0.0
    for name in ("points", "local_points", "conf", "camera_poses"):
        r = ratio(pout[name], out[name][:, perm])
        worst = max(worst, r)
        print(f"permuted views {perm.tolist()}: {name:14s} {r:.2e}")
    if worst > 1e-5:
        failures.append(f"view permutation {worst:.2e}")


def main():
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, golden {os.path.normpath(GOLDEN)}")
    model, imgs, out = golden_run(torch.float32, "outputs.safetensors", 1e-5, "f32")
    if os.path.exists(os.path.join(GOLDEN, "outputs_fp64.safetensors")):
        golden_run(torch.float64, "outputs_fp64.safetensors", 1e-10, "f64")
    check_full_layout()
    check_permutation(model, imgs, out)
    if failures:
        print("FAILED:", "; ".join(failures))
        sys.exit(1)
    print("all checks passed")


if __name__ == "__main__":
    main()
