"""Released SAM2 state_dict names of the image encoder <-> Flax variables, and the layout conversions.

A spec maps every torch key to ``(torch_shape, kind, flax_path)``; ``flax_path`` starts with the variable
collection (``'params'``). ``KINDS`` holds the conversions (torch -> flax, flax -> torch) the SAM2 specs use:

* ``bias``: as is (biases, LayerNorm weight -> scale, free parameters)
* ``linear``: (out, in) -> (in, out)
* ``conv``: OIHW -> HWIO (a depthwise (C, 1, k, k) becomes (k, k, 1, C))
* ``convT``: ConvTranspose (in, out, kh, kw) -> (kh, kw, in, out), no flip (kernel == stride)
* ``nchw``: (1, C, H, W) -> (1, H, W, C)
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from monst3r_jax.sam2.config import SAM2Config

__all__ = ["KINDS", "Spec", "encoder_spec", "to_flax", "to_torch"]

Spec = dict[str, tuple[tuple[int, ...], str, tuple[str, ...]]]

KINDS: dict[str, tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]] = {
    "bias": (lambda w: w, lambda w: w),
    "linear": (lambda w: w.T, lambda w: w.T),
    "conv": (lambda w: w.transpose(2, 3, 1, 0), lambda w: w.transpose(3, 2, 0, 1)),
    "convT": (lambda w: w.transpose(2, 3, 0, 1), lambda w: w.transpose(2, 3, 0, 1)),
    "nchw": (lambda w: w.transpose(0, 2, 3, 1), lambda w: w.transpose(0, 3, 1, 2)),
}


def to_flax(kind: str, w: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(KINDS[kind][0](w))


def to_torch(kind: str, w: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(KINDS[kind][1](w))


def _linear(spec: Spec, t: str, f: tuple, din: int, dout: int) -> None:
    spec[t + ".weight"] = ((dout, din), "linear", f + ("kernel",))
    spec[t + ".bias"] = ((dout,), "bias", f + ("bias",))


def _norm(spec: Spec, t: str, f: tuple, d: int) -> None:
    spec[t + ".weight"] = ((d,), "bias", f + ("scale",))
    spec[t + ".bias"] = ((d,), "bias", f + ("bias",))


def _conv(spec: Spec, t: str, f: tuple, cin: int, cout: int, k: int) -> None:
    spec[t + ".weight"] = ((cout, cin, k, k), "conv", f + ("kernel",))
    spec[t + ".bias"] = ((cout,), "bias", f + ("bias",))


def encoder_spec(cfg: SAM2Config) -> Spec:
    """Every ``image_encoder.*`` key of the released state_dict for ``cfg``."""
    tc, spec = cfg.trunk, {}
    t, f = "image_encoder.trunk", ("params", "image_encoder", "trunk")
    e, (bh, bw), w0 = tc.embed_dim, tc.window_pos_embed_bkg_spatial_size, tc.window_spec[0]
    spec[t + ".pos_embed"] = ((1, e, bh, bw), "nchw", f + ("pos_embed",))
    spec[t + ".pos_embed_window"] = ((1, e, w0, w0), "nchw", f + ("pos_embed_window",))
    _conv(spec, t + ".patch_embed.proj", f + ("patch_embed",), 3, e, 7)
    for i, (din, dout, _heads, _window, _pool) in enumerate(tc.blocks()):
        tb, fb = f"{t}.blocks.{i}", f + (f"blocks_{i}",)
        hidden = int(dout * tc.mlp_ratio)
        _norm(spec, tb + ".norm1", fb + ("norm1",), din)
        _linear(spec, tb + ".attn.qkv", fb + ("attn", "qkv"), din, 3 * dout)
        _linear(spec, tb + ".attn.proj", fb + ("attn", "proj"), dout, dout)
        _norm(spec, tb + ".norm2", fb + ("norm2",), dout)
        _linear(spec, tb + ".mlp.layers.0", fb + ("mlp", "layers_0"), dout, hidden)
        _linear(spec, tb + ".mlp.layers.1", fb + ("mlp", "layers_1"), hidden, dout)
        if din != dout:
            _linear(spec, tb + ".proj", fb + ("proj",), din, dout)
    n, fn = cfg.neck, ("params", "image_encoder", "neck")
    for k, cin in enumerate(n.backbone_channel_list):
        _conv(spec, f"image_encoder.neck.convs.{k}.conv", fn + (f"convs_{k}",), cin, n.d_model, 1)
    return spec
