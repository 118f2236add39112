"""RAFT v1 (real size) against the official fixtures: every case, final flow and intermediates."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path
from flow_cases import INPUT_KEYS, check, load_variant, nhwc, run

CASES = ["b1_128x128_it1", "b2_128x192_it20", "b1_136x200_it4", "b1_128x256_large_it20",
         "b1_131x203_callerpad_it12"]


@pytest.fixture(scope="module")
def fixture():
    return load_variant("raft_v1")


@pytest.fixture(scope="module")
def raft():
    from monst3r_jax.flow import load_flow_model

    return load_flow_model(shared_path("fixtures", "flow", "raft_v1", "checkpoint.pth"))


def test_case_list_is_complete(fixture):
    assert sorted(fixture[1]) == sorted(CASES)


@pytest.mark.parametrize("case", CASES)
def test_case(raft, fixture, case):
    io, meta = fixture
    model, variables = raft
    keys = [k.split("__", 1)[1] for k in io.files if k.startswith(case + "__")]
    g = lambda n: io[f"{case}__{n}"]  # noqa: E731
    caller_pad = meta[case]["caller_padded"]
    light = meta[case]["intermediates_level"] == "light" and not caller_pad
    # the caller-padded case is fed UNPADDED: the model pads exactly as the caller did (pad_image1/2 and the
    # padded-size flow_up are compared) and crops back
    out = run(model, variables, nhwc(g("image1")), nhwc(g("image2")), int(g("iters")), not light)
    if light:
        check("flow_up", out, g("flow_up"))
        return
    for k in keys:
        if k not in INPUT_KEYS:
            check(k, out[k], g(k))
    l, r, t, b = meta[case]["caller_pad_lrtb"]
    H, W = g("image1").shape[2:]
    np.testing.assert_array_equal(out["flow_final"], out["flow_up"][:, t:t + H, l:l + W])
    assert out["flow_final"].shape == (g("image1").shape[0], H, W, 2)


def test_small_variant_any_size_bilinear_upsampling():
    """RAFT v1 small (no fixture: MonST3R never builds it): random weights, an odd size, 2 iterations."""
    import jax.numpy as jnp

    from monst3r_jax.flow import flow_variant, init_flow_model
    from monst3r_jax.flow.upsample import bilinear_upsample8, sintel_pad, unpad

    model, variables = init_flow_model(flow_variant("raft_v1_small"), seed=0)
    rng = np.random.default_rng(0)
    im1 = rng.uniform(0, 255, (1, 130, 141, 3)).astype(np.float32)
    out = run(model, variables, im1, np.roll(im1, (2, -3), axis=(1, 2)), 2, True)
    assert out["flow_final"].shape == (1, 130, 141, 2) and np.isfinite(out["flow_final"]).all()
    assert out["flow_up"].shape == (1, 136, 144, 2) and "up_mask_last" not in out
    np.testing.assert_allclose(out["flow_up"], np.asarray(bilinear_upsample8(jnp.asarray(out["flow_low"]))),
                               rtol=0, atol=1e-5 * max(1.0, np.abs(out["flow_up"]).max()))
    np.testing.assert_array_equal(out["flow_final"], np.asarray(unpad(out["flow_up"], sintel_pad(130, 141))))
