"""Correlation pyramid, windowed lookup, padder and upsampling: analytic checks and the stored fixture tensors."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from flow_cases import check, load_variant, nhwc

from monst3r_jax.flow import corr as C
from monst3r_jax.flow.upsample import bilinear_upsample8, convex_upsample, pad_sintel, sintel_pad, unpad


def _bilinear_zeros(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """float64 grid_sample(align_corners=True, zeros) at pixel coords: the four taps, out-of-map taps are 0."""
    H, W = img.shape
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    out = np.zeros(x.shape)
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (1 - np.abs(x - xi)) * (1 - np.abs(y - yi))
            ok = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
            out += np.where(ok, wgt * img[np.clip(yi, 0, H - 1), np.clip(xi, 0, W - 1)], 0.0)
    return out


def test_lookup_matches_float64_sampler_with_zero_padding_and_x_slow_order():
    rng = np.random.default_rng(0)
    B, h, w, r = 2, 5, 7, 2
    corr = rng.standard_normal((B, h * w, h, w))
    coords = np.stack([rng.uniform(-4, w + 3, (B, h, w)), rng.uniform(-4, h + 3, (B, h, w))], -1)
    got = np.asarray(C.lookup([jnp.asarray(corr, jnp.float32)], jnp.asarray(coords, jnp.float32), r))
    assert got.shape == (B, h, w, (2 * r + 1) ** 2)
    d = np.arange(-r, r + 1)
    for bi in range(B):
        for p in range(h * w):
            x, y = coords[bi, p // w, p % w]
            xs, ys = np.meshgrid(x + d, y + d, indexing="ij")  # [a, b]: x-offset a slow, y-offset b fast
            want = _bilinear_zeros(corr[bi, p], xs, ys).reshape(-1)
            np.testing.assert_allclose(got[bi, p // w, p % w], want, rtol=0, atol=2e-5)


def test_lookup_window_order_on_a_delta_map():
    # one target pixel (y=3, x=1) set to 1: channel a*(2r+1)+b is 1 exactly where x + d_a = 1 and y + d_b = 3
    h, w, r = 6, 6, 2
    corr = np.zeros((1, h * w, h, w), np.float32)
    corr[0, :, 3, 1] = 1.0
    coords = C.coords_grid(h, w)[None]
    out = np.asarray(C.lookup([jnp.asarray(corr)], coords, r)).reshape(h, w, 2 * r + 1, 2 * r + 1)
    y, x = 2, 2
    a, b = 1 - x + r, 3 - y + r
    assert out[y, x, a, b] == 1.0 and out[y, x].sum() == 1.0


def test_avg_pool_floor_on_odd_sizes():
    x = np.arange(2 * 5 * 7, dtype=np.float32).reshape(1, 2, 5, 7)
    got = np.asarray(C.avg_pool2(jnp.asarray(x), (2, 3)))
    want = x[..., :4, :6].reshape(1, 2, 2, 2, 3, 2).mean(axis=(3, 5))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


@pytest.mark.parametrize("hw, pad", [((123, 121), (3, 4, 2, 3)), ((135, 249), (3, 4, 0, 1)),
                                     ((131, 203), (2, 3, 2, 3)), ((128, 192), (0, 0, 0, 0))])
def test_sintel_pad_amounts_and_round_trip(hw, pad):
    assert sintel_pad(*hw) == pad
    x = jnp.asarray(np.random.default_rng(1).standard_normal((1, *hw, 3)), jnp.float32)
    p = pad_sintel(x, pad)
    assert p.shape[1] % 8 == 0 and p.shape[2] % 8 == 0
    np.testing.assert_array_equal(np.asarray(unpad(p, pad)), np.asarray(x))
    if pad[0]:  # replicate: the padded columns repeat the first one
        np.testing.assert_array_equal(np.asarray(p[:, pad[2]:pad[2] + hw[0], 0]), np.asarray(x[:, :, 0]))


def test_bilinear_upsample8_align_corners():
    f = np.random.default_rng(2).standard_normal((1, 3, 4, 2)).astype(np.float32)
    got = np.asarray(bilinear_upsample8(jnp.asarray(f)))
    ys, xs = np.meshgrid(np.arange(24) * 2 / 23, np.arange(32) * 3 / 31, indexing="ij")
    for c in range(2):
        np.testing.assert_allclose(got[0, :, :, c], 8 * _bilinear_zeros(f[0, :, :, c].astype(np.float64), xs, ys),
                                   rtol=0, atol=1e-5)


# ------------------------------------------------------------------ stored official tensors
@pytest.mark.parametrize("variant, case", [("sea_raft_tiny", "b1_128x128_it1"), ("raft_v1", "b1_128x128_it1")])
def test_pyramid_from_stored_fmaps(variant, case):
    io, _ = load_variant(variant)
    f1, f2 = (jnp.asarray(nhwc(io[f"{case}__fmap{i}"])) for i in (1, 2))
    build = C.corr_pyramid_halved if variant == "sea_raft_tiny" else C.corr_pyramid_pooled
    for k, level in enumerate(build(f1, f2, 4)):
        check(f"corr_pyr_{k}", level, io[f"{case}__corr_pyr_{k}"])


@pytest.mark.parametrize("variant, case, radius", [("sea_raft_tiny", "b1_128x128_it1", 3),
                                                   ("sea_raft_tiny", "b1_123x121_it4", 3),
                                                   ("raft_v1", "b1_128x128_it1", 4)])
def test_lookup_at_stored_coords(variant, case, radius):
    """Pyramid from the stored fmaps, lookup at the stored coords (RAFT v1: the grid, zero initial flow)."""
    io, _ = load_variant(variant)
    f = lambda n: io[f"{case}__{n}"]  # noqa: E731
    build = C.corr_pyramid_halved if variant == "sea_raft_tiny" else C.corr_pyramid_pooled
    pyr = build(jnp.asarray(nhwc(f("fmap1"))), jnp.asarray(nhwc(f("fmap2"))), 4)
    h, w = f("fmap1").shape[2:]
    grid = C.coords_grid(h, w)[None]
    coords = jnp.asarray(nhwc(f("coords2_it1"))) if variant == "sea_raft_tiny" else grid
    check("corr_lookup_it1", C.lookup(pyr, coords, radius), f("corr_lookup_it1"))
    if f"{case}__corr_lookup_last" in io:  # one lookup at the last iteration's coords: single-pass bound too
        last = grid + nhwc(f("flow8_all")[-2])
        check("corr_lookup_last", C.lookup(pyr, last, radius), f("corr_lookup_last"), single_pass=True)


@pytest.mark.parametrize("variant, case, flow8, target", [("sea_raft_tiny", "b1_128x128_it1", "flow8_all",
                                                           "flow_final"),
                                                          ("raft_v1", "b1_128x128_it1", "flow_low", "flow_up")])
def test_convex_upsampling_with_stored_mask(variant, case, flow8, target):
    io, _ = load_variant(variant)
    f = lambda n: io[f"{case}__{n}"]  # noqa: E731
    low = f(flow8)[-1] if flow8 == "flow8_all" else f(flow8)
    up = convex_upsample(jnp.asarray(nhwc(low)), jnp.asarray(nhwc(f("up_mask_last"))))
    check(target, up, f(target), single_pass=True)  # one upsampling of stored inputs
