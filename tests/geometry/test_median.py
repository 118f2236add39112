"""geometry.median: both medians against numpy (float64) with numpy's and torch's conventions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from monst3r_jax.geometry.median import masked_median, masked_median_nonneg, otsu_log


def _lower(v):  # torch.nanmedian: the lower middle value
    v = np.sort(v)
    return v[(len(v) - 1) // 2]


def test_masked_median_nonneg_equals_numpy_nanmedian():
    rng = np.random.default_rng(3)
    f = jax.jit(masked_median_nonneg, static_argnames="mode")
    for n_valid in (0, 1, 2, 7, 64, 5000):  # empty, odd and even counts
        x = (rng.exponential(size=(72, 96)) ** 3).astype(np.float32)
        x[0, :4] = [0.0, np.inf, np.nan, 1e-30]  # zero, inf, NaN (ignored like nanmedian), a denormal-range value
        valid = np.zeros(x.size, bool)
        valid[rng.choice(x.size, n_valid, replace=False)] = True
        valid = valid.reshape(x.shape)
        valid[0, :4] = n_valid > 0
        sel = x[valid & ~np.isnan(x)].astype(np.float64)
        for mode, ref in (("mean", np.median(sel) if sel.size else np.nan),
                          ("lower", _lower(sel) if sel.size else np.nan)):
            out = float(f(jnp.asarray(x), jnp.asarray(valid), mode=mode))
            if np.isnan(ref):
                assert np.isnan(out)
            else:  # exact selection; the even-count mean is one float32 rounding
                np.testing.assert_allclose(out, ref, rtol=1e-7, atol=0, err_msg=f"{mode} n={n_valid}")


def test_masked_median_signed_rows_and_empty_value():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(6, 41)).astype(np.float32)
    mask = rng.random((6, 41)) < 0.5
    mask[0] = False  # an empty row
    mask[1] = False
    mask[1, :4] = True  # an even count
    for mode in ("lower", "mean"):
        out = np.asarray(masked_median(x, mask, mode=mode, empty=-7.0))
        for r in range(6):
            v = x[r, mask[r]].astype(np.float64)
            ref = -7.0 if v.size == 0 else (_lower(v) if mode == "lower" else np.median(v))
            np.testing.assert_allclose(out[r], ref, rtol=1e-7, atol=0, err_msg=f"{mode} row {r}")
    assert np.isnan(np.asarray(masked_median(x, np.zeros_like(mask)))).all()  # default empty value: NaN
    with pytest.raises(ValueError, match="mode"):
        masked_median(x, mask, mode="upper")


def test_masked_quantile_nonneg_is_the_lower_order_statistic():
    from monst3r_jax.geometry.median import masked_quantile_nonneg

    rng = np.random.default_rng(0)
    x = rng.exponential(size=(37, 41)).astype(np.float32)
    m = rng.random((37, 41)) < 0.6
    v = np.sort(x[m])
    for q in (0.0, 0.1, 0.25, 0.5, 1.0):  # exact: a selection, no arithmetic on the values
        assert float(masked_quantile_nonneg(x, m, q)) == v[int(np.floor(q * (len(v) - 1)))], q
    assert np.isnan(float(masked_quantile_nonneg(x, np.zeros_like(m), 0.25)))


def test_otsu_separability_of_one_and_two_modes():
    """One log-normal mode: eta = 2 / pi (a Gaussian split at its mean) up to sampling (12288 samples, ~0.005)
    and the 1/5-octave binning (bin variance / total ~ 0.2 %), below the 0.7 gate; two modes 4 octaves apart
    with sigma 0.5 octave: eta = 4 / (4 + 0.25) ~ 0.94 whatever the shares, and the split is in the valley."""
    rng = np.random.default_rng(0)
    one = 2.0 ** rng.normal(0.0, 1.0, (96, 128))  # median 1 px, one octave spread
    _, eta = otsu_log(one, np.ones_like(one, bool), 0.5)
    assert abs(float(eta) - 2 / np.pi) < 0.02
    two = 2.0 ** np.where(rng.random((96, 128)) < 0.8, 3.0, -1.0) * 2.0 ** rng.normal(0.0, 0.5, (96, 128))
    thr, eta = otsu_log(two, np.ones_like(two, bool), 0.5)
    assert float(eta) > 0.9 and 1.0 < float(thr) < 4.0
