"""One OTT3R student training step in PyTorch, timed as `stages/nn/benches/train_step.rs` times
the Rust one (a baseline tool, not the product).

    python bench.py --preset tiny --steps 1                       # CPU, f32, 2 threads
    python bench.py --preset ott3r_small --steps 3 --device cuda --dtype bf16
    python bench.py --preset ott3r_small --forward-only-no-grad --views 8,32

Training (default): the Rust bench's batch (1 sample x 4 views at 518x224: the plane
z = 2 + 0.3 x of camera 0 seen by four cameras shifted 0.1 along x; the same image, point,
confidence 0.9, all-valid mask and pose formulas), the Rust trainer's settings
(`TrainConfig::default()` with the bench's `warmup_steps: 0, total_steps: 1000`: lr 1e-4 at
step 0 then cosine to 1e-5, AdamW betas (0.9, 0.95), eps 1e-8, weight decay 0.01 on every
parameter, global-norm clip 1.0, `LossWeights::ott3r_base()`: normal 1, camera 0.2,
confidence 0.05 hybrid, translation weight 100 in point units). One step = batch check +
forward + OTT3R loss (ott3r_loss.py) + loss read-back + backward + gradient norms + clip +
AdamW, as `Trainer::step`. One untimed warm-up step, then --steps timed steps (median), then
one no-grad forward + loss on the same batch ("fwd+loss", as the Rust bench's `eval_loss`).

--forward-only-no-grad: inference forward under torch.no_grad() for each N of --views, as
`stages/nn/benches/pi3.rs --preset P` does it: the same LCG noise input [1, N, 3, 224, 518],
one untimed 1-view pass first, then per N --warmup untimed and --repeats timed passes
(median), outputs read back to the host.

Peak memory: the process's VmHWM (reset via /proc/self/clear_refs before the model is built,
as the Rust bench resets it before `Trainer::new`; the Python interpreter and torch's libraries
are in it, `rss_start_gib` says how much was resident at the reset); on cuda also
torch.cuda.max_memory_allocated / max_memory_reserved (peak) and memory_reserved (now, as the
Rust bench's `device0_reserved_gib`).

Prints a table row and one `RESULT {json}` line with the Rust bench's keys (plus
"impl": "torch" and a few more).
"""

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "torch_pi3"))
import ott3r_loss as L  # noqa: E402
from student import build_student, param_count, preset_config  # noqa: E402
from pi3_torch import forward_flops  # noqa: E402

W, H = 518, 224
GIB = float(1 << 30)
DTYPES = {"f32": torch.float32, "bf16": torch.bfloat16}


# ----------------------------------------------------------------------------- trainer config

class TrainConfig:
    """`TrainConfig::default()` (stages/nn/src/train/mod.rs) with the bench's overrides
    `warmup_steps: 0, total_steps: 1000`."""
    lr = 1e-4
    min_lr = 1e-5
    warmup_steps = 0
    total_steps = 1000
    weight_decay = 0.01
    betas = (0.9, 0.95)
    eps = 1e-8
    grad_clip = 1.0
    loss = L.LossWeights.ott3r_base()


def lr_at(cfg, step):
    """`lr_at` (stages/nn/src/train/schedule.rs)."""
    w = cfg.warmup_steps
    if step < w:
        return cfg.lr * (step + 1) / w
    span = max(cfg.total_steps - w, 1)
    p = min(max((step - w) / span, 0.0), 1.0)
    return cfg.min_lr + (cfg.lr - cfg.min_lr) * 0.5 * (1.0 + math.cos(math.pi * p))


# `LossTerms::scalars` (stages/nn/src/loss/total.rs): what `Trainer::step` reads back per step.
SCALARS = ("total", "local_pts_loss", "normal_loss", "camera_loss", "trans_loss", "rot_loss",
           "conf_loss", "conf_loss_hybrid", "conf_loss_bce", "conf_loss_l1", "conf_pos_ratio",
           "conf_pred_mean", "conf_bce_weight")

# `PARAM_GROUPS` / `param_group` (train/mod.rs).
def param_group(name):
    if name.startswith("encoder"):
        return "encoder"
    for g in ("point", "conf", "camera"):
        if name.startswith(g + "_"):
            return g
    return "decoder"


# ----------------------------------------------------------------------------- data

def make_batch(n=4, h=H, w=W):
    """The Rust bench's `batch()` (stages/nn/benches/train_step.rs), in float32 like it:
    four views of the plane z = 2 + 0.3 x (camera 0 frame), cameras shifted along x."""
    f32 = np.float32
    f = f32(400.0)
    cx, cy = f32(w) / f32(2.0), f32(h) / f32(2.0)
    x = np.arange(w, dtype=f32)[None, :]
    y = np.arange(h, dtype=f32)[:, None]
    rx = (x - cx) / f                       # [1, W]
    ry = (y - cy) / f                       # [H, 1]
    imgs = np.zeros((n, 3, h, w), f32)
    pts = np.zeros((n, h, w, 3), f32)
    poses = np.zeros((n, 4, 4), f32)
    for v in range(n):
        tx = f32(0.1) * f32(v)
        z = ((f32(2.0) + f32(0.3) * tx) / (f32(1.0) - f32(0.3) * rx)).astype(f32)  # [1, W]
        z = np.broadcast_to(z, (h, w))
        pts[v, ..., 0] = rx * z
        pts[v, ..., 1] = ry * z
        pts[v, ..., 2] = z
        for c in range(3):
            arg = (x + f32(40.0) * f32(v)) * f32(0.05) + f32(c)
            imgs[v, c] = np.clip(f32(0.5) + f32(0.4) * np.sin(arg) * np.cos(z * f32(3.0)),
                                 f32(0.0), f32(1.0))
        poses[v] = np.array([[1, 0, 0, tx], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], f32)
    return {
        "imgs": torch.from_numpy(imgs)[None],                          # [1, N, 3, H, W]
        "local_points": torch.from_numpy(pts)[None],                   # [1, N, H, W, 3]
        "conf": torch.full((1, n, h, w, 1), 0.9, dtype=torch.float32),  # [1, N, H, W, 1]
        "mask": torch.ones((1, n, h, w), dtype=torch.bool),            # [1, N, H, W]
        "camera_poses": torch.from_numpy(poses)[None],                 # [1, N, 4, 4]
    }


def check_batch(b, patch=14):
    """`Batch::problem` (train/batch.rs): sizes and finite values (host data)."""
    hh, ww = b["imgs"].shape[-2:]
    if hh % patch or ww % patch:
        raise ValueError(f"image size {hh}x{ww} is not a multiple of the patch size {patch}")
    for k in ("imgs", "conf", "camera_poses"):
        if not bool(torch.isfinite(b[k]).all()):
            raise ValueError(f"`{k}` has a non-finite value")
    if not bool(torch.isfinite(b["local_points"][b["mask"]]).all()):
        raise ValueError("`local_points` has a non-finite value at a valid pixel")


def lcg_noise(count):
    """`noise(len)` of stages/nn/benches/pi3.rs: s <- s * 6364136223846793005 +
    1442695040888963407 (mod 2^64) from 0x9E3779B97F4A7C15, value (s >> 40) / 2^24. Vectorised
    by jumping ahead: blocks of K values from the per-offset multipliers a^k and increments."""
    a, c = np.uint64(6364136223846793005), np.uint64(1442695040888963407)
    k = min(4096, max(count, 1))
    mul = np.empty(k, np.uint64)   # a^(i+1)
    inc = np.empty(k, np.uint64)   # c (a^i + ... + 1)
    m, s = np.uint64(1), np.uint64(0)
    with np.errstate(over="ignore"):
        for i in range(k):
            m = m * a
            s = s * a + c
            mul[i], inc[i] = m, s
        out = np.empty(count, np.uint64)
        state = np.uint64(0x9E3779B97F4A7C15)
        for start in range(0, count, k):
            block = mul * state + inc
            take = min(k, count - start)
            out[start:start + take] = block[:take]
            state = block[-1]
    return ((out >> np.uint64(40)).astype(np.float64) / float(1 << 24)).astype(np.float32)


# ----------------------------------------------------------------------------- memory

def vm(key):
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1]) * 1024 / GIB
    except OSError:
        pass
    return float("nan")


def reset_peak(device):
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def cuda_mem(device):
    if device.type != "cuda":
        return {}
    return {"cuda_max_allocated_gib": torch.cuda.max_memory_allocated(device) / GIB,
            "cuda_max_reserved_gib": torch.cuda.max_memory_reserved(device) / GIB,
            "device0_reserved_gib": torch.cuda.memory_reserved(device) / GIB}


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def describe(device):
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    name = platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            name = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"cpu {name}"


# ----------------------------------------------------------------------------- trainer

class Trainer:
    """What `Trainer::step` does, in PyTorch.

    f32: the model is the master copy; torch.optim.AdamW updates it in place.
    bf16: as the Rust `Trainer::place` with `dtype: BF16`, a bf16 replica computes forward and
    backward (loss in f32: the outputs are cast first, `prediction_f32`), the f32 master weights
    and the AdamW state stay f32, gradients are cast up to the master, the updated master is
    rounded back into the replica.
    """

    def __init__(self, preset, device, dtype, seed=1, weights=None, adamw_impl="default"):
        self.cfg = TrainConfig()
        self.device, self.dtype = device, dtype
        self.master = build_student(preset, seed=seed, device=device, weights=weights)
        self.master.train()
        self.work = self.master if dtype == torch.float32 else \
            build_student(preset, seed=seed, device=device).to(dtype).train()
        if self.work is not self.master:
            self.work.load_state_dict({k: v.to(dtype) for k, v in self.master.state_dict().items()})
        self.names = [n for n, _ in self.master.named_parameters()]
        self.params = [p for _, p in self.master.named_parameters()]
        self.work_params = [p for _, p in self.work.named_parameters()]
        self.groups = [param_group(n) for n in self.names]
        kw = {} if adamw_impl == "default" else {adamw_impl: True}
        self.opt = torch.optim.AdamW(self.params, lr=self.cfg.lr, betas=self.cfg.betas,
                                     eps=self.cfg.eps, weight_decay=self.cfg.weight_decay, **kw)
        self.steps = 0

    def _terms(self, model, b):
        out = model(b["imgs"].to(self.dtype))
        pred = {k: out[k].float() for k in ("local_points", "conf", "camera_poses")}
        tgt = {k: b[k] for k in ("local_points", "conf", "camera_poses", "mask")}
        return L.ott3r_loss(pred, tgt, self.cfg.loss)

    def _to_device(self, host):
        return {k: v.to(self.device, non_blocking=False) for k, v in host.items()}

    def step(self, host_batch):
        step = self.steps
        check_batch(host_batch)
        b = self._to_device(host_batch)
        for p in self.work_params:
            p.grad = None
        terms = self._terms(self.work, b)
        # Trainer::step reads every scalar back (StepStats.terms) and refuses non-finite ones.
        scalars = torch.stack([terms[k].detach().reshape(()).double() for k in SCALARS]).tolist()
        for k, v in zip(SCALARS, scalars):
            if not math.isfinite(v):
                raise FloatingPointError(f"step {step}: loss term `{k}` is {v}; no update")
        terms["total"].backward()
        if self.work is not self.master:
            for p, q in zip(self.params, self.work_params):
                p.grad = q.grad.float()
        # Per-group gradient norms (StepStats.group_norms), then the global norm and clip.
        grads = [p.grad for p in self.params]
        norms = torch._foreach_norm(grads)
        sq = torch.stack(norms).double().square()
        group_sq = {}
        for g, s in zip(self.groups, sq.unbind()):
            group_sq[g] = group_sq.get(g, 0.0) + s
        total_norm = torch.nn.utils.clip_grad_norm_(self.params, self.cfg.grad_clip,
                                                    error_if_nonfinite=True)
        lr = lr_at(self.cfg, step)
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.opt.step()
        if self.work is not self.master:
            with torch.no_grad():
                torch._foreach_copy_(self.work_params, self.params)
        stats = {"step": step, "lr": lr, "grad_norm": float(total_norm),
                 "terms": dict(zip(SCALARS, scalars)),
                 "group_norms": {g: math.sqrt(float(v)) for g, v in group_sq.items()}}
        sync(self.device)
        self.steps += 1
        return stats

    @torch.no_grad()
    def eval_loss(self, host_batch):
        check_batch(host_batch)
        terms = self._terms(self.work, self._to_device(host_batch))
        return torch.stack([terms[k].detach().reshape(()).double() for k in SCALARS]).tolist()


def run_train(args, device, dtype):
    host = make_batch(args.views)
    rss_start = vm("VmRSS:")
    reset_peak(device)
    t0 = time.perf_counter()
    tr = Trainer(args.preset, device, dtype, seed=args.seed, weights=args.weights,
                 adamw_impl=args.adamw)
    sync(device)
    build_s = time.perf_counter() - t0
    params = param_count(tr.master)
    t0 = time.perf_counter()
    warm = tr.step(host)
    warm_s = time.perf_counter() - t0
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        last = tr.step(host)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    tr.eval_loss(host)
    sync(device)
    fwd = time.perf_counter() - t0
    per = statistics.median(times) if times else float("nan")
    # The Rust bench's median is v[len / 2] of the sorted times (the upper one for an even
    # count); statistics.median averages the two middle ones. Report the Rust figure.
    if times:
        per = sorted(times)[len(times) // 2]
    peak = vm("VmHWM:")
    dt = args.dtype
    print(f"{'preset':<12} {'dtype':>5} {'params':>12} {'s/step':>10} {'sample/s':>9} "
          f"{'fwd+loss s':>10} {'peak GiB':>10}")
    print(f"{args.preset:<12} {dt:>5} {params:>12} {per:>10.3f} {1.0 / per:>9.2f} "
          f"{fwd:>10.3f} {peak:>10.2f}")
    rec = {"bench": "train_step", "impl": "torch", "torch": torch.__version__,
           "preset": args.preset, "dtype": dt, "devices": [args.device],
           "adapter": describe(device), "threads": torch.get_num_threads(), "params": params,
           "views": args.views, "height": H, "width": W, "alloc": "torch-default",
           "s_per_step": per, "samples_per_s": 1.0 / per, "fwd_loss_s": fwd,
           "peak_rss_gib": peak, "rss_start_gib": rss_start, "device0_reserved_gib": None,
           "steps": args.steps, "step_times": times, "warmup_s": warm_s, "build_s": build_s,
           "loss_total_first": warm["terms"]["total"], "loss_total_last": last["terms"]["total"]
           if times else None, "grad_norm_first": warm["grad_norm"]}
    rec.update(cuda_mem(device))
    if device.type == "cuda":
        print(f"cuda peak allocated {rec['cuda_max_allocated_gib']:.2f} GiB, "
              f"peak reserved {rec['cuda_max_reserved_gib']:.2f} GiB")
    print(f"first step: loss {warm['terms']['total']:.6f}, grad norm {warm['grad_norm']:.4f}, "
          f"lr {warm['lr']:.2e}; warm-up step {warm_s:.3f} s, model build {build_s:.2f} s")
    print("RESULT " + json.dumps(rec), flush=True)
    print(f"s/step: median of {args.steps} steps after one warm-up; fwd+loss: one no-grad "
          "forward and loss on the same batch.")


def run_infer(args, device, dtype):
    views = [int(v) for v in str(args.views).split(",")]
    rss_start = vm("VmRSS:")
    reset_peak(device)
    model = build_student(args.preset, seed=args.seed, device=device,
                          weights=args.weights).to(dtype).eval()
    cfg = preset_config(args.preset)
    warmup = args.warmup if args.warmup is not None else (0 if device.type == "cpu" else 1)
    repeats = args.repeats

    def inp(n):
        x = torch.from_numpy(lcg_noise(n * 3 * H * W)).view(1, n, 3, H, W)
        return x.to(device, dtype)

    def pass_(x):
        sync(device)
        t0 = time.perf_counter()
        out = model(x)
        for k in ("camera_poses", "local_points", "conf"):
            out[k].cpu()  # read back to the host (waits for the device)
        return time.perf_counter() - t0

    with torch.no_grad():
        t0 = time.perf_counter()
        pass_(inp(1))
        print(f"{args.preset} ({param_count(model):,} parameters, random weights), {W}x{H}, "
              f"{args.dtype}, {describe(device)}, {torch.get_num_threads()} threads; warm-up "
              f"(1 view): {time.perf_counter() - t0:.1f} s, peak RSS {vm('VmHWM:'):.2f} GiB")
        print(f"per N: {warmup} untimed warm-up pass(es), then the median of {repeats} timed")
        print(f"{'N':>4} {'s/pass':>10} {'s/image':>10} {'images/s':>9} {'peak RSS':>10} "
              f"{'device GiB':>12} {'GFLOP/s':>10}")
        for n in views:
            x = inp(n)
            reset_peak(device)
            rec = {"impl": "torch", "torch": torch.__version__, "model": args.preset,
                   "device": args.device, "adapter": describe(device), "dtype": args.dtype,
                   "views": n, "height": H, "width": W, "threads": torch.get_num_threads(),
                   "repeats": repeats, "warmup": warmup, "rss_start_gib": rss_start}
            try:
                for _ in range(warmup):
                    pass_(x)
                times = sorted(pass_(x) for _ in range(repeats))
            except torch.cuda.OutOfMemoryError:
                torch.cuda.empty_cache()
                rec["error"] = "OOM"
                print(f"{n:>4} out of memory")
                print("RESULT " + json.dumps(rec), flush=True)
                continue
            s = times[len(times) // 2]
            rss = vm("VmHWM:")
            mem = cuda_mem(device)
            dev = mem.get("cuda_max_reserved_gib")
            gflops = forward_flops(cfg, n, H, W) / s / 1e9
            print(f"{n:>4} {s:>10.3f} {s / n:>10.3f} {n / s:>9.2f} {rss:>10.2f} "
                  f"{'-' if dev is None else f'{dev:.2f}':>12} {gflops:>10.1f}")
            rec.update({"s_per_pass": s, "images_per_s": n / s, "peak_rss_gib": rss,
                        "peak_reserved_gib": dev,
                        "peak_alloc_gib": mem.get("cuda_max_allocated_gib"),
                        "tflops": gflops / 1e3})
            print("RESULT " + json.dumps(rec), flush=True)
            x = None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="tiny", choices=["tiny", "ott3r_small", "ott3r_base"])
    ap.add_argument("--steps", type=int, default=3, help="timed steps after 1 warm-up (Rust "
                    "default 3)")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    ap.add_argument("--dtype", default="f32", choices=list(DTYPES))
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--views", default=None, help="training: views per sample (default 4, the "
                    "Rust bench's fixed N); --forward-only-no-grad: comma list (default 2,8)")
    ap.add_argument("--forward-only-no-grad", action="store_true",
                    help="time the inference forward under torch.no_grad() instead")
    ap.add_argument("--repeats", type=int, default=1, help="inference: timed passes per N "
                    "(median; pi3.rs default 1)")
    ap.add_argument("--warmup", type=int, default=None, help="inference: untimed passes per N "
                    "(default 0 on cpu, 1 on cuda, as pi3.rs)")
    ap.add_argument("--seed", type=int, default=1, help="init seed (Rust bench: 1)")
    ap.add_argument("--weights", default=None, help="start from a safetensors state dict (e.g. "
                    "the Rust trainer's student.safetensors) instead of a fresh init")
    ap.add_argument("--adamw", default="default", choices=["default", "foreach", "fused"],
                    help="torch.optim.AdamW implementation (default: torch's own choice)")
    ap.add_argument("--tf32", action="store_true", help="cuda f32: allow TF32 matmuls (off: "
                    "plain f32, like the Rust side)")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = args.tf32
        torch.backends.cudnn.allow_tf32 = args.tf32
    dtype = DTYPES[args.dtype]
    if args.forward_only_no_grad:
        args.views = args.views or "2,8"
        return run_infer(args, device, dtype)
    args.views = int(args.views or 4)
    print(f"training step, 1 sample(s) x {args.views} views at {W}x{H} per step, device "
          f"{args.device} ({describe(device)}), {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}", flush=True)
    run_train(args, device, dtype)


if __name__ == "__main__":
    main()
