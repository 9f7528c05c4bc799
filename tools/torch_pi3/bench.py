"""Forward-pass benchmark of pi3_torch.Pi3 (the PyTorch baseline for the Rust port).

    python bench.py --device cuda --dtype bf16 --views 20,32,64,128 --height 224 --width 518
    python bench.py --device cpu --tiny          # golden tiny model on its golden input

Full-size released config with random weights (normal(0, 0.02) for weights and embeddings,
zero biases, LayerNorm and LayerScale as constructed), one scene of N views. The model and the
input are plainly cast to --dtype (no autocast). For each N: --warmup untimed passes, then the
median wall time of --repeats passes (torch.cuda.synchronize() around each on cuda), under
torch.inference_mode().

Memory: on cuda the peak of max_memory_allocated / max_memory_reserved over the timed passes
(weights included); on cpu the process's VmHWM after resetting it via /proc/self/clear_refs
(reported in both fields, weights included).

TFLOP/s = forward_flops / seconds, where forward_flops (pi3_torch.py) counts 2 FLOPs per
multiply-add of every matrix product, linear layers, the patch conv, the pixel heads, the camera
MLPs, and attention QK^T + AV as 4*L*L*d per head; norms, activations, softmax, RoPE, exp and
the SVD are not counted. This is the rule of stages/nn/src/flops.rs, so the numbers compare.

Each N prints a table row and a line `RESULT {json}`; a CUDA OOM is reported as a RESULT with
"error": "OOM" and the run continues with the next N.
"""

import argparse
import json
import os
import platform
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pi3_torch import Pi3, forward_flops, released_config, tiny_config  # noqa: E402

DTYPES = {"f32": torch.float32, "bf16": torch.bfloat16, "f16": torch.float16}
GIB = 2.0 ** 30


def random_model(device, dtype):
    """Full-size Pi3 with cheap random weights made directly on `device` (built on meta, so the
    default init of ~1e9 parameters never runs)."""
    with torch.device("meta"):
        model = Pi3(released_config())
    model.to_empty(device=device)
    with torch.no_grad():
        for name, p in model.named_parameters():
            leaf = name.rsplit(".", 1)[-1]
            owner = model.get_submodule(name.rsplit(".", 1)[0]) if "." in name else model
            if isinstance(owner, torch.nn.LayerNorm):
                p.fill_(1.0 if leaf == "weight" else 0.0)
            elif leaf == "gamma":  # LayerScale: its construction value (1.0 enc, 0.01 dec)
                init = model.cfg["encoder" if name.startswith("encoder.") else "decoder"]["layer_scale_init"]
                p.fill_(init)
            elif leaf == "bias":
                p.zero_()
            else:
                p.normal_(0.0, 0.02)
        norm = model.cfg["image_normalization"]
        model.image_mean.copy_(torch.tensor(norm["mean"]).view(1, 3, 1, 1))
        model.image_std.copy_(torch.tensor(norm["std"]).view(1, 3, 1, 1))
    return model.eval().to(dtype)


def tiny_model(device, dtype):
    from safetensors.torch import load_file
    golden = os.path.join(os.environ.get("OTT3R_GOLDEN", os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "golden")), "pi3_tiny")
    model = Pi3(tiny_config(golden)).eval()
    model.load_state_dict(load_file(os.path.join(golden, "weights.safetensors")), strict=True)
    imgs = load_file(os.path.join(golden, "inputs.safetensors"))["imgs"]
    ref = load_file(os.path.join(golden, "outputs.safetensors"))["points"]
    return model.to(device, dtype), imgs.to(device, dtype), ref


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def cpu_peak_gib():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / GIB
    return None


def reset_peak(device):
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    else:
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # resets VmHWM to the current RSS
        except OSError:
            pass


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_one(model, imgs, device, warmup, repeats):
    for _ in range(warmup):
        model(imgs)
    sync(device)
    reset_peak(device)
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        out = model(imgs)
        sync(device)
        times.append(time.perf_counter() - t0)
    if device.type == "cuda":
        alloc = torch.cuda.max_memory_allocated(device) / GIB
        reserved = torch.cuda.max_memory_reserved(device) / GIB
    else:
        alloc = reserved = cpu_peak_gib()
    return statistics.median(times), alloc, reserved, out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--dtype", default="f32", choices=list(DTYPES))
    ap.add_argument("--views", default="20,32,64,128", help="comma list of N")
    ap.add_argument("--height", type=int, default=224)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--tf32", action="store_true",
                    help="allow TF32 matmuls for f32 on cuda (off by default: plain f32)")
    ap.add_argument("--tiny", action="store_true", help="golden tiny model on its golden input")
    args = ap.parse_args()

    device = torch.device(args.device)
    dtype = DTYPES[args.dtype]
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
        torch.set_float32_matmul_precision("high" if args.tf32 else "highest")
    else:
        name = f"cpu {cpu_model()} ({torch.get_num_threads()} threads)"
    torch.manual_seed(0)

    with torch.inference_mode():
        if args.tiny:
            model, imgs, ref = tiny_model(device, dtype)
            cfg, runs = model.cfg, [(imgs.shape[1], imgs.shape[3], imgs.shape[4], imgs)]
        else:
            t0 = time.perf_counter()
            model = random_model(device, dtype)
            sync(device)
            print(f"built full-size model ({sum(p.numel() for p in model.parameters()):,} params) "
                  f"on {name} in {time.perf_counter() - t0:.1f} s", flush=True)
            cfg = model.cfg
            runs = [(int(v), args.height, args.width, None) for v in args.views.split(",")]

        print(f"{'views':>5} {'HxW':>9} {'s/pass':>9} {'img/s':>8} {'TFLOP/s':>8} "
              f"{'alloc GiB':>9} {'resv GiB':>9}", flush=True)
        for n, h, w, imgs in runs:
            rec = {"impl": "torch", "torch": torch.__version__, "device": name,
                   "dtype": args.dtype, "views": n, "height": h, "width": w}
            try:
                if imgs is None:
                    imgs = torch.rand(1, n, 3, h, w, device=device).to(dtype)
                s, alloc, reserved, out = run_one(model, imgs, device, args.warmup, args.repeats)
            except torch.cuda.OutOfMemoryError:
                imgs = out = None
                torch.cuda.empty_cache()
                rec.update({"s_per_pass": None, "images_per_s": None, "peak_alloc_gib": None,
                            "peak_reserved_gib": None, "tflops": None, "error": "OOM"})
                print(f"{n:>5} {f'{h}x{w}':>9}  out of memory", flush=True)
                print("RESULT " + json.dumps(rec), flush=True)
                continue
            tflops = forward_flops(cfg, n, h, w) / s / 1e12
            rec.update({"s_per_pass": s, "images_per_s": n / s, "peak_alloc_gib": alloc,
                        "peak_reserved_gib": reserved, "tflops": tflops})
            if args.tiny:
                rec["points_ratio_vs_golden"] = ((out["points"].double().cpu() - ref.double()).abs().max()
                                                 / ref.double().abs().max()).item()
            elif not all(torch.isfinite(v).all() for v in out.values()):
                rec["warning"] = "non-finite outputs"
            print(f"{n:>5} {f'{h}x{w}':>9} {s:>9.4f} {n / s:>8.2f} {tflops:>8.2f} "
                  f"{alloc:>9.2f} {reserved:>9.2f}", flush=True)
            print("RESULT " + json.dumps(rec), flush=True)
            imgs = out = None


if __name__ == "__main__":
    main()
