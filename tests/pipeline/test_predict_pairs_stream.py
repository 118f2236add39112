"""The network stage in bounded memory: streamed to a file, float16 or via a sink, the same pairs as in memory."""

import os

import numpy as np
import pytest
from conftest import shared_path

from monst3r_jax.align.graph import make_pairs
from monst3r_jax.align.pairs_io import load_pairs
from monst3r_jax.images import Frames
from monst3r_jax.inference import pairwise_inference
from monst3r_jax.io.checkpoint import load_model
from monst3r_jax.pipeline import predict_pairs, predict_pairs_to_file

KEYS = ("pts1", "conf1", "pts2", "conf2")


@pytest.fixture(scope="module")
def setup():
    model, params = load_model(shared_path("fixtures", "model", "tiny_dpt", "checkpoint.pth"))
    rng = np.random.default_rng(0)
    n = 5
    frames = Frames(images=rng.integers(0, 256, (n, 64, 96, 3), dtype=np.uint8), names=[str(i) for i in range(n)],
                    original_sizes=[(96, 64)] * n)
    edges = make_pairs(n, "swinstride-2-noncyclic", symmetrize=True)
    # batch 3: several decoder batches, the last one padded
    return model, params, frames, edges, predict_pairs(frames, model, params, edges, batch_size=3, progress=False)


def test_streamed_file_equals_in_memory(setup, tmp_path):
    model, params, frames, edges, ref = setup
    path = tmp_path / "pairs.npz"
    predict_pairs_to_file(path, frames, model, params, edges, batch_size=3, progress=False, meta='{"g": 1}')
    got = load_pairs(path)
    # the same compiled programs on the same batches: bit-identical
    for k in ("edges", "images") + KEYS:
        assert np.array_equal(getattr(got, k), getattr(ref, k)), k
    assert got.meta == '{"g": 1}' and os.listdir(tmp_path) == ["pairs.npz"]


def test_sink_and_float16(setup):
    model, params, frames, edges, ref = setup
    seen = np.zeros(len(edges), int)

    def sink(rows, out):
        seen[rows] += 1
        assert len(rows) <= 3 and out["pts1"].dtype == np.float32
        for k in KEYS:
            assert np.array_equal(out[k], getattr(ref, k)[rows]), k

    assert pairwise_inference(model, params, frames.normalized(), edges, batch_size=3, progress=False,
                              sink=sink) is None
    assert (seen == 1).all()
    half = pairwise_inference(model, params, frames.normalized(), edges, batch_size=3, progress=False,
                              pts_dtype=np.float16)
    for k in KEYS:  # points rounded once from the float32 outputs, confidences as they are
        want = getattr(ref, k).astype(np.float16 if k.startswith("pts") else np.float32)
        assert half[k].dtype == want.dtype and np.array_equal(half[k], want), k
    with pytest.raises(ValueError, match="pts_dtype: expected float16 or float32"):
        pairwise_inference(model, params, frames.normalized(), edges, pts_dtype=np.int8, progress=False)


def test_interrupted_stream_leaves_nothing(setup, tmp_path, monkeypatch):
    model, params, frames, edges, _ = setup
    import monst3r_jax.align.pairs_writer as pw

    orig, calls = pw.PairsWriter.write, []

    def write(self, rows, **out):  # Ctrl-C during the second batch, after one was written
        calls.append(len(rows))
        if len(calls) == 2:
            raise KeyboardInterrupt
        orig(self, rows, **out)

    monkeypatch.setattr(pw.PairsWriter, "write", write)
    with pytest.raises(KeyboardInterrupt):
        predict_pairs_to_file(tmp_path / "p.npz", frames, model, params, edges, batch_size=3, progress=False)
    assert len(calls) == 2 and os.listdir(tmp_path) == []


def test_nonfinite_outputs_name_the_pairs(setup, tmp_path, monkeypatch):
    """A NaN in frame 4's input makes every pair with frame 4 non-finite (pairs are independent rows): both
    network-stage paths refuse them in one line naming exactly those pairs, and the streamed one leaves no file."""
    from monst3r_jax.health import NonFiniteOutputError

    model, params, frames, edges, _ = setup
    images = frames.normalized()
    images[4, 10, 20, 0] = np.nan
    monkeypatch.setattr(Frames, "normalized", lambda self: images)
    bad = [(int(i), int(j)) for i, j in edges if 4 in (i, j)]
    shown = "; ".join(f"({i}, {j}) pts1/conf1/pts2/conf2" for i, j in bad[:6])
    for run in (lambda: predict_pairs(frames, model, params, edges, batch_size=3, progress=False),
                lambda: predict_pairs_to_file(tmp_path / "pairs.npz", frames, model, params, edges, batch_size=3,
                                              progress=False)):
        with pytest.raises(NonFiniteOutputError) as e:
            run()
        msg = str(e.value)
        assert f"for {len(bad)} of {len(edges)} pairs (i, j)" in msg and "\n" not in msg
        assert all(f"({i}, {j})" in msg for i, j in bad[:6]) and shown.split(";")[0] in msg
    assert os.listdir(tmp_path) == []
