"""`monst3r-jax eval` end to end: a tiny fake Sintel tree (the official layout, written here) reconstructed
with the tiny fixture network at 224, per-sequence files checked against metrics recomputed from them.

The tiny network's weights are random, so the numbers themselves mean nothing; what is checked is the
eval <-> pipeline contract: the model is loaded, each sequence's frames go through reconstruct, the
official output folder is written, the metrics in metrics.json / {seq}_eval_metric.txt / the table are
those of the written pred_traj.txt, and a second run skips the finished sequence.
"""

import json

import numpy as np
import PIL.Image
import pytest
from conftest import shared_path
from scipy.spatial.transform import Rotation

from monst3r_jax.cli import main
from monst3r_jax.eval import benchmarks as B
from monst3r_jax.eval import gt_io, pose_metrics
from monst3r_jax.eval.runner import load_pred_traj, read_eval_metric_txt

# a random tiny network may put the cameras (nearly) on a line: a defined result with a warning
pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::monst3r_jax.eval.DegenerateAlignmentWarning")]

SEQ, N = "alley_2", 3


def _fake_sintel(root, rng):
    """All 14 pose sequences (the reader needs them); only SEQ gets real (smooth, 40x18 px) images."""
    yy, xx = np.mgrid[0:18, 0:40]
    for seq in B.SINTEL_POSE_SEQS:
        for i in range(1, N + 1):
            img = root / "training" / "final" / seq / f"frame_{i:04d}.png"
            img.parent.mkdir(parents=True, exist_ok=True)
            if seq == SEQ:
                rgb = np.stack([127 + 100 * np.sin(xx / 5 + i * 0.3 + c) * np.cos(yy / 4) for c in range(3)], -1)
                PIL.Image.fromarray(rgb.astype(np.uint8)).save(img)
            else:
                img.write_bytes(b"")
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.1, size=3)).as_matrix()
            T[:3, 3] = [0.2 * i, 0.05 * i * i, 0.1 * rng.normal()]
            cam = root / "training" / "camdata_left" / seq / f"frame_{i:04d}.cam"
            cam.parent.mkdir(parents=True, exist_ok=True)
            gt_io.write_sintel_cam(cam, np.diag([40.0, 40, 1]), np.linalg.inv(T)[:3])


def test_eval_sintel_pose_end_to_end(tmp_path, capsys):
    weights = shared_path("fixtures", "model", "tiny_dpt", "checkpoint.pth")
    root, out = tmp_path / "sintel", tmp_path / "out"
    _fake_sintel(root, np.random.default_rng(0))
    argv = ["eval", "--benchmark", "sintel_pose", "--data", str(root), "--weights", str(weights),
            "--output", str(out), "--seq", SEQ, "--size", "224", "--solver", "adam", "--niter", "5"]
    assert main(argv) == 0
    seq_out = out / SEQ
    # the official output folder of the sequence
    traj = np.loadtxt(seq_out / "pred_traj.txt")
    assert traj.shape == (N, 8) and np.isfinite(traj).all()
    for i in range(N):
        assert np.load(seq_out / f"frame_{i:04d}.npy").shape == (224, 224)
    # metrics.json == metrics recomputed from the written trajectory and the reader's GT
    gt = B.sintel_sequences(root, "pose", seqs=[SEQ])[0].gt_c2w
    ref = pose_metrics(load_pred_traj(seq_out), gt)
    m = json.loads((seq_out / "metrics.json").read_text())
    for k in ("ate", "rpe_trans", "rpe_rot"):
        assert m["pose"][k] == pytest.approx(ref[k], rel=1e-12)
    assert m["settings"]["size"] == 224 and m["settings"]["solver"] == "adam"
    # the official per-sequence file in the run folder, and the table
    em = read_eval_metric_txt(out / f"{SEQ}_eval_metric.txt")
    assert em["seq"] == SEQ
    for k in ("ate", "rpe_trans", "rpe_rot"):
        assert em[k]["rmse"] == pytest.approx(ref[k], abs=1e-6)  # printed with 6 decimals
    tj = json.loads((out / "table_sintel_pose_pose.json").read_text())
    assert tj["sequences"][SEQ] == pytest.approx({k: ref[k] for k in ("ate", "rpe_trans", "rpe_rot")}, rel=1e-12)
    assert f"| {SEQ} | {ref['ate']:.3f} |" in (out / "table_sintel_pose_pose.md").read_text()

    # resumable: the second run neither loads the model nor reconstructs
    before = (seq_out / "pred_traj.txt").stat().st_mtime_ns
    capsys.readouterr()
    assert main(argv[:5] + ["--weights", str(tmp_path / "absent.pth")] + argv[7:]) == 0
    assert "skipping" in capsys.readouterr().out
    assert (seq_out / "pred_traj.txt").stat().st_mtime_ns == before
