"""Sampling among the True entries of a mask for PnP-RANSAC: a bit-packed running count (`mask_index`), the
k-th True entry (`select_ranked`), uniform draws (`sample_masked`) and distinct ranks (`distinct_ranks`).

All fixed-shape, so they jit and vmap; with too few True entries the indices are in range but meaningless
(callers gate on the count).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["MaskIndex", "distinct_ranks", "mask_index", "sample_masked", "select_ranked"]


class MaskIndex(NamedTuple):
    """Two-level running count of a (P,) bool mask, for finding its k-th True entry (:func:`select_ranked`).

    A full (P,) cumsum is the slowest op of PnP on XLA:CPU (a reduce-window: ~0.14 ms for 37k pixels);
    32-pixel words packed as bits + a cumsum over the words + a 5-step popcount search per query are exact
    and ~10x cheaper for the ~1k queries PnP makes.
    """

    words: jax.Array  # (nw,) uint32, bit i of word w = mask[32 w + i] (padded with False)
    cum: jax.Array  # (nw,) int32 inclusive running count of True entries per word
    size: int  # P

    @property
    def count(self):
        return self.cum[-1]


def mask_index(mask) -> MaskIndex:
    P = mask.shape[0]
    nw = -(-P // 32)
    bits = jnp.pad(mask, (0, nw * 32 - P)).reshape(nw, 32).astype(jnp.uint32)
    words = jnp.sum(bits << jnp.arange(32, dtype=jnp.uint32), axis=1, dtype=jnp.uint32)  # distinct bits: sum = or
    return MaskIndex(words, jnp.cumsum(jax.lax.population_count(words).astype(jnp.int32)), P)


def select_ranked(index: MaskIndex, ranks):
    """Position of the (rank + 1)-th True entry of the mask for each of ``ranks`` (any shape, int32, 0-based).

    Same result as ``searchsorted(cumsum(mask), ranks + 1)``; ranks >= the count give an in-range garbage
    index (callers gate on the count)."""
    nw = index.cum.shape[0]
    # unrolled binary search: the default "scan" method is an XLA while loop (per-iteration dispatch on CPU)
    wi = jnp.searchsorted(index.cum, ranks + 1, side="left", method="scan_unrolled")
    wi = jnp.clip(wi, 0, nw - 1)
    k = ranks - jnp.where(wi > 0, index.cum[wi - 1], 0)  # rank within the word
    word = index.words[wi]
    pos = jnp.zeros_like(wi)
    for width in (16, 8, 4, 2, 1):  # binary search for the bit: skip the low half when it holds <= k bits
        low = jax.lax.population_count((word >> pos.astype(jnp.uint32)) & jnp.uint32((1 << width) - 1))
        low = low.astype(jnp.int32)
        skip = k >= low
        k = jnp.where(skip, k - low, k)
        pos = jnp.where(skip, pos + width, pos)
    return jnp.clip(wi * 32 + pos, 0, index.size - 1).astype(jnp.int32)


def sample_masked(key, weights_mask, shape, index: MaskIndex | None = None):
    """Indices drawn uniformly (with replacement) among the True entries of ``weights_mask`` (P,).

    Inverse-CDF sampling on the running count (pass ``index`` = :func:`mask_index` of the mask to reuse
    it), so the shape is static and it vmaps. With no True entry the indices are in range but meaningless
    (callers gate on the count).
    """
    index = mask_index(weights_mask) if index is None else index
    r = jax.random.randint(key, shape, 0, jnp.maximum(index.count, 1))
    return select_ranked(index, r)


def distinct_ranks(key, n, k: int, shape):
    """(shape + (k,)) int32 distinct ranks in [0, n) (requires n >= k; garbage but in range otherwise)."""
    keys = jax.random.split(key, k)
    out = []
    for i in range(k):
        r = jax.random.randint(keys[i], shape, 0, jnp.maximum(n - i, 1))
        # shift past the already chosen ranks in increasing order -> uniform over the remaining ranks
        if out:
            prev = jnp.sort(jnp.stack(out, axis=-1), axis=-1)
            for j in range(i):
                r = r + (r >= prev[..., j])
        out.append(r)
    return jnp.minimum(jnp.stack(out, axis=-1), jnp.maximum(n - 1, 0))
