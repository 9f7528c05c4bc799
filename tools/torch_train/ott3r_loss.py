"""The OTT3R distillation loss in PyTorch (a baseline tool, not the product).

Written from the definitions in `tests/golden/losses/README.md`; the Rust implementation in
`stages/nn/src/loss/*.rs` was read for detail (term weights, camera options, the zero-valid
case). Every stage is a function of its own so `check_golden.py` can test it against the golden
stage file that takes the same inputs; `ott3r_loss` chains them in the reference's order.

    terms = ott3r_loss(student, teacher, LossWeights.ott3r_base())
    terms["total"].backward()

`student` = dict(local_points [B,N,H,W,3], conf [B,N,H,W,1] logits, camera_poses [B,N,4,4]),
`teacher` = dict(local_points (NaN allowed at invalid pixels), conf (probabilities),
camera_poses, mask [B,N,H,W] bool). Everything runs in the inputs' dtype (float32 in training,
float64 for the golden fp64 check) on the inputs' device. Unlike the Rust port, which reads the
4096-point subsample back to the host for the scale fit, the fit here is batched tensor code
with no host synchronisation, so it runs on a GPU as it is.
"""

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

__all__ = [
    "ROE_POINTS", "CameraOptions", "LossWeights", "sanitize_target", "normalize",
    "depth_weights", "roe_subsample_index", "align_scale", "roe_scale", "point_loss",
    "depth_edges", "normal_loss", "camera_pairs", "camera_loss", "confidence_loss", "ott3r_loss",
]

ROE_POINTS = 4096          # points per sample the optimal scale is fitted on
EDGE_RTOL = 0.03           # relative depth jump that makes a teacher pixel a depth edge
HUBER_DELTA = 0.1          # camera translation Huber threshold
LABEL_THRESHOLD = 0.02     # confidence label: mean relative point error strictly below this
MIN_BASELINE = 1e-4        # floor of the mean teacher baseline (translation_norm="baseline")
DEG = math.pi / 180.0


# ----------------------------------------------------------------------------- weights

@dataclass
class CameraOptions:
    """Translation term of the camera loss: `translation_weight * trans_loss + rot_loss`.

    translation_norm "points" is the reference's (differences in normalised point units);
    "baseline" divides each sample's differences by its mean teacher baseline, an option the
    Rust port has (`TranslationNorm::Baseline`) that departs from the reference. Training
    defaults (`TrainConfig::default()`): 100, "points".
    """
    translation_weight: float = 100.0
    translation_norm: str = "points"


@dataclass
class LossWeights:
    """Weights of the terms in the total (the point loss has weight 1). The default is the
    paper's (camera 0.1); `ott3r_base()` is what training uses (camera 0.2)."""
    normal: float = 1.0
    camera: float = 0.1
    confidence: float = 0.05
    confidence_mode: str = "hybrid"   # hybrid | bce | l1
    camera_terms: CameraOptions = field(default_factory=CameraOptions)

    @classmethod
    def ott3r_base(cls):
        return cls(camera=0.2)


# ----------------------------------------------------------------------------- helpers

def _translation_selector(like):
    """[4, 4] with 1 at the translation entries (rows 0-2, column 3), 0 elsewhere.

    Poses are scaled as `poses / (nf*E + (1-E))` rather than by writing into a slice: it is
    out-of-place (autograd-friendly) and exactly `t / nf` on t, `x / 1` elsewhere.
    """
    e = torch.zeros(4, 4, dtype=like.dtype, device=like.device)
    e[:3, 3] = 1
    return e


def _count(mask, dim=None):
    """Number of valid pixels as a float32 tensor, whatever the loss dtype: the reference
    counts with `mask.sum().float()`, so its `count + 1e-8` is a float32 sum in which the 1e-8
    vanishes for any count >= 1, in its float64 run too (where a float64 count would shift
    the result by 1e-8 / count, ~1e-11, which the fp64 golden check sees)."""
    m = mask if dim is None else mask.flatten(dim)
    return (m.sum() if dim is None else m.sum(dim)).to(torch.float32)


def _masked_mean(values, mask):
    """Sum of `values` over `mask` divided by (float32 count + 1e-8), see `_count`."""
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    return total / (_count(mask) + 1e-8).to(values.dtype)


# ----------------------------------------------------------------------------- 1. normalize

def sanitize_target(points):
    """Teacher cache stores NaN at invalid pixels; one NaN would reach every sum it is in
    (a masked product NaN * 0 is still NaN), so every non-finite coordinate becomes 0."""
    return torch.where(torch.isfinite(points), points, torch.zeros_like(points))


def normalize(points, poses, mask):
    """Divide each sample's points (all pixels) and pose translations by
    nf_b = max(sum_valid |p| / (|V_b| + 1e-8), 1e-6); a sample without valid pixels keeps
    nf = 1. Returns (points, poses, nf). Gradients flow through nf; torch's vector norm has a
    zero gradient at the zero vector."""
    b = points.shape[0]
    norms = torch.linalg.vector_norm(points, dim=-1)
    norms = torch.where(mask, norms, torch.zeros_like(norms))
    count = _count(mask, 1)
    nf = (norms.flatten(1).sum(1) / (count + 1e-8).to(points.dtype)).clamp_min(1e-6)
    nf = torch.where(count == 0, torch.ones_like(nf), nf)
    e = _translation_selector(poses)
    divisor = nf.view(b, 1, 1, 1) * e + (1 - e)
    return points / nf.view(b, 1, 1, 1, 1), poses / divisor, nf


# ----------------------------------------------------------------------------- 2. depth weights

def depth_weights(target, mask):
    """w = 1 / (max(z, floor_(b,n)) + 1e-6) with floor = 0.1 * mean_hw(z m) / (mean_hw(m) + 1e-7)
    per view (the 1e-7 goes on the mean of the mask, not the count). Returns (w, floor)."""
    z = target[..., 2]
    m = mask.to(z.dtype)
    # The ratio first, then the 0.1: the same value as 0.1 * mean_z / (...), but this order
    # rounds like the reference (bit-exact floors and weights in float32).
    floor = 0.1 * ((z * m).mean((2, 3)) / (m.mean((2, 3)) + 1e-7))
    weights = 1.0 / (torch.maximum(z, floor[:, :, None, None]) + 1e-6)
    return weights, floor


# ----------------------------------------------------------------------------- 3. optimal scale

def roe_subsample_index(m, n_out=ROE_POINTS, device=None):
    """Which of m list entries each of n_out subsampled points takes:
    src(j) = min(floor(f32(j) * f32(m / n_out)), m - 1), in float32 throughout (torch's legacy
    'nearest' rule). `m` may be an int or an int64 tensor of shape [B] (then [B, n_out]).

    Not the integer rule floor(j*m/n_out): the float32 product can round up to the next
    integer (165 of 4096 indices differ at m = 2,320,640) and the reference uses float32.
    """
    m = torch.as_tensor(m, device=device)
    j = torch.arange(n_out, dtype=torch.float32, device=m.device)
    ratio = m.to(torch.float32) / float(n_out)        # float32(m) / n_out, a float32 division
    idx = torch.floor(j * ratio[..., None]).long()    # product rounded to float32, then floor
    return torch.minimum(idx, (m - 1)[..., None]).clamp_min(0)


def align_scale(x, y, w):
    """Exact weighted-L1 scale, rows independent: for x, y, w [R, n] solve
    min_a sum_i w_i |a x_i - y_i| as the weighted median of r_i = y_i s_i / max(|x_i|, 1e-7)
    with weights w_i |x_i| (s_i = sign(x_i), so x_i = 0 drops out).

    Sorted by r, D_k = 2 sum_{l<=k} c_l - sum_l c_l (c = w|x|); a = r at the first k with
    D_k >= 0, the last position if none. The running sum is accumulated in float64 and rounded
    to the inputs' dtype, as torch's CPU cumsum does for float32 (the Rust port does the same),
    so the result does not depend on the device's scan order.

    Returns a dict: a [R], pivot (index into the row) [R], search_position [R], objective [R]
    (sum w |a|x| - y s|), ratio_sorted [R, n], derivative [R, n].
    """
    dtype = x.dtype
    s = torch.sign(x)
    xa, ys = x.abs(), y * s
    r = ys / xa.clamp_min(1e-7)
    # Stable sort: tied ratios keep their input order, as the Rust port's sort_by.
    r_sorted, order = torch.sort(r, dim=-1, stable=True)
    c = torch.gather(w * xa, -1, order)
    cum = torch.cumsum(c.to(torch.float64), dim=-1)
    total = cum[:, -1:].to(dtype)
    derivative = 2 * cum.to(dtype) - total
    ge = derivative >= 0
    # argmax returns the first maximal index, i.e. the first k with D_k >= 0 (no host sync).
    k = torch.where(ge.any(-1), ge.to(torch.uint8).argmax(-1),
                    torch.full_like(order[:, 0], x.shape[-1] - 1))
    pivot = torch.gather(order, -1, k[:, None])[:, 0]
    a = torch.gather(r, -1, pivot[:, None])[:, 0]
    objective = (w * (a[:, None] * xa - ys).abs()).to(torch.float64).sum(-1).to(dtype)
    return {"a": a, "pivot": pivot, "search_position": k, "objective": objective,
            "ratio_sorted": r_sorted, "derivative": derivative}


@torch.no_grad()
def roe_scale(pred, target, weights, mask, n_points=ROE_POINTS):
    """Optimal scale s*_b per sample (detached):

    1. list the valid pixels in row-major (view, row, column) order, M entries, and take
       n_points of them by roe_subsample_index(M); the same entries pick the student point,
       the teacher point and the weight;
    2. flatten the n_points x 3 coordinates point-major into x, y and the repeated weight;
    3. a = align_scale(x, y, w); 4. s* = max(|a|, 1e-6) (OTT3R). A sample with M = 0 gets 1
       (the reference fits points that are all 1).

    The k-th valid pixel is found by a search in the running count of the mask instead of a
    nonzero() list, so the whole fit is batched and never waits for the device.
    """
    b = pred.shape[0]
    px = mask[0].numel()
    valid_count = torch.cumsum(mask.reshape(b, px).long(), dim=1)     # [B, P]
    m = valid_count[:, -1]                                           # [B] = M
    src = roe_subsample_index(m, n_points)                           # [B, n] list entries
    # Pixel holding list entry i = first pixel whose running count reaches i + 1.
    pix = torch.searchsorted(valid_count, src + 1).clamp_max(px - 1)  # [B, n]
    take3 = lambda t: torch.gather(t.reshape(b, px, 3), 1, pix[..., None].expand(-1, -1, 3))
    xs, ys = take3(pred), take3(target)                              # [B, n, 3]
    ws = torch.gather(weights.reshape(b, px), 1, pix)                # [B, n]
    fit = align_scale(xs.reshape(b, -1), ys.reshape(b, -1),
                      ws[..., None].expand(-1, -1, 3).reshape(b, -1))
    empty = m == 0
    one = torch.ones_like(fit["a"])
    scale_raw = torch.where(empty, one, fit["a"])
    scale = torch.where(empty, one, fit["a"].abs().clamp_min(1e-6))
    return {"scale": scale, "scale_raw": scale_raw, "valid": m, "src_index": src,
            "pixel_index": pix, "pivot_pixel": torch.gather(pix, 1, (fit["pivot"] // 3)[:, None])[:, 0],
            "pivot_coord": fit["pivot"] % 3, "src": xs, "tgt": ys, "weights": ws, **fit}


# ----------------------------------------------------------------------------- 4. point loss

def point_loss(pred, target, weights, scale, mask):
    """aligned = s*_b pred (all pixels, s* constant); e = |aligned - target| w over the three
    coordinates of valid pixels; loss = sum e / (3 |valid|), one mean over the whole batch.
    Returns (loss, aligned, loss_map)."""
    b = pred.shape[0]
    aligned = pred * scale.detach().view(b, 1, 1, 1, 1)
    err = (aligned - target).abs() * weights[..., None]   # torch: d|x|/dx = 0 at x = 0
    loss_map = torch.where(mask[..., None], err, torch.zeros_like(err))
    loss = loss_map.sum() / (3 * mask.to(pred.dtype).sum())
    return loss, aligned, loss_map


# ----------------------------------------------------------------------------- 5. normal loss

def depth_edges(z, rtol=EDGE_RTOL):
    """Teacher depth edges of z [B, N, H, W]: over each pixel's 3x3 window clipped at the
    border, (max z - min z) / z > rtol, with NaN (0/0) as 0 and +inf as an edge. No mask, so
    the zeros at invalid pixels make their neighbours edges."""
    # A window clipped at the border sees the same max / min as one over a replicated border.
    zp = F.pad(z, (1, 1, 1, 1), mode="replicate")
    hi = F.max_pool2d(zp, 3, stride=1)
    lo = -F.max_pool2d(-zp, 3, stride=1)
    r = (hi - lo) / z
    r = torch.where(torch.isnan(r), torch.zeros_like(r), r)
    return r > rtol


def _cell_normals(p):
    """[B, N, H-1, W-1, 4, 3] the four unnormalised corner normals of every 2x2 cell."""
    lu, ru = p[:, :, :-1, :-1], p[:, :, :-1, 1:]
    ld, rd = p[:, :, 1:, :-1], p[:, :, 1:, 1:]
    cross = lambda a, o, c: torch.linalg.cross(a - o, c - o, dim=-1)
    return torch.stack([cross(ru, rd, ld), cross(lu, ru, rd),
                        cross(ld, lu, ru), cross(rd, ld, lu)], dim=4)


def _cell_validity(m):
    """[B, N, H-1, W-1, 4] each corner normal's three pixels valid (same order as the normals)."""
    lu, ru = m[:, :, :-1, :-1], m[:, :, :-1, 1:]
    ld, rd = m[:, :, 1:, :-1], m[:, :, 1:, 1:]
    return torch.stack([ru & ld & rd, lu & rd & ru, ld & ru & lu, rd & lu & ld], dim=4)


def normal_loss(aligned, target, mask):
    """Angle between the student's and the teacher's corner normals per 2x2 cell, where all
    three corners are valid and not teacher depth edges; angle = atan2(|n_s x n_t| + 1e-12,
    n_s . n_t) clamped to [1, 90] deg, smoothed by f(a) = 0.5 a^2/beta below beta = 3 deg,
    a - beta/2 above. loss = mean over ALL cells of the cell's sum / (4 max(H, W)).
    Returns a dict (loss, cell_loss, angle, cell_mask, normal_mask, not_edge, normals)."""
    h, w = aligned.shape[2:4]
    not_edge = ~depth_edges(target[..., 2])
    normal_mask = mask & not_edge
    n_s, n_t = _cell_normals(aligned), _cell_normals(target)
    cell_mask = _cell_validity(normal_mask)
    sin_part = torch.linalg.vector_norm(torch.linalg.cross(n_s, n_t, dim=-1), dim=-1) + 1e-12
    cos_part = (n_s * n_t).sum(-1)
    # Invalid normals can be zero vectors; give atan2 harmless arguments there so their
    # (discarded) gradient is 0, not NaN.
    one = torch.ones_like(cos_part)
    raw = torch.atan2(torch.where(cell_mask, sin_part, one), torch.where(cell_mask, cos_part, one))
    beta = 3.0 * DEG
    a = raw.clamp(DEG, 90.0 * DEG)
    f = torch.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)
    f = torch.where(cell_mask, f, torch.zeros_like(f))
    cell_loss = f.sum(-1)
    loss = cell_loss.mean() / (4 * max(h, w))
    return {"loss": loss, "cell_loss": cell_loss, "angle": torch.where(cell_mask, raw, 0 * raw),
            "cell_mask": cell_mask, "normal_mask": normal_mask, "not_edge": not_edge,
            "normals_pred": n_s, "normals_tgt": n_t}


# ----------------------------------------------------------------------------- 6. camera loss

def camera_pairs(n):
    """Ordered pairs (i, j), i != j, row-major: N(N-1) of them."""
    return [(i, j) for i in range(n) for j in range(n) if j != i]


def _relative_poses(poses):
    """[B, N, N, 4, 4], entry (i, j) = inverse(P_i) @ P_j with the rigid inverse
    [[R^T, -R^T t], [0, 0, 0, 1]] and a full 4x4 product (so P_j's bottom row takes part)."""
    b, n = poses.shape[:2]
    rt = poses[..., :3, :3].transpose(-1, -2)
    t_inv = -(rt @ poses[..., :3, 3:])
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=poses.dtype,
                          device=poses.device).expand(b, n, 1, 4)
    inv = torch.cat([torch.cat([rt, t_inv], dim=-1), bottom], dim=-2)
    return inv[:, :, None] @ poses[:, None, :]


def camera_loss(pred, target, scale, opts=None):
    """Relative-pose loss over all ordered view pairs, student translations times s*:
    trans_loss = mean Huber_0.1 over all B*P*3 translation coordinates, rot_loss = mean
    acos(clamp((tr(R_s^T R_t) - 1)/2, -1+1e-6, 1-1e-6)), loss = weight * trans + rot.
    Returns a dict (loss, trans_loss, rot_loss and the intermediates the golden file has)."""
    opts = opts or CameraOptions()
    b, n = pred.shape[:2]
    e = _translation_selector(pred)
    pred_scaled = pred * (scale.detach().view(b, 1, 1, 1) * e + (1 - e))
    rel_pred, rel_tgt = _relative_poses(pred_scaled), _relative_poses(target)
    pairs = camera_pairs(n)
    flat = torch.tensor([i * n + j for i, j in pairs], device=pred.device)
    sp = rel_pred.flatten(1, 2)[:, flat]      # [B, P, 4, 4]
    st = rel_tgt.flatten(1, 2)[:, flat]
    t_pred, t_tgt = sp[..., :3, 3], st[..., :3, 3]
    d = t_pred - t_tgt
    if opts.translation_norm == "baseline":
        baseline = torch.linalg.vector_norm(t_tgt.detach(), dim=-1).mean(1).clamp_min(MIN_BASELINE)
        d = d / baseline[:, None, None]
    elif opts.translation_norm != "points":
        raise ValueError(f"translation_norm {opts.translation_norm!r}: points or baseline")
    trans_loss = F.huber_loss(d, torch.zeros_like(d), reduction="mean", delta=HUBER_DELTA)
    # The trace of the 3x3 product, literally: the element-wise form sum_kl R_s[k,l] R_t[k,l]
    # is equal but rounds differently (1 ulp of cos, which acos near 1 turns into ~6e-6 rad).
    trace = torch.diagonal(sp[..., :3, :3].transpose(-1, -2) @ st[..., :3, :3],
                           dim1=-2, dim2=-1).sum(-1)
    rot_cos = ((trace - 1) / 2).clamp(-1 + 1e-6, 1 - 1e-6)
    rot_err = torch.acos(rot_cos)
    rot_loss = rot_err.mean()
    loss = opts.translation_weight * trans_loss + rot_loss
    return {"loss": loss, "trans_loss": trans_loss, "rot_loss": rot_loss,
            "pred_pose_scaled": pred_scaled, "rel_pred": rel_pred, "rel_target": rel_tgt,
            "t_pred": t_pred, "t_target": t_tgt, "rot_cos": rot_cos, "rot_err": rot_err,
            "pairs": pairs}


# ----------------------------------------------------------------------------- 7. confidence

def confidence_loss(pred_conf, target_conf, aligned, target, mask):
    """OTT3R's confidence losses on logits x against teacher probabilities c:
    labels y = [mean_xyz |aligned - T| / (max(T_z, 1e-6) + 1e-6) < 0.02] (no gradient);
    bce = BCE-with-logits(x, y), l1 = |sigmoid(x) - c|, hybrid = c bce + (1 - c) l1 (c a
    constant); each mode's loss = sum over valid pixels / (|valid| + 1e-8), whole batch.
    Returns a dict: hybrid, bce, l1 losses, per-pixel maps, labels, statistics."""
    x = pred_conf[..., 0]
    c = target_conf[..., 0].detach()
    with torch.no_grad():
        depth = target[..., 2:3].clamp_min(1e-6)
        point_error = ((aligned - target).abs() / (depth + 1e-6)).mean(-1)
        # Labels in the inputs' dtype: exact in float32, and in float64 the BCE then runs in
        # float64 too (the golden fp64 run does the same).
        labels = (point_error < LABEL_THRESHOLD).to(x.dtype)
    # max(x,0) - x y + log(1 + e^-|x|) written as x (1 - y) - log sigmoid(x): equal values,
    # and its gradient sigmoid(x) - y is exact at x = 0 too (the max/abs form has kinks there).
    bce = x * (1 - labels) - F.logsigmoid(x)
    prob = torch.sigmoid(x)
    l1 = (prob - c).abs()
    hybrid = c * bce + (1 - c) * l1
    mean = lambda v: _masked_mean(v, mask)
    return {"hybrid": mean(hybrid), "bce": mean(bce), "l1": mean(l1),
            "bce_map": bce, "l1_map": l1, "hybrid_map": hybrid,
            "labels": labels, "point_error": point_error,
            "pos_ratio": mean(labels).detach(), "pred_mean": mean(prob).detach(),
            "bce_weight": mean(c).detach()}


# ----------------------------------------------------------------------------- 8. total

def ott3r_loss(student, teacher, weights=None):
    """The whole OTT3R loss in the reference's order; returns every term (0-d tensors):

    total = local_pts_loss + w.normal normal_loss + w.camera camera_loss
            + w.confidence conf_loss(w.confidence_mode)

    plus trans/rot parts, all three confidence modes, the statistics and s* ([B], detached).
    Gradients reach the student's points (also through nf, which the camera term sees via the
    translations), logits and poses; s* and the teacher are constants. A batch without any
    valid pixel gives zeros that are still connected to the student's outputs (as OTT3R).
    """
    weights = weights or LossWeights.ott3r_base()
    mask = teacher["mask"]
    pts = student["local_points"]
    b, n, h, w = pts.shape[:4]
    for key, t, shape in (("student.conf", student["conf"], (b, n, h, w, 1)),
                          ("student.camera_poses", student["camera_poses"], (b, n, 4, 4)),
                          ("teacher.local_points", teacher["local_points"], (b, n, h, w, 3)),
                          ("teacher.conf", teacher["conf"], (b, n, h, w, 1)),
                          ("teacher.camera_poses", teacher["camera_poses"], (b, n, 4, 4)),
                          ("teacher.mask", mask, (b, n, h, w))):
        if tuple(t.shape) != shape:
            raise ValueError(f"loss input `{key}` has shape {tuple(t.shape)}, expected {shape}")

    if not bool(mask.any()):  # one host sync; the Rust port decides this on the host too
        zero = 0 * (pts.sum() + student["conf"].sum() + student["camera_poses"].sum())
        out = {k: zero for k in ("total", "local_pts_loss", "normal_loss", "camera_loss",
                                 "trans_loss", "rot_loss", "conf_loss", "conf_loss_hybrid",
                                 "conf_loss_bce", "conf_loss_l1")}
        out.update({k: zero.detach() for k in ("conf_pos_ratio", "conf_pred_mean",
                                               "conf_bce_weight")})
        out["scale"] = torch.ones(b, dtype=pts.dtype, device=pts.device)
        return out

    pred_pts, pred_poses, _ = normalize(pts, student["camera_poses"], mask)
    tgt_pts, tgt_poses, _ = normalize(sanitize_target(teacher["local_points"].detach()),
                                      teacher["camera_poses"].detach(), mask)
    dw, _ = depth_weights(tgt_pts, mask)
    roe = roe_scale(pred_pts, tgt_pts, dw, mask)
    scale = roe["scale"]

    point, aligned, _ = point_loss(pred_pts, tgt_pts, dw, scale, mask)
    normal = normal_loss(aligned, tgt_pts, mask)["loss"]
    cam = camera_loss(pred_poses, tgt_poses, scale, weights.camera_terms)
    conf = confidence_loss(student["conf"], teacher["conf"].detach(), aligned, tgt_pts, mask)
    if weights.confidence_mode not in ("hybrid", "bce", "l1"):
        raise ValueError(f"confidence_mode {weights.confidence_mode!r}: hybrid, bce or l1")
    conf_loss = conf[weights.confidence_mode]
    total = (point + weights.normal * normal + weights.camera * cam["loss"]
             + weights.confidence * conf_loss)
    return {"total": total, "local_pts_loss": point, "normal_loss": normal,
            "camera_loss": cam["loss"], "trans_loss": cam["trans_loss"],
            "rot_loss": cam["rot_loss"], "conf_loss": conf_loss,
            "conf_loss_hybrid": conf["hybrid"], "conf_loss_bce": conf["bce"],
            "conf_loss_l1": conf["l1"], "conf_pos_ratio": conf["pos_ratio"],
            "conf_pred_mean": conf["pred_mean"], "conf_bce_weight": conf["bce_weight"],
            "scale": scale, "pivot_pixel": roe["pivot_pixel"], "pivot_coord": roe["pivot_coord"]}
