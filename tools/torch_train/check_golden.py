"""Check ott3r_loss.py against the golden loss vectors (tests/golden/losses/*.safetensors).

    python check_golden.py          # golden root: $OTT3R_GOLDEN, default <repo>/tests/golden

Every stage file is run from its own inputs (each stage file takes the float32 outputs of the
stage before it), and total_loss.safetensors runs the whole chain from the raw inputs, with
autograd gradients of every term compared where the file has `grad.*` keys (and checked to
be identically zero where the file omits a pair, as the README says it does).

Tolerances are the README's (section "fp32 vs fp64 and tolerances"):
  float32 vs output.* / grad.*: booleans and indices exact, s* rtol 1e-6, losses and scalar
  statistics rtol 1e-5, intermediate tensors atol 1e-6 (angles on valid cells 1e-5 rad),
  gradients atol 5e-4 * max|grad|;
  float64 vs output_fp64.* / grad_fp64.*: losses rtol 1e-10, gradients atol 1e-9 * max|grad|.
The README gives no limit for float64 intermediates; they are held to 1e-10 * max|ref|
(this script's choice, the same relative level as the float64 losses).
Point-gradient comparisons leave out the `pivot_mask` elements (their L1 subgradient is 0 in
one dtype and not in the other: README). Shapes and constants come from the files.

Prints one line per check; exit code 1 if any fails.
"""

import os
import sys

import torch
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import ott3r_loss as L  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
GOLDEN = os.environ.get("OTT3R_GOLDEN", os.path.join(HERE, "..", "..", "tests", "golden"))
LOSSES = os.path.join(GOLDEN, "losses")


class Checker:
    def __init__(self):
        self.failed = []
        self.count = 0

    def _report(self, name, ok, detail):
        self.count += 1
        print(f"{'PASS' if ok else 'FAIL'}  {name:<58} {detail}", flush=True)
        if not ok:
            self.failed.append(name)

    def exact(self, name, got, ref):
        got = torch.as_tensor(got).cpu()
        ref = torch.as_tensor(ref).cpu()
        if got.shape != ref.shape:
            return self._report(name, False, f"shape {tuple(got.shape)} vs {tuple(ref.shape)}")
        bad = int((got.to(ref.dtype) != ref).sum())
        self._report(name, bad == 0, f"exact, {bad} of {ref.numel()} differ")

    def rel(self, name, got, ref, rtol):
        """|got - ref| <= rtol * |ref| element-wise (for scalars and s*)."""
        got = torch.as_tensor(got).detach().cpu().double()
        ref = torch.as_tensor(ref).cpu().double()
        if got.shape != ref.shape:
            return self._report(name, False, f"shape {tuple(got.shape)} vs {tuple(ref.shape)}")
        err = ((got - ref).abs() / ref.abs().clamp_min(1e-300)).max().item()
        self._report(name, err <= rtol, f"rel err {err:.2e} (rtol {rtol:.0e})")

    def close(self, name, got, ref, atol, where=None, relative_to_max=False):
        """max |got - ref| over `where` <= atol (times max|ref| if relative_to_max)."""
        got = torch.as_tensor(got).detach().cpu().double()
        ref = torch.as_tensor(ref).cpu().double()
        if got.shape != ref.shape:
            return self._report(name, False, f"shape {tuple(got.shape)} vs {tuple(ref.shape)}")
        if where is not None:
            where = where.cpu().expand_as(ref)
            got, ref = got[where], ref[where]
        limit = atol * (ref.abs().max().item() if relative_to_max else 1.0)
        err = (got - ref).abs().max().item() if ref.numel() else 0.0
        unit = f"{atol:.0e} * max|ref| = {limit:.2e}" if relative_to_max else f"{atol:.0e}"
        self._report(name, err <= limit and not torch.isnan(got).any(),
                     f"max abs err {err:.2e} (atol {unit})")


# One set of limits per precision: (loss rtol, intermediate atol, angle atol,
# intermediate-relative-to-max?, gradient atol relative to max|grad|, s* rtol).
TOL = {
    "fp32": dict(loss=1e-5, inter=1e-6, angle=1e-5, inter_rel=False, grad=5e-4, scale=1e-6),
    "fp64": dict(loss=1e-10, inter=1e-10, angle=1e-10, inter_rel=True, grad=1e-9, scale=1e-10),
}
PREFIX = {"fp32": ("output.", "grad."), "fp64": ("output_fp64.", "grad_fp64.")}
DTYPE = {"fp32": torch.float32, "fp64": torch.float64}


def load(name):
    return load_file(os.path.join(LOSSES, f"{name}.safetensors"))


def inputs(d, prec):
    """The file's `input.*` tensors, floats cast to the precision under test (the fp64 golden
    run uses the same float32 inputs upcast)."""
    out = {}
    for k, v in d.items():
        if k.startswith("input."):
            out[k[6:]] = v.to(DTYPE[prec]) if v.is_floating_point() else v
    return out


def grad_of(loss, x):
    g, = torch.autograd.grad(loss, x, retain_graph=True, allow_unused=True)
    return torch.zeros_like(x) if g is None else g


def check_subsample_index(c):
    d = load("roe_subsample_index")
    for m in d["input.sizes"].tolist():
        ref = d[f"output.index_M{m}"]
        c.exact(f"roe_subsample_index M={m}", L.roe_subsample_index(m, ref.numel()), ref)


def check_align(c, prec):
    d = load("align_scale")
    out, _ = PREFIX[prec]
    t = TOL[prec]
    x = inputs(d, prec)
    for n in sorted({k.split("_n")[1] for k in x}, key=int):
        fit = L.align_scale(x[f"x_n{n}"], x[f"y_n{n}"], x[f"w_n{n}"])
        c.exact(f"[{prec}] align_scale n={n} index", fit["pivot"], d[f"{out}index_n{n}"])
        # a is a single division of two inputs once the pivot agrees: s* tolerance.
        c.rel(f"[{prec}] align_scale n={n} a", fit["a"], d[f"{out}a_n{n}"], t["scale"])
        c.rel(f"[{prec}] align_scale n={n} objective", fit["objective"], d[f"{out}loss_n{n}"],
              t["loss"])


def check_normalize(c, prec):
    d = load("normalize")
    out, _ = PREFIX[prec]
    t = TOL[prec]
    x = inputs(d, prec)
    pp, ppose, pnf = L.normalize(x["pred_local_points"], x["pred_camera_poses"], x["mask"])
    tp, tpose, tnf = L.normalize(L.sanitize_target(x["target_local_points"]),
                                 x["target_camera_poses"], x["mask"])
    for name, got in (("pred_norm_factor", pnf), ("target_norm_factor", tnf)):
        c.rel(f"[{prec}] normalize {name}", got, d[out + name], t["loss"])
    for name, got in (("pred_local_points", pp), ("pred_camera_poses", ppose),
                      ("target_local_points", tp), ("target_camera_poses", tpose)):
        c.close(f"[{prec}] normalize {name}", got, d[out + name], t["inter"],
                relative_to_max=t["inter_rel"])


def check_roe(c, prec):
    d = load("roe_scale")
    out, _ = PREFIX[prec]
    t = TOL[prec]
    x = inputs(d, prec)
    r = L.roe_scale(x["points_src"], x["points_tgt"], x["weights"], x["mask"],
                    n_points=d["output.subsample_src_index"].shape[1])
    # The pivot's flat index depends on how the sort orders tied ratios (torch's CPU sort,
    # which made the file, is not stable; ours is). Every tie here is one pixel coordinate
    # repeated by the upsampling, so the golden index must name the same value: same pixel,
    # same coordinate, bit-identical ratio.
    ref_flat = d[out + "pivot_flat_index"]
    ref_pix = torch.gather(r["pixel_index"], 1, (ref_flat // 3)[:, None])[:, 0]
    ref_ratio = torch.gather(r["src"].reshape(len(ref_flat), -1), 1, ref_flat[:, None])
    ref_ratio = (torch.gather(r["tgt"].reshape(len(ref_flat), -1), 1, ref_flat[:, None])
                 * ref_ratio.sign() / ref_ratio.abs().clamp_min(1e-7))[:, 0]
    c.exact(f"[{prec}] roe pivot_flat_index names our pivot's pixel",
            ref_pix, r["pivot_pixel"])
    c.exact(f"[{prec}] roe pivot_flat_index names our pivot's coordinate",
            ref_flat % 3, r["pivot_coord"])
    c.exact(f"[{prec}] roe pivot_flat_index names our pivot's ratio", ref_ratio, r["a"])
    c.rel(f"[{prec}] roe scale (s*)", r["scale"], d[out + "scale"], t["scale"])
    c.rel(f"[{prec}] roe scale_raw", r["scale_raw"], d[out + "scale_raw"], t["scale"])
    if prec == "fp32":  # the file has these for the float32 run only
        for name, got in (("subsample_src_index", r["src_index"]),
                          ("subsample_pixel_index", r["pixel_index"]),
                          ("search_position", r["search_position"]),
                          ("pivot_pixel_index", r["pivot_pixel"]),
                          ("pivot_coord", r["pivot_coord"]),
                          ("subsample_src", r["src"]), ("subsample_tgt", r["tgt"]),
                          ("subsample_weights", r["weights"]),
                          ("ratio_sorted", r["ratio_sorted"])):
            # Gathered values and ratios are copies / one division: exact.
            c.exact(f"[{prec}] roe {name}", got, d[out + name])
        # D is a float32 running sum of values up to ~6e3 (1 ulp ~ 5e-4): an absolute 1e-6
        # cannot hold. 1e-6 of the total is a few ulp and far inside the crossing margins
        # (>= 9e-5 of the total, README), so the pivot it selects is unambiguous.
        total = d[out + "derivative"][:, -1:].abs()
        c.close(f"[{prec}] roe derivative (atol 1e-6 * total)",
                r["derivative"] / total, d[out + "derivative"] / total, 1e-6)


def check_point(c, prec):
    d = load("point_loss")
    out, gr = PREFIX[prec]
    t = TOL[prec]
    x = inputs(d, prec)
    src = x["points_src"].clone().requires_grad_(True)
    w, floor = L.depth_weights(x["points_tgt"], x["mask"])
    # Step 2 (weights) is checked on its own below; the loss itself takes the float32 weights
    # the file holds as its input, like every stage: the file's float64 point loss was
    # computed from them upcast (float64 weights would move it by 7e-9, beyond 1e-10).
    w_in = d["output.weights"].to(DTYPE[prec])
    loss, aligned, loss_map = L.point_loss(src, x["points_tgt"], w_in, x["scale"], x["mask"])
    c.rel(f"[{prec}] point local_pts_loss", loss, d[out + "local_pts_loss"], t["loss"])
    for name, got in (("weight_floor", floor), ("weights", w), ("aligned_points", aligned),
                      ("loss_map", loss_map)):
        if out + name in d:
            c.close(f"[{prec}] point {name}", got, d[out + name], t["inter"],
                    relative_to_max=t["inter_rel"])
    keep = ~d["output.pivot_mask"]
    c.close(f"[{prec}] point grad points_src (pivot excluded)", grad_of(loss, src),
            d[gr + "points_src"], t["grad"], where=keep, relative_to_max=True)


def check_normal(c, prec):
    d = load("normal_loss")
    out, gr = PREFIX[prec]
    t = TOL[prec]
    x = inputs(d, prec)
    pts = x["points"].clone().requires_grad_(True)
    r = L.normal_loss(pts, x["points_tgt"], x["mask"])
    c.rel(f"[{prec}] normal normal_loss", r["loss"], d[out + "normal_loss"], t["loss"])
    if prec == "fp32":
        for name in ("not_edge", "normal_mask", "cell_mask"):
            c.exact(f"[{prec}] normal {name}", r[name], d[out + name])
        for name in ("normals_pred", "normals_tgt"):
            c.close(f"[{prec}] normal {name}", r[name], d[out + name], t["inter"])
    # The angle is meaningful on valid cells only (elsewhere a normal can be zero).
    c.close(f"[{prec}] normal angle (valid cells)", r["angle"], d[out + "angle"], t["angle"],
            where=d["output.cell_mask"], relative_to_max=t["inter_rel"])
    c.close(f"[{prec}] normal cell_loss", r["cell_loss"], d[out + "cell_loss"], t["inter"],
            relative_to_max=t["inter_rel"])
    c.close(f"[{prec}] normal grad points", grad_of(r["loss"], pts), d[gr + "points"],
            t["grad"], relative_to_max=True)


def check_camera(c, prec):
    d = load("camera_loss")
    out, gr = PREFIX[prec]
    t = TOL[prec]
    x = inputs(d, prec)
    pred = x["pred_camera_poses"].clone().requires_grad_(True)
    r = L.camera_loss(pred, x["target_camera_poses"], x["scale"])
    for name, key in (("camera_loss", "loss"), ("trans_loss", "trans_loss"),
                      ("rot_loss", "rot_loss")):
        c.rel(f"[{prec}] camera {name}", r[key], d[out + name], t["loss"])
    if prec == "fp32":
        pi, pj = zip(*r["pairs"])
        c.exact(f"[{prec}] camera pair_i", torch.tensor(pi), d[out + "pair_i"])
        c.exact(f"[{prec}] camera pair_j", torch.tensor(pj), d[out + "pair_j"])
    for name in ("pred_pose_scaled", "rel_pred", "rel_target", "t_pred", "t_target",
                 "rot_cos", "rot_err"):
        if out + name in d:
            c.close(f"[{prec}] camera {name}", r[name], d[out + name], t["inter"],
                    relative_to_max=t["inter_rel"])
    # Full 4x4 gradient, bottom row included: this port also uses the full 4x4 product.
    c.close(f"[{prec}] camera grad pred_camera_poses", grad_of(r["loss"], pred),
            d[gr + "pred_camera_poses"], t["grad"], relative_to_max=True)


def check_conf(c, prec):
    d = load("conf_loss")
    out, gr = PREFIX[prec]
    t = TOL[prec]
    x = inputs(d, prec)
    logits = x["pred_conf"].clone().requires_grad_(True)
    r = L.confidence_loss(logits, x["target_conf"], x["aligned_points"], x["points_tgt"],
                          x["mask"])
    for mode in ("hybrid", "bce", "l1"):
        c.rel(f"[{prec}] conf conf_loss_{mode}", r[mode], d[out + f"conf_loss_{mode}"], t["loss"])
        c.close(f"[{prec}] conf grad pred_conf_{mode}", grad_of(r[mode], logits),
                d[gr + f"pred_conf_{mode}"], t["grad"], relative_to_max=True)
    if prec == "fp32":
        c.exact(f"[{prec}] conf labels", r["labels"], d[out + "labels"])
        for name, key in (("conf_pos_ratio", "pos_ratio"), ("conf_pred_mean", "pred_mean"),
                          ("conf_bce_weight", "bce_weight")):
            c.rel(f"[{prec}] conf {name}", r[key], d[out + name], t["loss"])
        for name, key in (("bce", "bce_map"), ("l1", "l1_map"), ("combined", "hybrid_map")):
            c.close(f"[{prec}] conf {name}", r[key], d[out + name], t["inter"])
        # At invalid pixels the teacher z is 0, so the error is divided by 2e-6 and reaches
        # ~1e5: an absolute 1e-6 is below float32 resolution there; hold it to 1e-6 of max.
        c.close(f"[{prec}] conf point_error_mean (atol 1e-6 * max)", r["point_error"],
                d[out + "point_error_mean"], 1e-6, relative_to_max=True)


def check_total(c, prec):
    """The whole chain from the raw inputs, every term, and the gradient of every term."""
    d = load("total_loss")
    out, gr = PREFIX[prec]
    t = TOL[prec]
    x = inputs(d, prec)
    student = {k: x[f"pred_{k}"].clone().requires_grad_(True)
               for k in ("local_points", "conf", "camera_poses")}
    teacher = {"local_points": x["target_local_points"], "conf": x["target_conf"],
               "camera_poses": x["target_camera_poses"], "mask": x["mask"]}
    base = L.LossWeights.ott3r_base()
    terms = L.ott3r_loss(student, teacher, base)
    # The other weightings the file gives, on the same chain.
    extra = {
        "total_paper_weights": L.ott3r_loss(student, teacher, L.LossWeights())["total"],
        "total_base_bce": L.ott3r_loss(student, teacher,
                                       L.LossWeights(camera=0.2, confidence_mode="bce"))["total"],
        "total_base_l1": L.ott3r_loss(student, teacher,
                                      L.LossWeights(camera=0.2, confidence_mode="l1"))["total"],
    }
    c.rel(f"[{prec}] total scale (s*)", terms["scale"], d[out + "scale"], t["scale"])
    for key in sorted(k[len(out):] for k in d if k.startswith(out)):
        if key in ("scale", "pivot_mask"):
            continue
        got = extra[key] if key in extra else terms["total" if key == "total_loss" else key]
        c.rel(f"[{prec}] total {key}", got, d[out + key], t["loss"])
    if prec == "fp32":
        mine = torch.zeros_like(d["output.pivot_mask"])
        for b in range(mine.shape[0]):
            mine.view(mine.shape[0], -1, 3)[b, terms["pivot_pixel"][b], terms["pivot_coord"][b]] = True
        c.exact(f"[{prec}] total pivot_mask", mine, d["output.pivot_mask"])

    keep = ~d["output.pivot_mask"]
    names = {"local_pts_loss": "local_pts_loss", "normal_loss": "normal_loss",
             "camera_loss": "camera_loss", "conf_loss_hybrid": "conf_loss_hybrid",
             "conf_loss_bce": "conf_loss_bce", "conf_loss_l1": "conf_loss_l1", "total": "total"}
    for term, key in names.items():
        for inp in ("local_points", "conf", "camera_poses"):
            g = grad_of(terms[key], student[inp])
            ref_key = f"{gr}{term}.pred_{inp}"
            label = f"[{prec}] total grad {term} / pred_{inp}"
            if ref_key in d:
                # The point-loss L1 subgradient at the pivot element is not meaningful.
                where = keep if (inp == "local_points" and term in ("local_pts_loss", "total")) else None
                c.close(label + (" (pivot excl.)" if where is not None else ""), g, d[ref_key],
                        t["grad"], where=where, relative_to_max=True)
            else:
                # The file omits pairs whose gradient is identically zero.
                c.exact(label + " == 0 (omitted in file)", g, torch.zeros_like(g))
    # Invalid pixels get exactly zero gradient.
    inv = ~x["mask"]
    g = grad_of(terms["total"], student["local_points"])
    c.exact(f"[{prec}] total grad at invalid pixels == 0", g[inv], torch.zeros_like(g[inv]))


def main():
    print(f"golden losses: {os.path.abspath(LOSSES)}; torch {torch.__version__}")
    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    c = Checker()
    check_subsample_index(c)
    for prec in ("fp32", "fp64"):
        for fn in (check_align, check_normalize, check_roe, check_point, check_normal,
                   check_camera, check_conf, check_total):
            fn(c, prec)
    if c.failed:
        print(f"{len(c.failed)} of {c.count} checks FAILED: {', '.join(c.failed)}")
        sys.exit(1)
    print(f"all {c.count} checks passed")


if __name__ == "__main__":
    main()
