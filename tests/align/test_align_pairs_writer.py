"""Incremental saved-pairs writer: reads back as save_pairs' file; nothing half-written on failure."""

import os

import numpy as np
import pytest

from monst3r_jax.align.graph import make_pairs
from monst3r_jax.align.pairs_io import PairsData, load_pairs, save_pairs
from monst3r_jax.align.pairs_writer import PairsWriter

KEYS = ("pts1", "conf1", "pts2", "conf2")


def _data(rng, n=4, h=4, w=6, meta='{"graph": "complete"}'):
    e = make_pairs(n, "complete")
    k = len(e)
    return PairsData(edges=e, pts1=rng.normal(size=(k, h, w, 3)).astype(np.float32),
                     conf1=(1 + rng.random((k, h, w))).astype(np.float32),
                     pts2=rng.normal(size=(k, h, w, 3)).astype(np.float32),
                     conf2=(1 + rng.random((k, h, w))).astype(np.float32),
                     images=rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8), meta=meta)


def _write_shuffled(writer, d, rng, bs=5):
    order = rng.permutation(d.n_edges)  # any order, any batch sizes (the inference's group/batch order)
    for s in range(0, len(order), bs):
        rows = order[s:s + bs]
        writer.write(rows, **{k: getattr(d, k)[rows] for k in KEYS})


@pytest.mark.parametrize("meta", ['{"graph": "complete"}', ""])
def test_streamed_file_reads_as_save_pairs(tmp_path, meta):
    rng = np.random.default_rng(0)
    d = _data(rng, meta=meta)
    save_pairs(tmp_path / "ref.npz", d)
    with PairsWriter(tmp_path / "s.npz", d.edges, d.images, meta=meta) as w:
        _write_shuffled(w, d, rng)
        assert w.n_written == d.n_edges
    ref, got = load_pairs(tmp_path / "ref.npz"), load_pairs(tmp_path / "s.npz")
    for k in ("edges", "images") + KEYS:
        a, b = getattr(ref, k), getattr(got, k)
        assert a.dtype == b.dtype and np.array_equal(a, b), k
    assert got.meta == ref.meta and got.flow_ij is None and got.dynamic_masks is None
    assert sorted(np.load(tmp_path / "s.npz").files) == sorted(np.load(tmp_path / "ref.npz").files)
    assert sorted(os.listdir(tmp_path)) == ["ref.npz", "s.npz"]  # no scratch left


def test_exception_midway_leaves_nothing(tmp_path):
    rng = np.random.default_rng(1)
    d = _data(rng)
    dest = tmp_path / "p.npz"
    with pytest.raises(RuntimeError, match="interrupted"), PairsWriter(dest, d.edges, d.images) as w:
        w.write([0, 1], **{k: getattr(d, k)[[0, 1]] for k in KEYS})
        raise RuntimeError("interrupted")
    assert os.listdir(tmp_path) == []
    # an existing file stays as it was
    save_pairs(dest, d)
    before = dest.read_bytes()
    with pytest.raises(RuntimeError), PairsWriter(dest, d.edges, d.images) as w:
        w.write([3], **{k: getattr(d, k)[[3]] * 2 for k in KEYS})
        raise RuntimeError("interrupted")
    assert dest.read_bytes() == before and os.listdir(tmp_path) == ["p.npz"]


def test_missing_rows_and_bad_batches_refused(tmp_path):
    rng = np.random.default_rng(2)
    d = _data(rng)
    dest = tmp_path / "p.npz"
    w = PairsWriter(dest, d.edges, d.images)
    batch = {k: getattr(d, k)[:2] for k in KEYS}
    with pytest.raises(ValueError, match="'pts1' batch has shape"):
        w.write([0], **batch)
    with pytest.raises(ValueError, match="'conf2' has values <= 0"):
        w.write([0, 1], **{**batch, "conf2": -batch["conf2"]})
    with pytest.raises(ValueError, match="'pts2' has non-finite"):
        w.write([0, 1], **{**batch, "pts2": batch["pts2"] * np.inf})
    with pytest.raises(ValueError, match=r"rows must be distinct indices in \[0, 12\)"):
        w.write([0, 12], **batch)
    w.write([0, 1], **batch)
    with pytest.raises(ValueError, match="10 of 12 pairs never written"):
        w.close()
    assert os.listdir(tmp_path) == []
    with pytest.raises(ValueError, match="never uses frames"):
        PairsWriter(dest, d.edges[:1], d.images)
    assert os.listdir(tmp_path) == []
