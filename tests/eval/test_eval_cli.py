"""`monst3r-jax eval --benchmark synthetic` on output folders written from the GT with known perturbations."""

import json

import numpy as np
import pytest
from conftest import shared_path
from scipy.spatial.transform import Rotation

from monst3r_jax.cli import main
from monst3r_jax.eval.depth import lower_median
from monst3r_jax.eval.table import PAPER_MONST3R, benchmark_table
from monst3r_jax.io.trajectory_files import write_tum

SCENE = "room_orbit"
K, THETA, E = 7, 2.0, 0.1  # perturbed frame, its rotation error (deg), depth error above the median


def _write_outputs(out, c2w, depth):
    """pred = Sim(3)(GT) with frame K rotated by THETA about its own axis; depth = GT/4 with pixels above
    the median scaled by (1+E)."""
    pred = c2w.copy()
    Rd = Rotation.from_rotvec(np.deg2rad(THETA) * np.array([0.0, 0.6, 0.8])).as_matrix()
    pred[K, :3, :3] = pred[K, :3, :3] @ Rd
    R = Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix()
    pred[:, :3, :3] = R @ pred[:, :3, :3]
    pred[:, :3, 3] = 0.3 * pred[:, :3, 3] @ R.T + [1.0, 2.0, -1.0]
    write_tum(out / "pred_traj.txt", pred)
    valid = (depth > 0) & (depth < 70)
    med = lower_median(depth[valid])
    pd = np.where(depth > med, depth * (1 + E), depth) / 4.0
    for i, d in enumerate(pd.astype(np.float32)):
        np.save(out / f"frame_{i:04d}.npy", d)
    return Rd, pd, med


def test_synthetic_benchmark_cli(tmp_path, capsys, monkeypatch):
    scenes = shared_path("bench", "scenes")
    with np.load(scenes / SCENE / "gt.npz") as g:
        c2w, depth = g["c2w"].astype(np.float64), g["depth"].astype(np.float32)
    out = tmp_path / "out"
    (out / SCENE).mkdir(parents=True)
    Rd, pd, med = _write_outputs(out / SCENE, c2w, depth)
    argv = ["eval", "--benchmark", "synthetic", "--data", str(scenes), "--output", str(out), "--seq", SCENE]
    assert main(argv) == 0
    m = json.loads((out / SCENE / "metrics.json").read_text())
    n = len(c2w)
    # pose: analytic (see test_eval_pose.test_single_frame_rotation_perturbation_analytic)
    assert m["pose"]["ate"] < 1e-8
    assert m["pose"]["rpe_rot"] == pytest.approx(THETA * np.sqrt(2 / (n - 1)), rel=1e-6)
    d = c2w[K, :3, :3].T @ (c2w[K + 1, :3, 3] - c2w[K, :3, 3])
    assert m["pose"]["rpe_trans"] == pytest.approx(np.linalg.norm(Rd.T @ d - d) / np.sqrt(n - 1), rel=1e-6)
    # depth (median mode): scale 4 exactly, error E on the pixels above the median (after the 70 m clip)
    valid = (depth > 0) & (depth < 70)
    g = depth[valid].astype(np.float64)
    p = np.minimum(np.where(g > med, g * (1 + E), g), 70.0)
    dm = m["depth"]["median"]
    assert dm["scale"] == pytest.approx(4.0, rel=1e-7)
    assert dm["abs_rel"] == pytest.approx(np.mean(np.abs(p - g) / g), rel=1e-5)
    assert dm["valid_pixels"] == int(valid.sum())
    # lad2 starts at s = median ratio = 4 and Adam (lr 1e-4, <= 1000 steps) moves it by at most 0.1
    assert abs(m["depth"]["lad2"]["scale"] - 4.0) <= 0.1 and m["depth"]["lad2"]["abs_rel"] < E
    # tables
    md = (out / "table_synthetic_pose.md").read_text()
    assert f"| {SCENE} |" in md and "MonST3R (paper)" in md
    tj = json.loads((out / "table_synthetic_depth_median.json").read_text())
    assert tj["mean"]["abs_rel"] == pytest.approx(dm["abs_rel"], rel=1e-12)

    # resumable: a second run skips the scene and leaves metrics.json untouched
    before = (out / SCENE / "metrics.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(argv) == 0
    assert "skipping" in capsys.readouterr().out
    assert (out / SCENE / "metrics.json").stat().st_mtime_ns == before

    # other settings (here --frames) do not reuse the finished run: the scene is redone (here: the export
    # tool is missing, so the run fails with a one-line error naming it, exit code 2)
    capsys.readouterr()
    lone = tmp_path / "lone" / "scenes"
    lone.mkdir(parents=True)
    (lone / SCENE).symlink_to(scenes / SCENE)
    out2 = tmp_path / "out2"
    (out2 / SCENE).mkdir(parents=True)
    _write_outputs(out2 / SCENE, c2w, depth)
    args2 = ["eval", "--benchmark", "synthetic", "--data", str(lone), "--output", str(out2)]
    assert main(args2) == 0
    assert main(args2 + ["--frames", "8"]) == 2
    assert "tools/export_pairs.py not found" in capsys.readouterr().err


def test_real_benchmark_without_weights_is_a_clear_error(tmp_path, capsys):
    seq = tmp_path / "tum" / "walking"
    (seq / "rgb_90").mkdir(parents=True)
    for i in range(3):
        (seq / "rgb_90" / f"{i}.png").write_bytes(b"")
    (seq / "groundtruth_90.txt").write_text("".join(f"{i} 0 0 {i} 0 0 0 1\n" for i in range(3)))
    rc = main(["eval", "--benchmark", "tum_pose", "--data", str(tmp_path / "tum"), "--output", str(tmp_path / "o")])
    assert rc == 2
    assert "pass --weights" in capsys.readouterr().err


def test_cli_benchmark_names_match_registry():
    from monst3r_jax.commands.eval import BENCHMARK_NAMES
    from monst3r_jax.eval.benchmarks import BENCHMARKS

    assert list(BENCHMARK_NAMES) == sorted(BENCHMARKS) + ["synthetic"]


def test_table_layout_and_paper_column():
    per = {"b": {"ate": 0.2, "rpe_trans": 0.1, "rpe_rot": 1.0}, "a": {"ate": 0.4, "rpe_trans": 0.3, "rpe_rot": 3.0}}
    md, js = benchmark_table("sintel_pose", "pose", per)
    lines = md.splitlines()
    assert lines[2] == "| sequence | ATE ↓ | RPE trans ↓ | RPE rot (deg) ↓ |"
    assert lines[4].startswith("| a |") and lines[5].startswith("| b |")  # sorted
    assert "| **mean (ours)** | **0.300** | **0.200** | **2.000** |" in md  # unweighted mean
    assert "| MonST3R (paper) | 0.108 | 0.042 | 0.732 |" in md
    assert js["paper_monst3r"] == PAPER_MONST3R["sintel_pose"]
    dper = {"s1": {"abs_rel": 0.1, "delta_1_25": 0.9, "valid_pixels": 1},
            "s2": {"abs_rel": 0.3, "delta_1_25": 0.5, "valid_pixels": 3}}
    for k in ("sq_rel", "rmse", "log_rmse", "delta_1_25_2", "delta_1_25_3"):
        dper["s1"][k] = dper["s2"][k] = 0.0
    md, js = benchmark_table("tum_pose_unknown", "depth", dper)
    assert js["mean"]["abs_rel"] == pytest.approx(0.25)  # (0.1*1 + 0.3*3)/4
    assert "| **mean (ours)** | **0.250** | **60.0** |" in md and "| MonST3R (paper) | n/a | n/a |" in md


def _png16(p, arr):
    import cv2

    p.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(p), np.asarray(arr, np.uint16))


def test_real_benchmark_paths_on_fake_trees(tmp_path):
    """tum_pose and kitti_depth through the CLI on tiny trees, predictions written from the GT."""
    rng = np.random.default_rng(0)
    # TUM (prepared layout): prediction = Sim(3) of the GT -> all pose metrics ~0
    seq = tmp_path / "tum" / "walking"
    n = 6
    R = Rotation.random(n, random_state=0)
    pos = rng.normal(size=(n, 3))
    for i in range(n):
        (seq / "rgb_90").mkdir(parents=True, exist_ok=True)
        (seq / "rgb_90" / f"{i}.png").write_bytes(b"")
    (seq / "groundtruth_90.txt").write_text(
        "".join(f"{100 + i / 10} " + " ".join(map(str, [*pos[i], *R[i].as_quat()])) + "\n" for i in range(n)))
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = R.as_matrix()
    c2w[:, :3, 3] = 2.0 * pos + 1.0
    write_tum(tmp_path / "out_tum" / "walking" / "pred_traj.txt", c2w)
    assert main(["eval", "--benchmark", "tum_pose", "--data", str(tmp_path / "tum"),
                 "--output", str(tmp_path / "out_tum")]) == 0
    m = json.loads((tmp_path / "out_tum" / "walking" / "metrics.json").read_text())["pose"]
    assert m["ate"] < 1e-9 and m["rpe_trans"] < 1e-9 and m["rpe_rot"] < 1e-5
    assert "MonST3R (paper) | 0.063 |" in (tmp_path / "out_tum" / "table_tum_pose_pose.md").read_text()

    # KITTI (gathered layout): prediction = GT / 2 on valid pixels -> lad2 starts at the exact scale
    sel = tmp_path / "kitti" / "depth_selection" / "val_selection_cropped"
    png = rng.integers(256, 256 * 60, (2, 4, 6))
    png[:, 0, 0] = 0  # invalid
    out = tmp_path / "out_kitti" / "drive_02"
    out.mkdir(parents=True)
    for i in range(2):
        (sel / "image_gathered" / "drive_02").mkdir(parents=True, exist_ok=True)
        (sel / "image_gathered" / "drive_02" / f"{i:010d}.png").write_bytes(b"")
        _png16(sel / "groundtruth_depth_gathered" / "drive_02" / f"{i:010d}.png", png[i])
        np.save(out / f"frame_{i:04d}.npy", (png[i] / 256.0 / 2.0).astype(np.float32))
    assert main(["eval", "--benchmark", "kitti_depth", "--data", str(tmp_path / "kitti"),
                 "--output", str(tmp_path / "out_kitti")]) == 0
    d = json.loads((out / "metrics.json").read_text())["depth"]["lad2"]
    assert d["valid_pixels"] == 2 * 4 * 6 - 2
    assert d["abs_rel"] < 1e-6 and d["scale"] == pytest.approx(2.0, rel=1e-6)


def test_depth_benchmark_reconstruction_contract(tmp_path, monkeypatch, capsys):
    """sintel_depth through the CLI with the reconstruction replaced by a stub: the stub gets the first
    --frames images and the benchmark's run options (no_crop), the GT is cut to the same frames, and a
    finished sequence is redone only when the settings change."""
    from monst3r_jax.commands import eval as ev
    from monst3r_jax.eval import gt_io

    root = tmp_path / "sintel"
    gt = 1.0 + np.arange(5 * 3 * 4, dtype=np.float32).reshape(5, 3, 4)
    for i in range(5):
        img = root / "training" / "final" / "market_2" / f"frame_{i + 1:04d}.png"
        img.parent.mkdir(parents=True, exist_ok=True)
        img.write_bytes(b"")
        d = root / "training" / "depth" / "market_2" / f"frame_{i + 1:04d}.dpt"
        d.parent.mkdir(parents=True, exist_ok=True)
        gt_io.write_sintel_dpt(d, gt[i])
    calls = []

    def fake(self, seq_out, images, run, mask_files=None):
        calls.append(([p.name for p in images], run))
        seq_out.mkdir(parents=True, exist_ok=True)
        for i in range(len(images)):
            np.save(seq_out / f"frame_{i:04d}.npy", gt[i] / 3.0)  # exact up to scale

    monkeypatch.setattr(ev._NetworkReconstructor, "__call__", fake)
    out = tmp_path / "out"
    argv = ["eval", "--benchmark", "sintel_depth", "--data", str(root), "--output", str(out), "--frames", "3"]
    assert main(argv) == 0
    assert calls == [(["frame_0001.png", "frame_0002.png", "frame_0003.png"], {"no_crop": True, "full_seq": True})]
    d = json.loads((out / "market_2" / "metrics.json").read_text())["depth"]["lad2"]
    assert d["valid_pixels"] == 3 * 3 * 4 and d["abs_rel"] < 1e-4
    assert not list(out.glob("*_eval_metric.txt"))  # depth benchmark: no pose file
    assert main(argv) == 0 and len(calls) == 1  # finished: skipped
    assert main(argv[:-1] + ["4"]) == 0 and len(calls) == 2 and len(calls[1][0]) == 4  # other --frames: redone
    assert json.loads((out / "market_2" / "metrics.json").read_text())["depth"]["lad2"]["valid_pixels"] == 4 * 12
