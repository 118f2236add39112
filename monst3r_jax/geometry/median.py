"""Masked medians: the project's one implementation, with torch's and numpy's conventions.

* :func:`masked_median` (any sign, along the last axis, by a sort): ``mode='lower'`` is ``torch.nanmedian``
  (the lower of the two middle values for an even count; the focal estimate and the training losses follow
  the official code, which uses it), ``mode='mean'`` is ``numpy.nanmedian`` (their mean).
* :func:`masked_median_nonneg` (non-negative values, over the whole array, no sort): exact selection by 31
  bisection steps on the float bit patterns, ~5x faster than the sort on XLA:CPU for one (144, 256) map
  (the dynamic-mask thresholds of `align.masks`). Same ``mode`` argument.
* :func:`otsu_log` (non-negative values, over the whole array): Otsu's two-class split of log2 x on a fixed
  histogram, with its separability (the two-mode test of `align.masks`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["masked_median", "masked_median_nonneg", "masked_quantile_nonneg"]

_MODES = ("lower", "mean")


def _check_mode(mode: str) -> None:
    if mode not in _MODES:
        raise ValueError(f"median mode must be one of {_MODES}, got {mode!r}")


def masked_median(x, mask, mode: str = "lower", empty: float = float("nan")):
    """Median of ``x[..., mask]`` along the last axis. x, mask: (..., N) -> (...); ``empty`` where no value is
    masked in. NaNs in x count only if masked in (mask them out for nanmedian semantics)."""
    _check_mode(mode)
    x = jnp.asarray(x)
    mask = jnp.asarray(mask, bool)
    n = jnp.sum(mask, -1)
    srt = jnp.sort(jnp.where(mask, x, jnp.inf), axis=-1)  # masked-out values sort last

    def kth(k):
        return jnp.take_along_axis(srt, jnp.maximum(k, 0)[..., None], -1)[..., 0]

    lo = kth((n - 1) // 2)
    med = lo if mode == "lower" else 0.5 * (lo + kth(n // 2))
    return jnp.where(n > 0, med, jnp.asarray(empty, srt.dtype))


def _kth_nonneg(bits, k):
    """k-th smallest (0-based) of the int32 bit patterns ``bits`` of non-negative floats (NaN bits never count).

    Non-negative IEEE floats order like their bit patterns, so 31 halvings of [0, bits(inf)] on the count
    ``#(bits <= t)`` land exactly on the k-th value: 31 vectorised passes instead of a sort."""
    def body(_, c):
        lo, hi = c
        mid = lo + (hi - lo) // 2
        ok = jnp.sum(bits <= mid) >= k + 1
        return jnp.where(ok, lo, mid + 1), jnp.where(ok, mid, hi)

    lo, _ = jax.lax.fori_loop(0, 31, body, (jnp.int32(0), jnp.int32(0x7F800000)))
    return jax.lax.bitcast_convert_type(lo, jnp.float32)


def masked_median_nonneg(x, valid, mode: str = "mean"):
    """``nanmedian(where(valid, x, nan))`` over all of x, for non-negative float32 x (NaN when nothing is
    valid; NaNs in x are ignored); exact. ``mode='mean'`` (default, numpy) or ``'lower'`` (torch)."""
    _check_mode(mode)
    x = jnp.asarray(x).astype(jnp.float32)
    valid = jnp.asarray(valid, bool) & ~jnp.isnan(x)
    bits = jax.lax.bitcast_convert_type(jnp.where(valid, jnp.abs(x), jnp.nan), jnp.int32)
    n = jnp.sum(valid)
    lo = _kth_nonneg(bits, (n - 1) // 2)
    m = lo if mode == "lower" else 0.5 * (lo + _kth_nonneg(bits, n // 2))
    return jnp.where(n > 0, m, jnp.nan)


def masked_quantile_nonneg(x, valid, q: float):
    """The ``floor(q (n - 1))``-th smallest of the n valid values of non-negative float32 x (the lower order
    statistic of quantile q; NaN when nothing is valid); exact, by the same bisection as the median."""
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {q}")
    x = jnp.asarray(x).astype(jnp.float32)
    valid = jnp.asarray(valid, bool) & ~jnp.isnan(x)
    bits = jax.lax.bitcast_convert_type(jnp.where(valid, jnp.abs(x), jnp.nan), jnp.int32)
    n = jnp.sum(valid)
    k = jnp.floor(q * (n - 1).astype(jnp.float32)).astype(jnp.int32)
    return jnp.where(n > 0, _kth_nonneg(bits, jnp.maximum(k, 0)), jnp.nan)


# log2 histogram of a map's residuals for the two-mode test: 5 bins per octave from floor / 32 to floor x 128
_OTSU_BINS_PER_OCTAVE = 5
_OTSU_OCTAVES = (-5, 7)


def otsu_log(e, valid, floor):
    """Two-class split (Otsu) of log2 e over the valid pixels, on a fixed log histogram relative to ``floor``.

    e, valid (H, W); returns (threshold, eta): the class boundary (same unit as e) and Otsu's separability
    eta = between-class / total variance of log e, in [0, 1]. One Gaussian mode gives at most 2 / pi = 0.64."""
    lo, hi = _OTSU_OCTAVES
    nb = (hi - lo) * _OTSU_BINS_PER_OCTAVE
    t = (jnp.log2(jnp.maximum(e, 1e-30) / floor) - lo) * _OTSU_BINS_PER_OCTAVE
    idx = jnp.clip(jnp.floor(t), 0, nb - 1).astype(jnp.int32)
    hist = jax.ops.segment_sum(valid.astype(jnp.float32).ravel(), idx.ravel(), nb)
    p = hist / jnp.maximum(jnp.sum(hist), 1.0)
    c = jnp.arange(nb, dtype=jnp.float32) + 0.5
    w = jnp.cumsum(p)
    mu = jnp.cumsum(p * c)
    mu_t = mu[-1]
    var_t = jnp.sum(p * c * c) - mu_t * mu_t
    var_b = jnp.where((w > 0) & (w < 1), (mu_t * w - mu) ** 2 / jnp.maximum(w * (1 - w), 1e-12), 0.0)
    k = jnp.argmax(var_b)
    thr = floor * 2.0 ** ((k + 1).astype(jnp.float32) / _OTSU_BINS_PER_OCTAVE + lo)
    return thr, var_b[k] / jnp.maximum(var_t, 1e-12)
