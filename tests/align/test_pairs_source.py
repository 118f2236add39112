"""Pairs sources (align/pairs_source.py): a file's window equals `window.sub_pairs` of the loaded pairs,
aligned buffers, clear errors on files it cannot stream; PairsWriter's dynamic masks."""

from __future__ import annotations

import numpy as np
import pytest

from monst3r_jax.align.graph import make_pairs
from monst3r_jax.align.pairs_io import PairsData, load_pairs, save_pairs
from monst3r_jax.align.pairs_source import FilePairs, InMemoryPairs
from monst3r_jax.align.pairs_writer import PairsWriter
from monst3r_jax.align.window import sub_pairs

KEYS = ("edges", "pts1", "conf1", "pts2", "conf2", "images", "flow_ij", "flow_ji", "dynamic_masks")


def _pairs(n=9, hw=(4, 5), seed=0) -> PairsData:
    rng = np.random.default_rng(seed)
    e = make_pairs(n, "swinstride-2-noncyclic")
    ne, (h, w) = len(e), hw
    return PairsData(edges=e, pts1=rng.normal(size=(ne, h, w, 3)).astype(np.float32),
                     conf1=1 + rng.random((ne, h, w), np.float32),
                     pts2=rng.normal(size=(ne, h, w, 3)).astype(np.float32),
                     conf2=1 + rng.random((ne, h, w), np.float32),
                     images=rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8),
                     flow_ij=rng.normal(size=(ne, 2, h, w)).astype(np.float16),
                     flow_ji=rng.normal(size=(ne, 2, h, w)).astype(np.float16),
                     dynamic_masks=rng.random((n, h, w)) > 0.7, meta='{"a": 1}')


def test_file_window_equals_sub_pairs(tmp_path):
    p = _pairs()
    save_pairs(tmp_path / "p.npz", p)
    with FilePairs(tmp_path / "p.npz") as src:
        assert (src.n_frames, src.hw, src.n_edges, src.meta) == (9, (4, 5), p.n_edges, p.meta)
        for s, e in ((0, 5), (3, 9), (2, 6)):
            ref, ids = sub_pairs(p, s, e)
            for source in (src, InMemoryPairs(p)):
                got, gids = source.window(s, e)
                np.testing.assert_array_equal(gids, ids)
                for k in KEYS:
                    np.testing.assert_array_equal(getattr(got, k), getattr(ref, k), err_msg=k)
                    assert getattr(got, k).dtype == getattr(ref, k).dtype, k
            got, _ = src.window(s, e)
            assert got.pts1.ctypes.data % 64 == 0  # XLA:CPU shares it without a copy
        assert src.reads["pts1"] == 2 * sum(len(sub_pairs(p, s, e)[1]) for s, e in ((0, 5), (3, 9), (2, 6)))
        with pytest.raises(ValueError, match="outside the 9 frames"):
            src.window(5, 12)


def test_file_pairs_refuses_what_it_cannot_stream(tmp_path):
    p = _pairs()
    with pytest.raises(FileNotFoundError, match="not found"):
        FilePairs(tmp_path / "missing.npz")
    np.savez_compressed(tmp_path / "c.npz", **{k: getattr(p, k) for k in KEYS})
    with pytest.raises(ValueError, match="compressed"):
        FilePairs(tmp_path / "c.npz")
    np.savez(tmp_path / "m.npz", edges=p.edges, pts1=p.pts1)
    with pytest.raises(ValueError, match="missing key"):
        FilePairs(tmp_path / "m.npz")
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="x.npz"):
        FilePairs(tmp_path / "x.npz")
    bad = {k: getattr(p, k) for k in KEYS}
    bad["conf1"] = np.zeros_like(p.conf1)  # confidences must be > 0: caught in the window that reads them
    np.savez(tmp_path / "b.npz", **bad)
    with FilePairs(tmp_path / "b.npz") as src, pytest.raises(ValueError, match=r"b.npz window \[0, 4\).*conf1"):
        src.window(0, 4)


def test_pairs_writer_stores_dynamic_masks(tmp_path):
    p = _pairs()
    with PairsWriter(tmp_path / "w.npz", p.edges, p.images, meta=p.meta, dynamic_masks=p.dynamic_masks) as wr:
        wr.write(np.arange(p.n_edges), pts1=p.pts1, conf1=p.conf1, pts2=p.pts2, conf2=p.conf2)
    np.testing.assert_array_equal(load_pairs(tmp_path / "w.npz").dynamic_masks, p.dynamic_masks)
    with pytest.raises(ValueError, match="'dynamic_masks' has shape"):
        PairsWriter(tmp_path / "v.npz", p.edges, p.images, dynamic_masks=p.dynamic_masks[:3])
