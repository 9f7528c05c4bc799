"""The OTT3R student presets as PyTorch models (a baseline tool, not the product).

The presets are those of `Pi3Config::preset` in `stages/nn/src/config.rs` (`tiny`,
`ott3r_small`, `ott3r_base`; `pi3` too, for completeness), written out here field by field in
the Rust config's layout, and built with `tools/torch_pi3/pi3_torch.py`'s `Pi3` (which has the
students' `encoder_proj` Linear when the encoder and decoder widths differ, as
`stages/nn/src/model.rs` does). Parameter names equal the Rust trainer's state-dict names, so
a student saved by the Rust trainer (`Trainer::save_weights`, `student.safetensors`) loads with
`strict=True`.

    model = build_student("ott3r_small", seed=1)        # Rust-like fresh init (see init_like_rust)
    python student.py                                   # parameter counts, PyTorch vs Rust

`pi3_torch.Pi3` hard-codes the block flags pi3 has (all biases on; qk-norm in the decoder only;
LayerScale in the encoder and decoder, not in the head decoders; exact GELU). The students
inherit exactly those flags from `Pi3Config::pi3()` (`Pi3Config::student` changes only widths,
depths, heads, register counts, the position grid and the head output widths), and
`check_supported` refuses a config whose flags differ, so the model built here is the Rust
architecture or nothing.
"""

import argparse
import copy
import os
import sys

import torch
import torch.nn as nn

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "torch_pi3"))
from pi3_torch import Pi3  # noqa: E402

__all__ = ["PRESETS", "preset_config", "rust_param_count", "check_supported", "build_student",
           "init_like_rust", "param_count", "print_param_counts", "README_COUNTS"]

PRESETS = ("tiny", "ott3r_small", "ott3r_base")

# Figures the repository states (docs/guide/stages.md "train", docs/results/index.md); tiny is not stated there.
README_COUNTS = {"ott3r_base": 101_816_220, "ott3r_small": 55_052_316, "pi3": 958_696_732}


# ----------------------------------------------------------------------------- configs

def _stack(embed_dim, depth, num_heads, qk_norm, layer_scale, layer_scale_init):
    """A BlockStackConfig with pi3's defaults for everything the presets do not set."""
    return {"embed_dim": embed_dim, "depth": depth, "num_heads": num_heads, "head_dim": None,
            "mlp_ratio": 4.0, "mlp_hidden_dim": None, "qkv_bias": True, "proj_bias": True,
            "ffn_bias": True, "qk_norm": qk_norm, "qk_norm_eps": 1e-5,
            "layer_scale": layer_scale, "layer_scale_init": layer_scale_init, "norm_eps": 1e-6}


def _pi3():
    """`Pi3Config::pi3()` (config.rs `Default` impls)."""
    return {
        "patch_size": 14,
        "encoder": {**_stack(1024, 24, 16, False, True, 1.0),
                    "pos_embed_grid": [37, 37], "num_register_tokens": 4},
        "decoder": {**_stack(1024, 36, 16, True, True, 0.01), "num_register_tokens": 5},
        "rope": {"base_freq": 100.0},
        "head_decoders": {**_stack(1024, 5, 16, False, False, 1.0),
                          "in_dim": 2048, "point_conf_out_dim": 1024, "camera_out_dim": 512},
        "camera_head": {"dim": 512, "res_blocks": 2},
        "image_normalization": {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]},
    }


def _student(enc_dim, enc_depth, enc_heads, dec_dim, dec_depth, dec_heads, head_dim_,
             head_depth, head_heads, point_conf_out, camera_out):
    """`Pi3Config::student` (config.rs), argument for argument."""
    c = _pi3()
    c["encoder"].update(embed_dim=enc_dim, depth=enc_depth, num_heads=enc_heads,
                        pos_embed_grid=[37, 37], num_register_tokens=4)
    c["decoder"].update(embed_dim=dec_dim, depth=dec_depth, num_heads=dec_heads,
                        num_register_tokens=5)
    c["head_decoders"].update(embed_dim=head_dim_, depth=head_depth, num_heads=head_heads,
                              in_dim=2 * dec_dim, point_conf_out_dim=point_conf_out,
                              camera_out_dim=camera_out)
    c["camera_head"]["dim"] = camera_out
    return c


def preset_config(name):
    """The Rust preset `name` (`Pi3Config::preset`) as a config dict in the Rust layout, which
    `pi3_torch.Pi3` reads directly (it uses the same field names)."""
    if name == "pi3":
        return _pi3()
    if name == "ott3r_base":
        return _student(384, 12, 6, 512, 12, 8, 512, 4, 8, 512, 384)
    if name == "ott3r_small":
        return _student(384, 12, 6, 384, 8, 6, 384, 3, 6, 384, 384)
    if name == "tiny":
        c = _student(96, 4, 3, 128, 4, 4, 64, 2, 2, 64, 64)
        c["encoder"]["pos_embed_grid"] = [16, 16]
        return c
    raise ValueError(f"unknown preset {name!r}: pi3, ott3r_base, ott3r_small or tiny")


def _head_dim(s):
    return s["head_dim"] or s["embed_dim"] // s["num_heads"]


def _hidden(s):
    return s["mlp_hidden_dim"] or int(round(s["embed_dim"] * s["mlp_ratio"]))


def _block_params(s):
    """`BlockStackConfig::block_params` (config.rs)."""
    c, i, h = s["embed_dim"], s["num_heads"] * _head_dim(s), _hidden(s)
    b = lambda on, n: n if on else 0  # noqa: E731
    norms = 2 * 2 * c
    attn = c * 3 * i + b(s["qkv_bias"], 3 * i) + i * c + b(s["proj_bias"], c)
    qk = b(s["qk_norm"], 2 * 2 * _head_dim(s))
    ls = b(s["layer_scale"], 2 * c)
    mlp = c * h + b(s["ffn_bias"], h) + h * c + b(s["ffn_bias"], c)
    return norms + attn + qk + ls + mlp


def rust_param_count(cfg):
    """`Pi3Config::param_count` (config.rs), line for line: the Rust side's figure, from the
    hyperparameters only (stages/nn/tests/suite/params_and_config.rs checks that it equals the
    instantiated burn module's `num_params()` for every preset)."""
    p = cfg["patch_size"]
    enc = cfg["encoder"]
    c = enc["embed_dim"]
    grid = enc["pos_embed_grid"][0] * enc["pos_embed_grid"][1]
    encoder = (c + (1 + grid) * c + enc["num_register_tokens"] * c + 3 * p * p * c + c
               + enc["depth"] * _block_params(enc) + 2 * c)
    dec = cfg["decoder"]
    decoder = dec["num_register_tokens"] * dec["embed_dim"] + dec["depth"] * _block_params(dec)
    hd = cfg["head_decoders"]
    hc = hd["embed_dim"]

    def head_dec(out):
        return hd["in_dim"] * hc + hc + hd["depth"] * _block_params(hd) + hc * out + out

    def lin(i, o):
        return i * o + o

    point_head = lin(hd["point_conf_out_dim"], 3 * p * p)
    conf_head = lin(hd["point_conf_out_dim"], p * p)
    cd = cfg["camera_head"]["dim"]
    camera_head = (cfg["camera_head"]["res_blocks"] * 3 * lin(cd, cd) + 2 * lin(cd, cd)
                   + lin(cd, 3) + lin(cd, 9))
    proj = lin(c, dec["embed_dim"]) if c != dec["embed_dim"] else 0
    return (encoder + proj + decoder + 2 * head_dec(hd["point_conf_out_dim"])
            + head_dec(hd["camera_out_dim"]) + point_head + conf_head + camera_head)


def check_supported(cfg):
    """Refuse configs whose block flags `pi3_torch.Pi3` does not implement as written (it
    hard-codes pi3's), and head widths it assumes (`inner_dim == embed_dim`)."""
    want = {"encoder": (False, True), "decoder": (True, True), "head_decoders": (False, False)}
    for stack, (qk, ls) in want.items():
        s = cfg[stack]
        got = {"qkv_bias": s["qkv_bias"], "proj_bias": s["proj_bias"], "ffn_bias": s["ffn_bias"],
               "qk_norm": s["qk_norm"], "layer_scale": s["layer_scale"]}
        exp = {"qkv_bias": True, "proj_bias": True, "ffn_bias": True, "qk_norm": qk,
               "layer_scale": ls}
        if got != exp:
            raise ValueError(f"{stack}: flags {got} differ from pi3's {exp}, which pi3_torch "
                             "hard-codes")
        if s["embed_dim"] % s["num_heads"] or _head_dim(s) * s["num_heads"] != s["embed_dim"]:
            raise ValueError(f"{stack}: pi3_torch needs num_heads x head_dim == embed_dim")
        if stack != "encoder" and _head_dim(s) % 4:
            raise ValueError(f"{stack}: head_dim must be a multiple of 4 for 2D RoPE")
    if cfg["head_decoders"]["in_dim"] != 2 * cfg["decoder"]["embed_dim"]:
        raise ValueError("head_decoders.in_dim must be 2 x decoder embed_dim")
    if cfg["camera_head"]["dim"] != cfg["head_decoders"]["camera_out_dim"]:
        raise ValueError("camera_head.dim must equal head_decoders.camera_out_dim")


# ----------------------------------------------------------------------------- init

@torch.no_grad()
def init_like_rust(model, seed=1):
    """Fresh weights with the distributions of the Rust `ParamBuilder::fresh` initialisers
    (stages/nn/src/layers.rs, encoder.rs, decoder.rs), drawn from torch's RNG seeded with
    `seed` (the values differ from the Rust trainer's: other generator; the distributions are
    the same):

    - Linear weight N(0, 1/d_in), bias 0;
    - patch-embed conv weight N(0, 1/(3 p^2)) (std 1/sqrt(fan_in)), bias 0;
    - encoder cls_token and register_tokens, decoder register_token: N(0, (1e-6)^2);
      encoder pos_embed N(0, 0.02^2);
    - LayerNorm (pre-norms, final norm, q/k norms) weight 1, bias 0;
    - LayerScale gamma = its init (encoder 1.0, decoder 0.01).
    """
    g = torch.Generator(device="cpu").manual_seed(seed)

    def normal_(t, std):
        t.copy_(torch.randn(t.shape, generator=g, dtype=torch.float32).mul_(std).to(t))

    enc_ls = model.cfg["encoder"]["layer_scale_init"]
    dec_ls = model.cfg["decoder"]["layer_scale_init"]
    for name, mod in model.named_modules():
        if isinstance(mod, nn.Linear):
            normal_(mod.weight, (1.0 / mod.in_features) ** 0.5)
            if mod.bias is not None:
                mod.bias.zero_()
        elif isinstance(mod, nn.Conv2d):
            fan_in = mod.in_channels * mod.kernel_size[0] * mod.kernel_size[1]
            normal_(mod.weight, fan_in ** -0.5)
            mod.bias.zero_()
        elif isinstance(mod, nn.LayerNorm):
            mod.weight.fill_(1.0)
            mod.bias.zero_()
        elif type(mod).__name__ == "LayerScale":
            mod.gamma.fill_(enc_ls if name.startswith("encoder.") else dec_ls)
    normal_(model.encoder.cls_token, 1e-6)
    normal_(model.encoder.register_tokens, 1e-6)
    normal_(model.encoder.pos_embed, 0.02)
    normal_(model.register_token, 1e-6)
    return model


def build_student(name, seed=1, device="cpu", weights=None):
    """The preset's model on `device` (float32), Rust-like fresh init, or `weights` (a
    safetensors state dict with the reference's names, e.g. the Rust trainer's
    `student.safetensors`) loaded strictly."""
    cfg = preset_config(name)
    check_supported(cfg)
    model = Pi3(copy.deepcopy(cfg))
    if weights:
        from safetensors.torch import load_file
        model.load_state_dict(load_file(weights), strict=True)
    else:
        init_like_rust(model, seed)
    return model.to(device)


def param_count(model):
    """Trainable parameters (buffers image_mean / image_std excluded, as in Rust)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def print_param_counts(names=PRESETS):
    """One line per preset: the PyTorch module's count, the Rust formula's, the docs'."""
    ok = True
    print(f"{'preset':<12} {'pytorch':>14} {'rust param_count':>17} {'README':>14}  match")
    for name in names:
        cfg = preset_config(name)
        check_supported(cfg)
        with torch.device("meta"):  # shapes only: no memory, no init
            model = Pi3(copy.deepcopy(cfg))
        ours, rust = param_count(model), rust_param_count(cfg)
        readme = README_COUNTS.get(name)
        match = ours == rust and (readme is None or readme == rust)
        ok &= match
        stated = "-" if readme is None else f"{readme:,}"
        print(f"{name:<12} {ours:>14,} {rust:>17,} {stated:>14}  {'yes' if match else 'NO'}")
    return ok


def main():
    ap = argparse.ArgumentParser(description="parameter counts of the student presets")
    ap.add_argument("--preset", action="append", help="preset(s); default tiny, ott3r_small, "
                    "ott3r_base (pi3 also accepted)")
    ap.add_argument("--keys", action="store_true", help="also list the state-dict names/shapes")
    args = ap.parse_args()
    names = args.preset or list(PRESETS)
    ok = print_param_counts(names)
    if args.keys:
        for name in names:
            with torch.device("meta"):
                model = Pi3(preset_config(name))
            for k, v in model.state_dict().items():
                print(f"{name} {k} {list(v.shape)}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
