"""An independent PyTorch implementation of the pi3 network (a baseline tool, not the product).

Written from the architecture description in `tests/golden/pi3_tiny/README.md`; no reference
code was used. Parameter and buffer names equal the reference state_dict keys, so the released
checkpoint and the golden `weights.safetensors` load with `strict=True`.

    model = Pi3(tiny_config("tests/golden/pi3_tiny/config.json"))   # or Pi3(released_config())
    out = model(imgs)            # imgs [B, N, 3, H, W] in [0, 1], H and W multiples of 14
    out["points"], out["local_points"], out["conf"], out["camera_poses"]

`model(imgs, debug=True)` also returns the golden `debug.*` intermediates.

dtype: the module may be cast with `.to(torch.bfloat16)` / `.half()`. Everything then runs in
that dtype except the position-embedding resize, the RoPE angle tables and the camera SVD, which
run in float32 (float64 when the model is float64) and are cast back.
"""

import copy
import json
import math
import os

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["Pi3", "released_config", "tiny_config", "aa_bicubic_matrix", "forward_flops"]


# ----------------------------------------------------------------------------- config

_RELEASED = {
    "patch_size": 14,
    "encoder": {
        "pos_embed_grid": [37, 37], "embed_dim": 1024, "depth": 24, "num_heads": 16,
        "mlp_hidden_dim": 4096, "num_register_tokens": 4, "layer_scale_init": 1.0,
        "norm_eps": 1e-6,
    },
    "decoder": {
        "embed_dim": 1024, "depth": 36, "num_heads": 16, "mlp_hidden_dim": 4096,
        "qk_norm_eps": 1e-5, "layer_scale_init": 0.01, "norm_eps": 1e-6,
        "num_register_tokens": 5,
    },
    "rope": {"base_freq": 100.0},
    "head_decoders": {
        "in_dim": 2048, "embed_dim": 1024, "depth": 5, "num_heads": 16, "mlp_ratio": 4,
        "norm_eps": 1e-6, "point_conf_out_dim": 1024, "camera_out_dim": 512,
    },
    "camera_head": {"dim": 512, "res_blocks": 2},
    "image_normalization": {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]},
}


def released_config():
    """The released checkpoint's hyperparameters (same field names as config.json's blocks)."""
    return copy.deepcopy(_RELEASED)


def tiny_config(path):
    """The `tiny` block of the golden config.json (`path` = the file or its folder)."""
    if os.path.isdir(path):
        path = os.path.join(path, "config.json")
    with open(path) as f:
        return json.load(f)["tiny"]


def _hidden(c):
    return int(c.get("mlp_hidden_dim") or round(c["embed_dim"] * c["mlp_ratio"]))


def _acc_dtype(dtype):
    """Dtype for the few steps the reference does in float32 (float64 stays float64)."""
    return torch.float64 if dtype == torch.float64 else torch.float32


# ----------------------------------------------------------------------------- helpers

def _cubic(x, a=-0.5):
    x = np.abs(x)
    return np.where(x < 1, ((a + 2) * x - (a + 3)) * x * x + 1,
                    np.where(x < 2, (((x - 5) * x + 8) * x - 4) * a, 0.0))


def aa_bicubic_matrix(n_in, n_out):
    """[n_out, n_in] matrix of the antialiased bicubic resize (PIL / torch antialias=True,
    align_corners=False, a = -0.5) along one axis, in float64.

    An explicit matrix instead of F.interpolate: it is exact on every device/version and the
    a = -0.5 kernel is visible here rather than implied by a backend.
    """
    s = n_in / n_out
    support, inv = (2.0 * s, 1.0 / s) if s >= 1 else (2.0, 1.0)
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        c = (i + 0.5) * s
        lo = max(int(c - support + 0.5), 0)  # int() truncates toward zero, as the rule says
        hi = min(int(c + support + 0.5), n_in)
        j = np.arange(lo, hi)
        w = _cubic((j - c + 0.5) * inv)
        m[i, lo:hi] = w / w.sum()  # out-of-range taps dropped, the rest renormalised
    return m


def rope_tables(pos, head_dim, base, dtype):
    """cos / sin tables [T, head_dim] for integer positions pos [T, 2] = (y, x).

    Layout per head vector: [y-half | x-half], each half rotate-half with D/2 frequencies
    f_k = base^(-2k/D). Angles are formed in float32 like the reference, then cast.
    """
    acc = _acc_dtype(dtype)
    d = head_dim // 2
    inv_freq = 1.0 / base ** (torch.arange(0, d, 2, dtype=acc, device=pos.device) / d)
    ang = pos.to(acc)[:, :, None] * inv_freq  # [T, 2, D/2]
    ang = torch.cat([ang, ang], dim=-1).flatten(1)  # [T, 2*D] = [θy, θy, θx, θx]
    return ang.cos().to(dtype), ang.sin().to(dtype)


def apply_rope(x, cos, sin):
    """x [..., T, d]; rotate-half inside each of the two halves."""
    q0, q1, q2, q3 = x.chunk(4, dim=-1)
    rot = torch.cat([-q1, q0, -q3, q2], dim=-1)
    return x * cos + rot * sin


def grid_positions(num_special, h, w, device=None):
    """[num_special + h*w, 2] int64: specials at (0, 0), patch (r, c) at (r+1, c+1)."""
    r, c = torch.meshgrid(torch.arange(1, h + 1), torch.arange(1, w + 1), indexing="ij")
    grid = torch.stack([r.flatten(), c.flatten()], dim=-1)
    pos = torch.cat([torch.zeros(num_special, 2, dtype=torch.long), grid])
    return pos.to(device)


def nearest_rotation(m):
    """m [B, 3, 3] -> the rotation nearest to m with rows normalised (SVD + reflection fix)."""
    m = F.normalize(m, dim=-1, eps=1e-12)
    u, _, vh = torch.linalg.svd(m)
    # Singular values are sorted descending, so the last direction is the smallest one.
    flip = torch.ones_like(m[:, :, 0])
    flip[:, 2] = torch.linalg.det(u @ vh)
    return u @ (flip[:, :, None] * vh)


# ----------------------------------------------------------------------------- modules

class LayerScale(nn.Module):
    def __init__(self, dim, init):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x):
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Attention(nn.Module):
    def __init__(self, dim, heads, qk_norm_eps=None):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        if qk_norm_eps is not None:  # registered after proj: the checkpoint's key order
            self.q_norm = nn.LayerNorm(dim // heads, eps=qk_norm_eps)
            self.k_norm = nn.LayerNorm(dim // heads, eps=qk_norm_eps)
        else:
            self.q_norm = self.k_norm = None

    def forward(self, x, rope=None, views=1):
        """x [B*N, T, C]. views > 1: global attention, the `views` consecutive sequences of a
        scene form one joint sequence (view-major); rope tables are [T, d] for one view."""
        bn, t, c = x.shape
        b, seq = bn // views, views * t
        # (B*N, T, C) and (B, N*T, C) are the same memory, so the joint view is free.
        qkv = self.qkv(x).view(b, seq, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # [b, heads, seq, d]
        if self.q_norm is not None:
            q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            cos, sin = (r.repeat(views, 1) for r in rope)  # same positions in every view
            q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        o = F.scaled_dot_product_attention(q, k, v)  # scale 1/sqrt(d)
        return self.proj(o.transpose(1, 2).reshape(bn, t, c))


class Block(nn.Module):
    """Pre-norm block; LayerScale when ls_init is given, qk-norm when qk_norm_eps is given."""

    def __init__(self, dim, heads, hidden, eps, ls_init=None, qk_norm_eps=None):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, heads, qk_norm_eps)
        self.ls1 = LayerScale(dim, ls_init) if ls_init is not None else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, hidden)
        self.ls2 = LayerScale(dim, ls_init) if ls_init is not None else nn.Identity()

    def forward(self, x, rope=None, views=1):
        x = x + self.ls1(self.attn(self.norm1(x), rope, views))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, dim, patch):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, stride=patch)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)  # token = row*w + col


class Encoder(nn.Module):
    """DINOv2 ViT with cls + register tokens; returns the final-normed patch tokens."""

    def __init__(self, c, patch):
        super().__init__()
        dim, (m0, m1) = c["embed_dim"], c["pos_embed_grid"]
        self.grid = (m0, m1)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + m0 * m1, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, c["num_register_tokens"], dim))
        self.patch_embed = PatchEmbed(dim, patch)
        self.blocks = nn.ModuleList(
            Block(dim, c["num_heads"], _hidden(c), c["norm_eps"], ls_init=c["layer_scale_init"])
            for _ in range(c["depth"]))
        self.norm = nn.LayerNorm(dim, eps=c["norm_eps"])

    def pos_embedding(self, h, w, square_image):
        pe = self.pos_embed
        m0, m1 = self.grid
        if h * w == m0 * m1 and square_image:  # the reference's exact skip condition
            return pe
        acc = _acc_dtype(pe.dtype)
        wy, wx = (torch.from_numpy(aa_bicubic_matrix(i, o)).to(pe.device, acc)
                  for i, o in ((m0, h), (m1, w)))
        grid = pe[0, 1:].to(acc).view(m0, m1, -1)
        grid = torch.einsum("ia,jb,abc->ijc", wy, wx, grid).reshape(1, h * w, -1)
        return torch.cat([pe[:, :1], grid.to(pe.dtype)], dim=1)

    def forward(self, x, dbg=None):
        bn, _, hh, ww = x.shape
        p = self.patch_embed.proj.stride[0]
        patches = self.patch_embed(x)
        pos = self.pos_embedding(hh // p, ww // p, hh == ww)
        tok = torch.cat([self.cls_token.expand(bn, -1, -1), patches], dim=1) + pos
        r = self.register_tokens.shape[1]
        seq = torch.cat([tok[:, :1], self.register_tokens.expand(bn, -1, -1), tok[:, 1:]], 1)
        if dbg is not None:
            dbg.update({"debug.encoder_patch_embed": patches,
                        "debug.encoder_pos_embed": pos, "debug.encoder_tokens_in": seq})
        for i, blk in enumerate(self.blocks):
            seq = blk(seq)
            if dbg is not None:
                dbg[f"debug.encoder_block{i}"] = seq
        seq = self.norm(seq)
        if dbg is not None:
            dbg["debug.encoder_cls_token"] = seq[:, 0]
            dbg["debug.encoder_reg_tokens"] = seq[:, 1:1 + r]
        return seq[:, 1 + r:]


class HeadDecoder(nn.Module):
    """projects -> frame-attention blocks with RoPE (no qk-norm, no LayerScale) -> linear_out."""

    def __init__(self, c, out_dim):
        super().__init__()
        dim = c["embed_dim"]
        self.projects = nn.Linear(c["in_dim"], dim)
        self.blocks = nn.ModuleList(Block(dim, c["num_heads"], _hidden(c), c["norm_eps"])
                                    for _ in range(c["depth"]))
        self.linear_out = nn.Linear(dim, out_dim)

    def forward(self, x, rope):
        x = self.projects(x)
        for blk in self.blocks:
            x = blk(x, rope)
        return self.linear_out(x)


class PixelHead(nn.Module):
    """Linear per patch token, then pixel shuffle by the patch size, channels last."""

    def __init__(self, in_dim, channels, patch):
        super().__init__()
        self.patch = patch
        self.proj = nn.Linear(in_dim, channels * patch * patch)

    def forward(self, tok, h, w):
        y = self.proj(tok).transpose(1, 2).unflatten(2, (h, w))  # [B', c*p*p, h, w]
        return F.pixel_shuffle(y, self.patch).permute(0, 2, 3, 1)  # [B', H, W, c]


class ResConvBlock(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.res_conv1, self.res_conv2, self.res_conv3 = (nn.Linear(d, d) for _ in range(3))

    def forward(self, x):
        return x + F.relu(self.res_conv3(F.relu(self.res_conv2(F.relu(self.res_conv1(x))))))


class CameraHead(nn.Module):
    def __init__(self, d, res_blocks):
        super().__init__()
        self.res_conv = nn.ModuleList(ResConvBlock(d) for _ in range(res_blocks))
        self.more_mlps = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU())
        self.fc_t = nn.Linear(d, 3)
        self.fc_rot = nn.Linear(d, 9)

    def forward(self, tok, dbg=None):
        x = tok
        for blk in self.res_conv:
            x = blk(x)
        pooled = x.mean(dim=1)
        feat = self.more_mlps(pooled)
        t, rot = self.fc_t(feat), self.fc_rot(feat)
        if dbg is not None:
            dbg.update({"debug.camera_res_conv_out": x, "debug.camera_pooled": pooled,
                        "debug.camera_mlp_out": feat, "debug.camera_t_raw": t,
                        "debug.camera_rot_raw": rot})
        # torch has no half-precision SVD; the reference also does this step in float32.
        r = nearest_rotation(rot.view(-1, 3, 3).to(_acc_dtype(rot.dtype))).to(rot.dtype)
        return r, t


class Pi3(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = copy.deepcopy(cfg)
        p, enc, dec, hd = cfg["patch_size"], cfg["encoder"], cfg["decoder"], cfg["head_decoders"]
        norm = cfg["image_normalization"]
        # Attribute order = state_dict order of the reference (params, buffers, children).
        self.register_token = nn.Parameter(torch.zeros(1, 1, dec["num_register_tokens"],
                                                       dec["embed_dim"]))
        self.register_buffer("image_mean", torch.tensor(norm["mean"]).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(norm["std"]).view(1, 3, 1, 1))
        self.encoder = Encoder(enc, p)
        # The OTT3R students' `encoder_proj` Linear(encoder width -> decoder width), present only
        # when the widths differ (as in stages/nn/src/model.rs). pi3's widths are equal, so it
        # has none and its state_dict keys are unchanged (a None attribute registers nothing).
        self.encoder_proj = (nn.Linear(enc["embed_dim"], dec["embed_dim"])
                             if enc["embed_dim"] != dec["embed_dim"] else None)
        self.decoder = nn.ModuleList(
            Block(dec["embed_dim"], dec["num_heads"], _hidden(dec), dec["norm_eps"],
                  ls_init=dec["layer_scale_init"], qk_norm_eps=dec["qk_norm_eps"])
            for _ in range(dec["depth"]))
        self.point_decoder = HeadDecoder(hd, hd["point_conf_out_dim"])
        self.point_head = PixelHead(hd["point_conf_out_dim"], 3, p)
        self.conf_decoder = HeadDecoder(hd, hd["point_conf_out_dim"])
        self.conf_head = PixelHead(hd["point_conf_out_dim"], 1, p)
        self.camera_decoder = HeadDecoder(hd, hd["camera_out_dim"])
        self.camera_head = CameraHead(cfg["camera_head"]["dim"], cfg["camera_head"]["res_blocks"])

    def forward(self, imgs, debug=False):
        bsz, n, _, hh, ww = imgs.shape
        p = self.cfg["patch_size"]
        assert hh % p == 0 and ww % p == 0, f"H, W must be multiples of {p}"
        h, w = hh // p, ww // p
        dbg = {} if debug else None
        base = float(self.cfg["rope"]["base_freq"])

        x = (imgs.reshape(bsz * n, 3, hh, ww) - self.image_mean) / self.image_std
        if debug:
            dbg["debug.images_normalized"] = x
        x = self.encoder(x, dbg)
        if debug:
            dbg["debug.encoder_tokens"] = x
        if self.encoder_proj is not None:
            x = self.encoder_proj(x)

        r = self.register_token.shape[2]
        pos = grid_positions(r, h, w, x.device)
        x = torch.cat([self.register_token[0].expand(bsz * n, -1, -1), x], dim=1)
        rope = rope_tables(pos, self.decoder[0].attn.qkv.in_features // self.decoder[0].attn.heads,
                           base, x.dtype)
        outs = []
        for i, blk in enumerate(self.decoder):
            x = blk(x, rope, views=1 if i % 2 == 0 else n)  # even: frame, odd: global
            if debug:
                dbg[f"debug.decoder_block{i}"] = x
            if i >= len(self.decoder) - 2:
                outs.append(x)
        tokens = torch.cat(outs, dim=-1)
        if debug:
            dbg["debug.decoder_tokens"] = tokens
            dbg["debug.decoder_pos"] = pos.expand(bsz * n, -1, -1)

        hb = self.point_decoder.blocks[0].attn
        rope = rope_tables(pos, hb.qkv.in_features // hb.heads, base, x.dtype)
        pt = self.point_decoder(tokens, rope)
        cf = self.conf_decoder(tokens, rope)
        cm = self.camera_decoder(tokens, rope)
        if debug:
            dbg.update({"debug.point_decoder_out": pt, "debug.conf_decoder_out": cf,
                        "debug.camera_decoder_out": cm})

        raw = self.point_head(pt[:, r:], h, w)  # [B', H, W, 3]
        if debug:
            dbg["debug.point_head_raw"] = raw
        z = raw[..., 2:].exp()
        local = torch.cat([raw[..., :2] * z, z], dim=-1)
        conf = self.conf_head(cf[:, r:], h, w)
        rot, t = self.camera_head(cm[:, r:], dbg)

        world = local.flatten(1, 2) @ rot.transpose(1, 2) + t[:, None]  # R p + t per pixel
        poses = torch.zeros(bsz * n, 4, 4, dtype=rot.dtype, device=rot.device)
        poses[:, :3, :3], poses[:, :3, 3], poses[:, 3, 3] = rot, t, 1
        out = {
            "points": world.view(bsz, n, hh, ww, 3),
            "local_points": local.view(bsz, n, hh, ww, 3),
            "conf": conf.reshape(bsz, n, hh, ww, 1),
            "camera_poses": poses.view(bsz, n, 4, 4),
        }
        if debug:
            out.update(dbg)
        return out


# ----------------------------------------------------------------------------- FLOPs

def forward_flops(cfg, n, hh, ww):
    """FLOPs of one forward pass on one scene of n views at hh x ww, by the same rule as the Rust
    side (stages/nn/src/flops.rs): 2 FLOPs per multiply-add of every matrix product (linear
    layers, patch conv, pixel heads, camera MLPs, and attention QK^T and AV, i.e. 4*L*L*d per
    head over a sequence of L tokens). Norms, activations, softmax, RoPE, exp and SVD are not
    counted."""
    p = cfg["patch_size"]
    pt = (hh // p) * (ww // p)

    def blocks(c, views, t, span):
        e, m = c["embed_dim"], _hidden(c)
        linear = 2 * views * t * (e * 3 * e + e * e + 2 * e * m)
        return linear + (views / span) * 4 * (span * t) ** 2 * e

    enc, dec, hd = cfg["encoder"], cfg["decoder"], cfg["head_decoders"]
    t_enc = 1 + enc["num_register_tokens"] + pt
    f = 2 * n * pt * 3 * p * p * enc["embed_dim"] + enc["depth"] * blocks(enc, n, t_enc, 1)
    if enc["embed_dim"] != dec["embed_dim"]:  # the students' encoder_proj
        f += 2 * n * pt * enc["embed_dim"] * dec["embed_dim"]
    t_dec = dec["num_register_tokens"] + pt
    f += (dec["depth"] + 1) // 2 * blocks(dec, n, t_dec, 1) + dec["depth"] // 2 * blocks(dec, n, t_dec, n)
    he = hd["embed_dim"]
    for out in (hd["point_conf_out_dim"], hd["point_conf_out_dim"], hd["camera_out_dim"]):
        f += 2 * n * t_dec * (hd["in_dim"] * he + he * out) + hd["depth"] * blocks(hd, n, t_dec, 1)
    f += 2 * n * pt * hd["point_conf_out_dim"] * 4 * p * p
    d, rb = cfg["camera_head"]["dim"], cfg["camera_head"]["res_blocks"]
    f += 2 * n * pt * d * d * 3 * rb + 2 * n * (2 * d * d + 12 * d)
    return float(f)
