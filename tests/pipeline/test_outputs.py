"""Output folder: official layout read back the way the official viewer/evo read it."""

import numpy as np
import PIL.Image
import pytest
from scipy.spatial.transform import Rotation

from monst3r_jax import outputs
from monst3r_jax.outputs import Reconstruction, write_output_folder


def _rec(n=3, h=16, w=24, seed=0):
    rng = np.random.default_rng(seed)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    c2w[:, :3, 3] = rng.normal(size=(n, 3))
    k = np.tile(np.array([[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]]), (n, 1, 1))
    dyn = np.zeros((n, h, w), bool)
    dyn[:, 5, 7] = True
    conf = 1 + rng.random((n, h, w)) * 5
    conf[0, 0, 0] = 0.0  # a cleaned pixel -> log = -inf
    return Reconstruction(images=rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8), c2w=c2w, intrinsics=k,
                          depths=1 + rng.random((n, h, w)), conf=conf, init_conf=conf + 1, dynamic_masks=dyn)


def test_layout_round_trip(tmp_path):
    rec = _rec()
    out = write_output_folder(tmp_path / "o", rec)
    traj = np.loadtxt(out / "pred_traj.txt")
    assert traj.shape == (3, 8)
    np.testing.assert_allclose(traj[:, 0], [0, 1, 2])
    np.testing.assert_allclose(traj[:, 1:4], rec.c2w[:, :3, 3], atol=1e-12)
    r = Rotation.from_quat(traj[:, [5, 6, 7, 4]]).as_matrix()  # scalar-first on disk
    np.testing.assert_allclose(r, rec.c2w[:, :3, :3], atol=1e-9)
    kk = np.loadtxt(out / "pred_intrinsics.txt")
    assert kk.shape == (3, 9)
    np.testing.assert_allclose(kk.reshape(3, 3, 3), rec.intrinsics, atol=1e-6)
    for i in range(3):
        np.testing.assert_array_equal(np.load(out / f"frame_{i:04d}.npy"), rec.depths[i].astype(np.float32))
        np.testing.assert_array_equal(np.asarray(PIL.Image.open(out / f"frame_{i:04d}.png")), rec.images[i])
        c = np.load(out / f"conf_{i}.npy")
        np.testing.assert_allclose(np.exp(c), rec.conf[i], rtol=1e-6)
        m = np.asarray(PIL.Image.open(out / f"dynamic_mask_{i}.png"))
        np.testing.assert_array_equal(m > 0, rec.dynamic_masks[i])
        e = np.asarray(PIL.Image.open(out / f"enlarged_dynamic_mask_{i}.png")) > 0
        assert e.sum() == 9 and e[4:7, 6:9].all()  # one 3x3 dilation of a single pixel
    assert np.isneginf(np.load(out / "conf_0.npy")[0, 0])
    z = np.load(out / "reconstruction.npz")
    np.testing.assert_allclose(z["c2w"], rec.c2w)
    assert set(z.files) == {"images", "c2w", "intrinsics", "depths", "conf", "init_conf", "dynamic_masks", "pts3d"}
    np.testing.assert_array_equal(z["images"], rec.images)
    np.testing.assert_array_equal(z["dynamic_masks"], rec.dynamic_masks.astype(bool))
    np.testing.assert_array_equal(z["depths"], rec.depths.astype(np.float32))
    # world points: frame-0 pixel (u=3, v=2) unprojected on the integer grid
    d = rec.depths[0, 2, 3]
    cam = np.array([(3 - 12) / 30 * d, (2 - 8) / 30 * d, d])
    np.testing.assert_allclose(z["pts3d"][0, 2, 3], rec.c2w[0, :3, :3] @ cam + rec.c2w[0, :3, 3], rtol=1e-5)


def test_tum_standard_and_ply_and_colmap(tmp_path):
    rec = _rec()
    out = write_output_folder(tmp_path / "o", rec, tum_standard=True)
    traj = np.loadtxt(out / "pred_traj.txt")
    np.testing.assert_allclose(Rotation.from_quat(traj[:, 4:]).as_matrix(), rec.c2w[:, :3, :3], atol=1e-9)
    raw = (out / "points.ply").read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    n = int([ln for ln in head.split(b"\n") if ln.startswith(b"element vertex")][0].split()[-1])
    assert n == int((rec.conf > 1.1).sum()) and len(body) == n * (12 + 4 + 4)
    lines = (out / "colmap" / "images.txt").read_text().splitlines()
    first = lines[2].split()
    q = np.array(first[1:5], float)
    t = np.array(first[5:8], float)
    w2c = np.linalg.inv(rec.c2w[0])
    np.testing.assert_allclose(Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix(), w2c[:3, :3], atol=1e-7)
    np.testing.assert_allclose(t, w2c[:3, 3], atol=1e-7)
    import trimesh

    scene = trimesh.load(out / "scene.glb")
    assert len(scene.geometry) == 1 + 3  # points + one cone per camera


def test_refuses_overwrite_and_is_atomic(tmp_path, monkeypatch):
    rec = _rec()
    out = tmp_path / "o"
    write_output_folder(out, rec)
    with pytest.raises(FileExistsError, match="not empty"):
        write_output_folder(out, rec)
    write_output_folder(out, rec, overwrite=True)

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(outputs, "write_glb", boom)
    with pytest.raises(RuntimeError):
        write_output_folder(tmp_path / "new", rec)
    assert not (tmp_path / "new").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["o"]  # no temp folder left behind
    with pytest.raises(ValueError, match="c2w has shape"):
        write_output_folder(tmp_path / "x", Reconstruction(**{**rec.__dict__, "c2w": rec.c2w[:2]}))


def test_report_written(tmp_path):
    import xml.etree.ElementTree as ET

    from monst3r_jax.colormaps import colormap
    from monst3r_jax.report import _strip_indices, frames_mosaic, row_range

    rec = _rec(n=4)
    rec.meta = {"pairs": 12}
    out = write_output_folder(tmp_path / "o", rec)
    page = (out / "report.html").read_text()
    assert "report_trajectory.svg" in page and "report_frames.png" in page and "<td>pairs</td><td>12</td>" in page
    # the top view: circle centres are an equal-scale map of (x, z), z up the page
    svg = ET.parse(out / "report_trajectory.svg").getroot()
    cams = sorted((c for c in svg.iter() if c.get("class") == "cam"), key=lambda c: int(c.get("data-frame")))
    cxy = np.array([[float(c.get("cx")), float(c.get("cy"))] for c in cams])
    xz = rec.c2w[:, [0, 2], 3]
    A = np.c_[xz, np.ones(4)]
    sol_x = np.linalg.lstsq(A, cxy[:, 0], rcond=None)[0]
    sol_y = np.linalg.lstsq(A, cxy[:, 1], rcond=None)[0]
    np.testing.assert_allclose(A @ sol_x, cxy[:, 0], atol=0.02)  # affine (2-decimal coordinates)
    np.testing.assert_allclose(A @ sol_y, cxy[:, 1], atol=0.02)
    assert sol_x[0] > 0 and abs(sol_x[1]) < 1e-4 * sol_x[0] and abs(sol_y[0]) < 1e-4 * sol_x[0]
    np.testing.assert_allclose(-sol_y[1], sol_x[0], rtol=1e-3)
    # the frame strip: tiles are the images and colour-mapped maps, exactly
    img = np.asarray(PIL.Image.open(out / "report_frames.png").convert("RGB"))
    np.testing.assert_array_equal(img, frames_mosaic(rec, _strip_indices(4)))
    h, w = rec.depths.shape[1:]
    np.testing.assert_array_equal(img[18:18 + h, 110:110 + w], rec.images[0])
    y1 = 18 + (h + 4)
    lo, hi = row_range(rec.depths[_strip_indices(4)])  # one scale per row, shown by its colour bar
    np.testing.assert_array_equal(img[y1:y1 + h, 110:110 + w], colormap("turbo", (rec.depths[0] - lo) / (hi - lo)))
    y2 = 18 + 2 * (h + 4)
    np.testing.assert_array_equal(img[y2 + 5, 110 + 7], (0.5 * rec.images[0, 5, 7] + [127.5, 0, 0]).astype(np.uint8))
    np.testing.assert_array_equal(img[y2 + 4, 110 + 7], rec.images[0, 4, 7])  # off the mask: unchanged


def test_colormaps_match_matplotlib():
    import matplotlib as mpl

    from monst3r_jax.colormaps import colormap, normalise

    x = np.linspace(0, 1, 1001)
    for name in ("turbo", "magma", "viridis"):
        ref = mpl.colormaps[name](x)[:, :3] * 255
        assert np.abs(colormap(name, x).astype(float) - ref).max() <= 8.5, name
    np.testing.assert_array_equal(colormap("magma", [np.nan, -1.0, 2.0]), colormap("magma", [0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="unknown colour map 'jet'"):
        colormap("jet", x)
    v = np.r_[np.arange(101.0), np.inf]
    np.testing.assert_allclose(normalise(v)[[1, 99]], [0.0, 1.0])  # 1st / 99th percentile of the finite values
    assert (normalise(np.full(5, 3.0)) == 0).all()


def test_align_command_refuses_a_non_empty_output_before_any_work(tmp_path, monkeypatch, capsys):
    from monst3r_jax.align import pairs_io
    from monst3r_jax.cli import main

    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    monkeypatch.setattr(pairs_io, "load_pairs", lambda *a, **k: pytest.fail("pairs loaded before the check"))
    (tmp_path / "p.npz").write_bytes(b"")
    assert main(["align", "--pairs", str(tmp_path / "p.npz"), "--output", str(out)]) == 2
    assert f"output folder {out} exists and is not empty" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "x"


def test_colmap_points_across_write_blocks(tmp_path):
    rec = _rec()
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(25_003, 3)).astype(np.float32)  # three 10k-row blocks, the last one partial
    rgb = rng.integers(0, 256, (25_003, 3), dtype=np.uint8)
    outputs.write_colmap(tmp_path / "colmap", rec, pts, rgb)
    rows = np.loadtxt(tmp_path / "colmap" / "points3D.txt", comments="#")
    assert rows.shape == (25_003, 8)
    np.testing.assert_array_equal(rows[:, 0], np.arange(1, 25_004))
    np.testing.assert_allclose(rows[:, 1:4], pts, atol=5e-7)  # '%.6f'
    np.testing.assert_array_equal(rows[:, 4:7], rgb)
    assert (rows[:, 7] == 0).all()
    cams = (tmp_path / "colmap" / "cameras.txt").read_text().splitlines()[1].split()
    assert cams[1:4] == ["PINHOLE", "24", "16"] and float(cams[6]) == 12.5  # cx + 0.5 (pixel-centre convention)
