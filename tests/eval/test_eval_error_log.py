"""``_error_log.txt``: the official eval_pose run summary (dust3r/pose_eval.py). Per sequence the line
"{dataset}-{seq:<16} | ATE: a, RPE trans: t, RPE rot: r" then a, t, r alone on one line each (5 decimals; n/a
for a sequence without GT, where the official file has 0, which reads as a perfect score), then "Average ATE:
..., Average RPE trans: ..., Average RPE rot: ..." = the unweighted mean of the rmse values parsed from the
``*_eval_metric.txt`` files (printed with 6 decimals)."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from monst3r_jax.cli import main
from monst3r_jax.eval.runner import ERROR_LOG, format_error_log, read_error_log
from monst3r_jax.io.trajectory_files import write_tum

KEYS = ("ate", "rpe_trans", "rpe_rot")


def test_format_layout_by_hand():
    per = [("walking_xyz", {"ate": 0.1234567, "rpe_trans": 0.02, "rpe_rot": 1.5}), ("a_very_long_sequence_name", None)]
    text = format_error_log("tum", per, {"ate": 0.25, "rpe_trans": 1 / 3, "rpe_rot": 2.0})
    assert text.splitlines() == [
        "tum-walking_xyz      | ATE: 0.12346, RPE trans: 0.02000, RPE rot: 1.50000",
        "0.12346", "0.02000", "1.50000",
        "tum-a_very_long_sequence_name | ATE: n/a, RPE trans: n/a, RPE rot: n/a",
        "n/a", "n/a", "n/a",
        "Average ATE: 0.25000, Average RPE trans: 0.33333, Average RPE rot: 2.00000",
    ]


def test_read_rejects_a_file_without_average(tmp_path):
    p = tmp_path / ERROR_LOG
    p.write_text("tum-x | ATE: 0.1, RPE trans: 0.2, RPE rot: 0.3\n")
    with pytest.raises(ValueError, match="no 'Average ATE"):
        read_error_log(p)


def _tum_tree(root, seqs, n, rng):
    """Prepared TUM layout (rgb_90/ + groundtruth_90.txt, TUM xyzw); returns {seq: GT c2w (n,4,4)}."""
    gts = {}
    for seq in seqs:
        d = root / seq
        (d / "rgb_90").mkdir(parents=True)
        for i in range(n):
            (d / "rgb_90" / f"{i}.png").write_bytes(b"")
        R = Rotation.random(n, random_state=int(rng.integers(1 << 30)))
        pos = np.cumsum(rng.normal(size=(n, 3)), 0)
        (d / "groundtruth_90.txt").write_text(
            "".join(f"{100 + i / 10} " + " ".join(map(str, [*pos[i], *R[i].as_quat()])) + "\n" for i in range(n)))
        c2w = np.tile(np.eye(4), (n, 1, 1))
        c2w[:, :3, :3], c2w[:, :3, 3] = R.as_matrix(), pos
        gts[seq] = c2w
    return gts


def test_pose_run_writes_the_official_summary(tmp_path, capsys):
    rng = np.random.default_rng(3)
    n, theta = 8, 2.0
    gts = _tum_tree(tmp_path / "tum", ("rot_one", "walking_xyz"), n, rng)
    out = tmp_path / "out"
    # rot_one: a Sim(3) copy of the GT with frame 3 turned by theta about its own axis -> ATE 0,
    # RPE rot = theta sqrt(2/(n-1)) (two of the n-1 relative poses off by theta); walking_xyz: noisy positions
    pred = gts["rot_one"].copy()
    pred[3, :3, :3] = pred[3, :3, :3] @ Rotation.from_rotvec(np.deg2rad(theta) * np.array([0.0, 0.6, 0.8])).as_matrix()
    pred[:, :3, 3] = 1.7 * pred[:, :3, 3] + 0.5
    write_tum(out / "rot_one" / "pred_traj.txt", pred)
    pred = gts["walking_xyz"].copy()
    pred[:, :3, 3] += 0.3 * rng.normal(size=(n, 3))
    write_tum(out / "walking_xyz" / "pred_traj.txt", pred)
    argv = ["eval", "--benchmark", "tum_pose", "--data", str(tmp_path / "tum"), "--output", str(out)]
    assert main(argv) == 0

    m = {s: json.loads((out / s / "metrics.json").read_text())["pose"] for s in gts}
    assert m["rot_one"]["ate"] < 1e-9
    assert m["rot_one"]["rpe_rot"] == pytest.approx(theta * np.sqrt(2 / (n - 1)), rel=1e-6)
    assert m["walking_xyz"]["ate"] > 0.05
    text = (out / ERROR_LOG).read_text()
    lines = text.splitlines()
    assert len(lines) == 4 * len(gts) + 1
    for k, s in enumerate(sorted(gts)):  # run order = the reader's sorted sequence folders
        v = [m[s][key] for key in KEYS]
        assert lines[4 * k] == (f"tum-{s: <16} | ATE: {v[0]:.5f}, RPE trans: {v[1]:.5f}, RPE rot: {v[2]:.5f}")
        assert lines[4 * k + 1: 4 * k + 4] == [f"{x:.5f}" for x in v]
    # average of the 6-decimal rmse values of the {seq}_eval_metric.txt files, then printed with 5
    avg = [np.mean([float(f"{m[s][key]:.6f}") for s in gts]) for key in KEYS]
    assert lines[-1] == f"Average ATE: {avg[0]:.5f}, Average RPE trans: {avg[1]:.5f}, Average RPE rot: {avg[2]:.5f}"
    parsed = read_error_log(out / ERROR_LOG)
    assert parsed["dataset"] == "tum" and list(parsed["sequences"]) == sorted(gts)
    for key in KEYS:
        assert parsed["average"][key] == pytest.approx(np.mean([m[s][key] for s in gts]), abs=1e-5)

    # resumable: a rerun (everything cached, one eval_metric file lost) rewrites the same summary, not twice
    (out / "walking_xyz_eval_metric.txt").unlink()
    capsys.readouterr()
    assert main(argv) == 0
    assert capsys.readouterr().out.count("skipping") == 2
    assert (out / "walking_xyz_eval_metric.txt").is_file()
    assert (out / ERROR_LOG).read_text() == text
    # --seq: the summary covers the sequences of this run
    assert main(argv + ["--seq", "rot_one"]) == 0
    parsed = read_error_log(out / ERROR_LOG)
    assert list(parsed["sequences"]) == ["rot_one"]
    assert parsed["average"]["rpe_rot"] == pytest.approx(m["rot_one"]["rpe_rot"], abs=1e-5)
