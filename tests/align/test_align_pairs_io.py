"""Saved-pairs file: export_pairs.py compatibility, round trip, atomic write, one-line validation errors."""

import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import shared_path

from monst3r_jax.align.graph import make_pairs
from monst3r_jax.align.pairs_io import PairsData, load_pairs, save_pairs


def _small(rng, n=3, h=4, w=5, flow=True):
    e = make_pairs(n, "complete")
    k = len(e)
    return PairsData(
        edges=e, pts1=rng.normal(size=(k, h, w, 3)).astype(np.float32),
        conf1=(1 + rng.random((k, h, w))).astype(np.float32),
        pts2=rng.normal(size=(k, h, w, 3)).astype(np.float32),
        conf2=(1 + rng.random((k, h, w))).astype(np.float32),
        images=rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8),
        flow_ij=rng.normal(size=(k, 2, h, w)).astype(np.float32) if flow else None,
        flow_ji=rng.normal(size=(k, 2, h, w)).astype(np.float32) if flow else None,
        dynamic_masks=rng.random((n, h, w)) > 0.5, meta='{"graph": "complete"}')


def test_reads_what_export_pairs_writes(tmp_path):
    tool = shared_path("bench", "tools", "export_pairs.py")
    scene = shared_path("bench", "scenes", "room_orbit")
    out = tmp_path / "ro4.npz"
    # the tool itself checks the decoded predictions against the md5s stored with the scene
    subprocess.run([sys.executable, str(tool), str(scene), str(out), "--frames", "4", "--flow"], check=True,
                   capture_output=True)
    d = load_pairs(out)
    want = [e for e in np.load(scene / "pred.npz")["edges"].tolist() if max(e) < 4]
    assert d.edges.tolist() == want and d.n_frames == 4 and d.hw == (144, 256)
    assert d.flow_ij.shape == (len(want), 2, 144, 256) and d.dynamic_masks is None
    assert d.conf1.min() > 1.0 and d.pts1.dtype == np.float32
    # flows were stored float16-exact
    np.testing.assert_array_equal(d.flow_ij, d.flow_ij.astype(np.float16).astype(np.float32))


def test_round_trip_and_atomic(tmp_path):
    d = _small(np.random.default_rng(0))
    p = tmp_path / "x.npz"
    save_pairs(p, d)
    assert os.listdir(tmp_path) == ["x.npz"]  # no temporary file left behind
    r = load_pairs(p)
    for k in ("edges", "pts1", "conf1", "pts2", "conf2", "images", "flow_ij", "flow_ji", "dynamic_masks"):
        np.testing.assert_array_equal(getattr(r, k), getattr(d, k), err_msg=k)
    assert r.meta == d.meta
    save_pairs(p, _small(np.random.default_rng(1), flow=False))  # overwrite in place
    r2 = load_pairs(p)
    assert r2.flow_ij is None and not np.array_equal(r2.pts1, r.pts1)


@pytest.mark.parametrize("mutate, pattern", [
    (lambda d: d.pop("conf2"), r"missing key\(s\) \['conf2'\]"),
    (lambda d: d.update(pts1=d["pts1"][:, :3]), r"'pts1' has shape \(6, 3, 5, 3\), expected \(6, 4, 5, 3\)"),
    (lambda d: d.update(edges=d["edges"] + 1), r"'edges' has frame indices in \[1, 3\], outside 0..2"),
    (lambda d: d.update(conf1=d["conf1"] * 0), r"'conf1' has values <= 0"),
    (lambda d: d.pop("flow_ji"), r"'flow_ji' is missing"),
    (lambda d: d.update(images=d["images"].astype(np.float32)), r"'images' has dtype float32, expected uint8"),
    (lambda d: d.update(dynamic_masks=d["dynamic_masks"][:2]), r"'dynamic_masks' has shape \(2, 4, 5\)"),
])
def test_validation_errors_name_key_and_shape(tmp_path, mutate, pattern):
    d = _small(np.random.default_rng(2))
    arrays = {k: v for k, v in vars(d).items() if v is not None and k != "meta"}
    mutate(arrays)
    p = tmp_path / "bad.npz"
    np.savez(p, **arrays)
    with pytest.raises(ValueError, match=pattern) as ei:
        load_pairs(p)
    assert "\n" not in str(ei.value) and str(p) in str(ei.value)


def test_not_an_npz(tmp_path):
    p = tmp_path / "junk.npz"
    p.write_text("hello")
    with pytest.raises(ValueError, match="not a readable .npz"):
        load_pairs(p)
    with pytest.raises(FileNotFoundError, match="not found"):
        load_pairs(tmp_path / "none.npz")


def test_stored_members_read_aligned_compressed_through_numpy(tmp_path):
    d = _small(np.random.default_rng(3))
    arrays = {k: v for k, v in vars(d).items() if v is not None and k != "meta"}
    for name, writer in (("stored.npz", np.savez), ("deflated.npz", np.savez_compressed)):
        writer(tmp_path / name, **arrays)
        r = load_pairs(tmp_path / name)
        for k, v in arrays.items():
            np.testing.assert_array_equal(getattr(r, k), v, err_msg=f"{name} {k}")
    r = load_pairs(tmp_path / "stored.npz")
    assert all(getattr(r, k).ctypes.data % 64 == 0 for k in ("pts1", "conf1", "pts2", "conf2", "flow_ij"))


def test_member_shorter_than_its_header(tmp_path):
    import io
    import zipfile

    d = _small(np.random.default_rng(4), flow=False)
    p = tmp_path / "short.npz"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_STORED) as z:
        for k in ("edges", "pts1", "conf1", "pts2", "conf2", "images"):
            buf = io.BytesIO()
            np.save(buf, getattr(d, k))
            data = buf.getvalue()
            z.writestr(f"{k}.npy", data[:-8] if k == "conf1" else data)  # conf1 loses its last 2 values
    with pytest.raises(ValueError, match=r"short.npz: cannot read the saved pairs \(member 'conf1' holds \d+ bytes"):
        load_pairs(p)
