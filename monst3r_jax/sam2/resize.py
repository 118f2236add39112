"""torch ``F.interpolate`` (align_corners=False) as dense separable matrices: bicubic, bilinear, bilinear+antialias.

Each mode is a (n_out, n_in) weight matrix per axis, computed in float64 numpy from torch's index rules, then
applied with one ``einsum`` per axis (a matmul is far faster on CPU than a gather, and exact in the weights).

* bicubic: source x = (i + 0.5)·n_in/n_out − 0.5 (not clamped), taps floor(x)−1 … floor(x)+2 clamped to the
  border, Keys cubic with A = −0.75; no clamping of the output (values may overshoot).
* bilinear: the same source x clamped at 0, taps floor(x), min(floor(x)+1, n_in−1).
* bilinear + antialias: torch's separable triangle filter of support max(scale, 1) (PIL's rule), weights
  normalised per output sample.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["interp_matrix", "resize_bicubic", "resize_bilinear"]

_A = -0.75


def _cubic_weights(t: np.ndarray) -> np.ndarray:
    """(n,) fractional offsets -> (n, 4) weights of the taps at offsets −1, 0, 1, 2."""
    def near(x):  # |x| <= 1
        return ((_A + 2) * x - (_A + 3)) * x * x + 1

    def far(x):  # 1 < |x| < 2
        return ((_A * x - 5 * _A) * x + 8 * _A) * x - 4 * _A

    return np.stack([far(t + 1), near(t), near(1 - t), far(2 - t)], axis=-1)


def _bicubic(n_in: int, n_out: int) -> np.ndarray:
    x = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
    x0 = np.floor(x)
    w = _cubic_weights(x - x0)
    m = np.zeros((n_out, n_in))
    for k in range(4):
        idx = np.clip(x0.astype(np.int64) - 1 + k, 0, n_in - 1)
        np.add.at(m, (np.arange(n_out), idx), w[:, k])
    return m


def _bilinear(n_in: int, n_out: int) -> np.ndarray:
    x = np.maximum((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0.0)
    i0 = np.floor(x).astype(np.int64)
    lam = x - i0
    i1 = np.minimum(i0 + 1, n_in - 1)
    i0 = np.minimum(i0, n_in - 1)
    m = np.zeros((n_out, n_in))
    np.add.at(m, (np.arange(n_out), i0), 1 - lam)
    np.add.at(m, (np.arange(n_out), i1), lam)
    return m


def _bilinear_aa(n_in: int, n_out: int) -> np.ndarray:
    scale = n_in / n_out
    support = scale if scale >= 1.0 else 1.0
    inv = 1.0 / scale if scale >= 1.0 else 1.0
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        center = scale * (i + 0.5)
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), n_in)
        j = np.arange(lo, hi)
        w = np.maximum(0.0, 1.0 - np.abs((j - center + 0.5) * inv))
        if w.sum() > 0:
            m[i, lo:hi] = w / w.sum()
    return m


_MODES = {"bicubic": _bicubic, "bilinear": _bilinear, "bilinear_aa": _bilinear_aa}


@functools.lru_cache(maxsize=64)
def interp_matrix(n_in: int, n_out: int, mode: str) -> np.ndarray:
    """(n_out, n_in) float64 weights of torch's 1-D resampling ``mode`` ('bicubic' | 'bilinear' | 'bilinear_aa')."""
    if mode not in _MODES:
        raise ValueError(f"unknown interpolation mode {mode!r} (one of {sorted(_MODES)})")
    if n_in < 1 or n_out < 1:
        raise ValueError(f"interpolation sizes must be positive, got {n_in} -> {n_out}")
    m = _MODES[mode](n_in, n_out)
    m.setflags(write=False)
    return m


def _resize(x: jnp.ndarray, size: tuple[int, int], axes: tuple[int, int], mode: str) -> jnp.ndarray:
    x = jnp.asarray(x)
    for ax, n_out in zip(axes, size, strict=True):
        ax = ax % x.ndim
        if x.shape[ax] == n_out:  # every mode is the identity at scale 1
            continue
        m = jnp.asarray(interp_matrix(x.shape[ax], int(n_out), mode), jnp.float32)
        x = jnp.moveaxis(jnp.tensordot(m, x, axes=((1,), (ax,)), precision=jax.lax.Precision.HIGHEST), 0, ax)
    return x


def resize_bicubic(x: jnp.ndarray, size: tuple[int, int], axes: tuple[int, int] = (1, 2)) -> jnp.ndarray:
    """torch bicubic (align_corners=False, A=−0.75, no antialias, no clamp) of ``x`` along ``axes`` to ``size``.
    An axis already of the requested length is left as is (torch's identity for equal sizes)."""
    return _resize(x, size, axes, "bicubic")


def resize_bilinear(x: jnp.ndarray, size: tuple[int, int], axes: tuple[int, int] = (1, 2),
                    antialias: bool = False) -> jnp.ndarray:
    """torch bilinear (align_corners=False), optionally with ``antialias=True``, along ``axes`` to ``size``."""
    return _resize(x, size, axes, "bilinear_aa" if antialias else "bilinear")
