"""The PnP's loops (lax.fori_loop instead of unrolled copies) against the unrolled definitions, written out here."""

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.geometry.pnp_refine import refine_rounds
from monst3r_jax.geometry.pnp_sample import distinct_ranks


def _distinct_ranks_unrolled(key, n, k, shape):
    keys = jax.random.split(key, k)
    out = []
    for i in range(k):
        r = jax.random.randint(keys[i], shape, 0, jnp.maximum(n - i, 1))
        if out:
            prev = jnp.sort(jnp.stack(out, axis=-1), axis=-1)
            for j in range(i):
                r = r + (r >= prev[..., j])
        out.append(r)
    return jnp.minimum(jnp.stack(out, axis=-1), jnp.maximum(n - 1, 0))


def test_distinct_ranks_equal_the_unrolled_draws():
    """Integers: exactly the same draws (the same PRNG calls), distinct and in range."""
    loop = jax.jit(distinct_ranks, static_argnums=(2, 3))
    ref = jax.jit(_distinct_ranks_unrolled, static_argnums=(2, 3))
    for seed, n in [(0, 4), (1, 5), (2, 37), (3, 36864)]:
        a = np.asarray(loop(jax.random.key(seed), jnp.int32(n), 4, (64,)))
        np.testing.assert_array_equal(a, np.asarray(ref(jax.random.key(seed), jnp.int32(n), 4, (64,))))
        assert a.min() >= 0 and a.max() < n
        assert all(len(set(row)) == 4 for row in a)


def test_refine_rounds_loop_equals_the_unrolled_rounds():
    """Toy fit / select with every branch of the keep rule taken: a fit that loses more than half of the
    inliers (rejected), a non-finite one (rejected) and good ones; the loop keeps the same rounds as the
    unrolled definition, to the bit (the same operations on each round)."""
    x = jnp.linspace(-1.0, 1.0, 50)

    def select(R, t, last):
        w = jnp.abs(x - t[0]) < R[0, 0]
        return w, jnp.sum(w, dtype=jnp.int32), None

    def fit(R, t, w, aux):
        t2 = t + jnp.sum(jnp.where(w, x, 0.0)) / 10.0
        R2 = jnp.where(t2[0] > 0.3, R * 0.2, R * 1.1)  # a narrower window: most inliers lost
        ok = jnp.all(jnp.isfinite(t2)) & (t2[0] < 0.8)
        return R2, t2, ok

    def unrolled(R, t, rounds, min_keep):
        w, cnt, _ = select(R, t, False)
        for _ in range(rounds):
            R2, t2, ok = fit(R, t, w, None)
            w2, cnt2, _ = select(R2, t2, False)
            take = ok & (cnt >= 6) & (cnt2 >= min_keep * cnt)
            R, t = jnp.where(take, R2, R), jnp.where(take, t2, t)
            w, cnt = jnp.where(take, w2, w), jnp.where(take, cnt2, cnt)
        return R, t, w, cnt

    for t0 in (0.05, 0.25, 0.6):
        R0, tt = 0.4 * jnp.eye(3), jnp.array([t0, 0.0, 0.0])
        for rounds in (0, 1, 3):
            got = jax.jit(lambda R, t, n=rounds: refine_rounds(R, t, fit, select, n, 0.5))(R0, tt)
            want = jax.jit(lambda R, t, n=rounds: unrolled(R, t, n, 0.5))(R0, tt)
            for a, b in zip(got, want, strict=True):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
