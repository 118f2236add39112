"""SEA-RAFT (MonST3R RAFT2) against the official fixtures: every case, final flow and intermediates."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import shared_path
from flow_cases import INPUT_KEYS, check, load_variant, nhwc, run

CASES = ["b1_128x128_it1", "b2_128x192_it20", "b1_123x121_it4", "b1_135x249_it20", "b1_128x256_large_it20",
         "b1_144x256_it20"]
# our names for the fixture keys (the rest match one to one)
_OURS = {}


@pytest.fixture(scope="module")
def fixture():
    return load_variant("sea_raft_tiny")


@pytest.fixture(scope="module")
def sea():
    from monst3r_jax.flow import load_flow_model

    return load_flow_model(shared_path("fixtures", "flow", "sea_raft_tiny", "checkpoint.pth"))


def test_case_list_is_complete(fixture):
    assert sorted(fixture[1]) == sorted(CASES)


@pytest.mark.parametrize("case", CASES)
def test_case(sea, fixture, case):
    io, meta = fixture
    model, variables = sea
    keys = [k.split("__", 1)[1] for k in io.files if k.startswith(case + "__")]
    g = lambda n: io[f"{case}__{n}"]  # noqa: E731
    # one compile per case: the intermediates program where the fixture stores them, the plain call otherwise
    light = meta[case]["intermediates_level"] == "light"
    out = run(model, variables, nhwc(g("image1")), nhwc(g("image2")), int(g("iters")), not light)
    if light:
        assert out.shape == nhwc(g("flow_final")).shape and out.dtype == np.float32
        check("flow_final", out, g("flow_final"))
        return
    checked = [k for k in keys if k not in INPUT_KEYS]
    for k in checked:
        check(k, out[_OURS.get(k, k)], g(k))
    assert "flow_final" in checked and len(checked) >= 7


def test_bfloat16_compute(fixture):
    """bf16 compute: params stay float32, output float32 and close to the fixture (bf16 has 8 bits of mantissa:
    measured max|d| = 2.1e-2 (1 iteration) and 1.8e-2 (4 iterations) of max|flow|; bound 5e-2)."""
    from monst3r_jax.flow import load_flow_model

    io, _ = fixture
    ck = shared_path("fixtures", "flow", "sea_raft_tiny", "checkpoint.pth")
    model, variables = load_flow_model(ck, dtype="bfloat16")
    assert model.config.dtype == "bfloat16"
    assert all(x.dtype == np.float32 for x in jax.tree.leaves(variables))
    case = "b1_128x128_it1"
    out = run(model, variables, nhwc(io[f"{case}__image1"]), nhwc(io[f"{case}__image2"]), 1, False)
    ref = nhwc(io[f"{case}__flow_final"])
    assert out.dtype == np.float32 and np.isfinite(out).all()
    rel = np.abs(out - ref).max() / np.abs(ref).max()
    assert rel < 5e-2, rel
