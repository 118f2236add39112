"""Masked medians: the project's one implementation, with torch's and numpy's conventions.

* :func:`masked_median` (any sign, along the last axis, by a sort): ``mode='lower'`` is ``torch.nanmedian``
  (the lower of the two middle values for an even count; the focal estimate and the training losses follow
  the official code, which uses it), ``mode='mean'`` is ``numpy.nanmedian`` (their mean).
* :func:`masked_median_nonneg` (non-negative values, over the whole array, no sort): exact selection by 31
  bisection steps on the float bit patterns, ~5x faster than the sort on XLA:CPU for one (144, 256) map
  (the dynamic-mask thresholds of `align.masks`). Same ``mode`` argument.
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
