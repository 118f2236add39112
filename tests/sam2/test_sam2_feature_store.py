"""FeatureStore: the disk policy round-trips every frame bit for bit, in any order, and removes its files
on close and after an exception; "auto" spills only above SPILL_BYTES; a bad policy is a one-line error."""

import numpy as np
import pytest


def _feats(rng, dtype=np.float32):
    return {"pix_feat": rng.standard_normal((1, 4, 4, 8)).astype(dtype), "pos": np.arange(128.0).reshape(4, 4, 8),
            "high_res": (rng.standard_normal((1, 16, 16, 1)).astype(dtype),
                         rng.standard_normal((1, 8, 8, 2)).astype(dtype))}


@pytest.mark.parametrize("policy", ["memory", "disk"])
def test_round_trip_any_order(tmp_path, policy):
    from monst3r_jax.sam2.feature_store import FeatureStore

    rng = np.random.default_rng(0)
    frames = [_feats(rng) for _ in range(5)]
    with FeatureStore(5, policy, tmp_path) as store:
        for t, f in enumerate(frames):
            store.put(t, f)
        assert store.spilled == (policy == "disk")
        assert len(list(tmp_path.iterdir())) == (policy == "disk")
        for t in (3, 0, 4, 1, 2):
            got = store.get(t)
            np.testing.assert_array_equal(got["pix_feat"], frames[t]["pix_feat"])
            for a, b in zip(got["high_res"], frames[t]["high_res"], strict=True):
                np.testing.assert_array_equal(a, b)
                assert a.dtype == b.dtype
            np.testing.assert_array_equal(got["pos"], frames[0]["pos"])
    assert list(tmp_path.iterdir()) == []


def test_files_removed_after_an_exception(tmp_path):
    from monst3r_jax.sam2.feature_store import FeatureStore

    with pytest.raises(RuntimeError, match="boom"), FeatureStore(2, "disk", tmp_path) as store:
        store.put(0, _feats(np.random.default_rng(1)))
        assert len(list(tmp_path.iterdir())) == 1
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_auto_spills_only_large_clips(tmp_path, monkeypatch):
    from monst3r_jax.sam2 import feature_store

    record = 4 * (128 + 256 + 128)  # bytes of pix_feat + s0 + s1 of one frame
    monkeypatch.setattr(feature_store, "SPILL_BYTES", 10 * record)
    for n, spilled in ((10, False), (11, True)):
        with feature_store.FeatureStore(n, "auto", tmp_path) as store:
            store.put(0, _feats(np.random.default_rng(2)))
            assert store.spilled == spilled


def test_bad_policy_is_refused():
    from monst3r_jax.sam2.feature_store import FeatureStore

    with pytest.raises(ValueError, match="feature_store must be one of"):
        FeatureStore(3, "ram")
