"""Rust (burn) vs PyTorch, side by side: the student training step, or the inference forward.

    # training step (stages/nn/benches/train_step.rs vs bench.py), 3 interleaved rounds
    python side_by_side.py --presets tiny,ott3r_small --rounds 3 --steps 3
    python side_by_side.py --presets ott3r_small --rust-bin ../../target/release/deps/train_step-<hash>

    # inference forward (stages/nn/benches/pi3.rs --preset P vs bench.py --forward-only-no-grad)
    python side_by_side.py --infer --views 8,32 --presets ott3r_small --rounds 2

Every measurement is its own process: one per (round, preset[, N], side), so neither side
inherits the other's warm caches or allocator state, and each process's peak resident memory
is its own. Within a round the two sides alternate, Rust first in even rounds and PyTorch first
in odd ones, so slow drift of a shared machine (another job, thermal state) hits both alike.

Rust side: `--rust-bin` / `--rust-infer-bin` (the compiled harness-less bench binaries, e.g.
`target/release/deps/train_step-<hash>`; `cargo bench --no-run -p ott3r-nn` prints their
paths), else `cargo bench -p ott3r-nn --bench train_step` / `--bench pi3` in the repository
root (add `--cargo-features cuda` for a cuda build). The training bench is driven by its
environment (`OTT3R_BENCH_PRESETS`, `OTT3R_BENCH_STEPS`, `OTT3R_BENCH_BF16`,
`OTT3R_BENCH_DEVICES`), the inference bench by its flags (`--preset --views --repeats
--warmup --device --precision`). Both get `RAYON_NUM_THREADS=--threads` (the rayon pool the
burn CPU backend and ott3r's kernels run on); PyTorch gets `--threads` (torch.set_num_threads).

Prints a markdown table: median over rounds of the time, throughput from it, the largest peak
memory over rounds, and Rust / PyTorch (> 1: Rust is slower / uses more).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.normpath(os.path.join(HERE, "..", ".."))
BENCH = os.path.join(HERE, "bench.py")


def run(cmd, env, cwd, timeout):
    """Run one measurement process; returns (RESULT records, rc, tail of its output)."""
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True,
                           timeout=timeout)
        out, rc = p.stdout + p.stderr, p.returncode
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        rc = "timeout"
    recs = []
    for line in out.splitlines():
        if line.startswith("RESULT "):
            try:
                recs.append(json.loads(line[len("RESULT "):]))
            except json.JSONDecodeError:
                pass
    wall = time.perf_counter() - t0
    return recs, rc, "\n".join(out.splitlines()[-15:]), wall


def rust_train_cmd(a, preset, binary=None):
    env = dict(os.environ, OTT3R_BENCH_PRESETS=preset, OTT3R_BENCH_STEPS=str(a.steps),
               RAYON_NUM_THREADS=str(a.threads), OTT3R_BENCH_VIEWS=str(a.train_views))
    env.pop("OTT3R_BENCH_BF16", None)
    if a.dtype == "bf16":
        env["OTT3R_BENCH_BF16"] = "1"  # the Rust bench then runs an f32 row and a bf16 row
    env["OTT3R_BENCH_DEVICES"] = a.device
    binary = binary or a.rust_bin
    if binary:
        cmd = [binary, "--bench"]
    else:
        cmd = ["cargo", "bench", "-p", "ott3r-nn", "--bench", "train_step"]
        if a.cargo_features:
            cmd += ["--features", a.cargo_features]
    return cmd, env


def torch_train_cmd(a, preset):
    cmd = [a.python, BENCH, "--preset", preset, "--steps", str(a.steps), "--threads",
           str(a.threads), "--dtype", a.dtype, "--device", a.device, "--views",
           str(a.train_views)] + a.torch_args
    return cmd, dict(os.environ)


def rust_infer_cmd(a, preset, n, binary=None):
    flags = ["--preset", preset, "--views", str(n), "--repeats", str(a.repeats), "--device",
             a.device, "--precision", a.dtype]
    if a.warmup is not None:
        flags += ["--warmup", str(a.warmup)]
    env = dict(os.environ, RAYON_NUM_THREADS=str(a.threads))
    env.pop("OTT3R_BENCH_VIEWS", None)
    binary = binary or a.rust_infer_bin
    if binary:
        cmd = [binary, "--bench"] + flags
    else:
        cmd = ["cargo", "bench", "-p", "ott3r-nn", "--bench", "pi3"]
        if a.cargo_features:
            cmd += ["--features", a.cargo_features]
        cmd += ["--"] + flags
    return cmd, env


def torch_infer_cmd(a, preset, n):
    cmd = [a.python, BENCH, "--preset", preset, "--forward-only-no-grad", "--views", str(n),
           "--repeats", str(a.repeats), "--threads", str(a.threads), "--dtype", a.dtype,
           "--device", a.device] + a.torch_args
    if a.warmup is not None:
        cmd += ["--warmup", str(a.warmup)]
    return cmd, dict(os.environ)


def pick(recs, **want):
    for r in recs:
        if all(r.get(k) == v for k, v in want.items()):
            return r
    return None


def fmt(x, spec):
    return "-" if x is None else format(x, spec)


def ratio(a, b):
    return None if a is None or b in (None, 0) else a / b


def summarize(rows, key):
    """Median of `key` over rounds (None when no round succeeded) and the max peak figures."""
    vals = [r[key] for r in rows if r.get(key) is not None]
    med = sorted(vals)[len(vals) // 2] if vals else None
    rss = max((r["peak_rss_gib"] for r in rows if r.get("peak_rss_gib") is not None),
              default=None)
    # bench.py's peak includes the interpreter and libtorch resident before the model is built
    # (rss_start_gib); the Rust benches do not report theirs (a few MB).
    above = max((r["peak_rss_gib"] - r["rss_start_gib"] for r in rows
                 if r.get("peak_rss_gib") is not None and r.get("rss_start_gib") is not None),
                default=None)
    return med, rss, len(vals), above


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", default="tiny", help="comma list (tiny, ott3r_small, "
                    "ott3r_base)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    ap.add_argument("--steps", type=int, default=3, help="training: timed steps per process "
                    "(after 1 untimed warm-up), both sides")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dtype", default="f32", choices=["f32", "bf16"])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--infer", action="store_true", help="compare the inference forward")
    ap.add_argument("--views", default="8,32", help="--infer: comma list of N (one process "
                    "per N and side)")
    ap.add_argument("--repeats", type=int, default=1, help="--infer: timed passes per process "
                    "(median)")
    ap.add_argument("--warmup", type=int, default=1, help="--infer: untimed passes at N before "
                    "the timed ones, both sides (default 1; pi3.rs alone defaults to 0 on cpu, "
                    "where the first pass at a new N is slower for both, PyTorch the more)")
    ap.add_argument("--rust-bin", help="compiled train_step bench binary (else cargo bench)")
    ap.add_argument("--rust-infer-bin", help="compiled pi3 bench binary (else cargo bench)")
    ap.add_argument("--rust-before-bin", help="a second train_step binary (e.g. built from an "
                    "older commit): a third side, 'rust-before', interleaved with the others")
    ap.add_argument("--rust-before-infer-bin", help="a second pi3 bench binary (see "
                    "--rust-before-bin)")
    ap.add_argument("--train-views", type=int, default=4, help="training: views per sample")
    ap.add_argument("--cargo-features", help="features for cargo bench, e.g. cuda")
    ap.add_argument("--python", default=sys.executable, help="interpreter for bench.py")
    ap.add_argument("--torch-arg", dest="torch_args", action="append", default=[],
                    help="extra argument for bench.py (repeatable), e.g. --torch-arg=--tf32")
    ap.add_argument("--timeout", type=float, default=None, help="seconds per process")
    ap.add_argument("--json-out", help="write every record (both sides, all rounds) here")
    ap.add_argument("--only", choices=["rust", "torch"], help="run one side only")
    a = ap.parse_args()

    presets = [p.strip() for p in a.presets.split(",") if p.strip()]
    views = [int(v) for v in a.views.split(",")] if a.infer else [None]
    sides = [s for s in ("rust", "torch") if a.only in (None, s)]
    if (a.rust_before_infer_bin if a.infer else a.rust_before_bin) and a.only != "torch":
        sides.insert(0, "rust-before")
    jobs = [(p, n) for p in presets for n in views]
    results = {(p, n, s): [] for p, n in jobs for s in sides}
    failures = []
    for rnd in range(a.rounds):
        order = sides if rnd % 2 == 0 else sides[::-1]
        for p, n in jobs:
            for side in order:
                if side == "rust-before":
                    cmd, env = (rust_infer_cmd(a, p, n, a.rust_before_infer_bin) if a.infer
                                else rust_train_cmd(a, p, a.rust_before_bin))
                    want = {"views": n, "model": p} if a.infer else {"preset": p, "dtype": a.dtype}
                    key = "s_per_pass" if a.infer else "s_per_step"
                elif a.infer:
                    cmd, env = (rust_infer_cmd if side == "rust" else torch_infer_cmd)(a, p, n)
                    want = {"views": n, "model": p}
                    key = "s_per_pass"
                else:
                    cmd, env = (rust_train_cmd if side == "rust" else torch_train_cmd)(a, p)
                    want = {"preset": p, "dtype": a.dtype}
                    key = "s_per_step"
                recs, rc, tail, wall = run(cmd, env, REPO, a.timeout)
                rec = pick(recs, **want)
                label = f"round {rnd + 1}/{a.rounds} {p}{'' if n is None else f' N={n}'} {side}"
                if rec is None or rec.get("error") or rec.get(key) is None:
                    why = rec.get("error") if rec else f"exit {rc}, no matching RESULT"
                    failures.append((label, why, tail))
                    print(f"{label}: FAILED ({why}) [{wall:.0f} s]", file=sys.stderr, flush=True)
                    rec = {"error": why}
                else:
                    print(f"{label}: {key} {rec[key]:.3f} s, peak RSS "
                          f"{fmt(rec.get('peak_rss_gib'), '.2f')} GiB [{wall:.0f} s]",
                          file=sys.stderr, flush=True)
                rec = dict(rec, side=side, round=rnd)
                results[(p, n, side)].append(rec)

    dev_key = "peak_reserved_gib" if a.infer else None
    if a.infer:
        print(f"\n### Inference forward (no grad), 1 sample x N views at 518x224, {a.dtype}, "
              f"{a.device}, {a.threads} threads, median of {a.rounds} round(s) x {a.repeats} "
              "pass(es)\n")
        print("| preset | N | side | s/pass | images/s | peak RSS GiB | RSS above start GiB | "
              "device GiB | Rust/PyTorch time | Rust/PyTorch RSS |")
        print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    else:
        print(f"\n### Training step, 1 sample x {a.train_views} views at 518x224, {a.dtype}, {a.device}, "
              f"{a.threads} threads, median of {a.rounds} round(s) x {a.steps} step(s)\n")
        print("| preset | side | s/step | samples/s | fwd+loss s | peak RSS GiB | "
              "RSS above start GiB | device GiB | Rust/PyTorch time | Rust/PyTorch RSS |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for p, n in jobs:
        key = "s_per_pass" if a.infer else "s_per_step"
        summ = {s: summarize(results[(p, n, s)], key) for s in sides}
        for s in sides:
            rows = results[(p, n, s)]
            med, rss, ok, above = summ[s]
            if a.infer:
                thr = None if med is None else n / med
                extra = ""
                dev = max((r[dev_key] for r in rows if r.get(dev_key) is not None), default=None)
            else:
                thr = None if med is None else 1.0 / med
                fl = [r["fwd_loss_s"] for r in rows if r.get("fwd_loss_s") is not None]
                extra = f" {fmt(statistics.median(fl) if fl else None, '.3f')} |"
                # Rust: the pool's reserved bytes at the end; torch: max_memory_reserved.
                dk = "cuda_max_reserved_gib" if s == "torch" else "device0_reserved_gib"
                dev = max((r[dk] for r in rows if r.get(dk) is not None), default=None)
            if s != "torch" and "torch" in summ:
                tr = fmt(ratio(med, summ["torch"][0]), ".2f")
                mr = fmt(ratio(rss, summ["torch"][1]), ".2f")
            else:
                tr = mr = ""
            side = {"rust": "Rust (burn)", "rust-before": "Rust (burn), before",
                    "torch": "PyTorch"}[s]
            if ok < len(rows):
                side += f" ({len(rows) - ok} failed)"
            nn_col = f" {n} |" if a.infer else ""
            print(f"| {p} |{nn_col} {side} | {fmt(med, '.3f')} | {fmt(thr, '.3f')} |{extra} "
                  f"{fmt(rss, '.2f')} | {fmt(above, '.2f')} | {fmt(dev, '.2f')} | {tr} | {mr} |")
    if a.json_out:
        with open(a.json_out, "w") as f:
            json.dump([r for rs in results.values() for r in rs], f, indent=1)
    if failures:
        print("\nFailures:")
        for label, why, tail in failures:
            print(f"- {label}: {why}\n```\n{tail}\n```")
        sys.exit(1)


if __name__ == "__main__":
    main()
