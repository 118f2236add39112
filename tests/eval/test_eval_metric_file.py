"""`{seq}_eval_metric.txt`: the official per-sequence pose file (vo_eval.eval_metrics writes evo's printout of
APE trans, RPE rot, RPE trans after "Seq: <name> "). Checked line by line against evo run with the official
arguments, and parsed back."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from monst3r_jax.eval import pose_metrics
from monst3r_jax.eval.runner import format_eval_metric, pose_error_stats, read_eval_metric_txt, write_eval_metric_txt

evo_main_ape = pytest.importorskip("evo.main_ape")
from evo import main_rpe  # noqa: E402
from evo.core.metrics import PoseRelation, Unit  # noqa: E402
from evo.core.trajectory import PoseTrajectory3D  # noqa: E402


def _c2w(rng, n):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3))
    return T


def _evo(T):
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()[:, [3, 0, 1, 2]]
    return PoseTrajectory3D(positions_xyz=T[:, :3, 3], orientations_quat_wxyz=q,
                            timestamps=np.arange(len(T), dtype=float))


def _official_text(seq, pred, gt):
    """What the official eval_metrics writes, with evo doing the work (est_name dropped: evo 1.38)."""
    ref, est = _evo(gt), _evo(pred)
    ape = evo_main_ape.ape(ref, est, pose_relation=PoseRelation.translation_part, align=True, correct_scale=True)
    kw = dict(align=True, correct_scale=True, delta=1, delta_unit=Unit.frames, rel_delta_tol=0.01, all_pairs=True)
    rot = main_rpe.rpe(ref, est, pose_relation=PoseRelation.rotation_angle_deg, **kw)
    tra = main_rpe.rpe(ref, est, pose_relation=PoseRelation.translation_part, **kw)
    return f"Seq: {seq} \n\n{ape}{rot}{tra}"


@pytest.mark.parametrize("seed", [0, 1])
def test_eval_metric_file_matches_evo_printout(tmp_path, seed):
    rng = np.random.default_rng(seed)
    n = 7 + seed
    gt = _c2w(rng, n)
    pred = gt.copy()
    pred[:, :3, 3] = 1.7 * pred[:, :3, 3] + rng.normal(scale=0.2, size=(n, 3))  # noisy, scaled positions
    pred[:, :3, :3] = pred[:, :3, :3] @ Rotation.from_rotvec(rng.normal(scale=0.05, size=(n, 3))).as_matrix()
    ours = format_eval_metric("alley_2", pose_error_stats(pred, gt)).splitlines()
    ref = _official_text("alley_2", pred, gt).splitlines()
    assert len(ours) == len(ref)
    for a, b in zip(ours, ref):
        fa, fb = a.split("\t"), b.split("\t")
        assert fa[0] == fb[0]  # titles, blank lines, right-aligned statistic names
        if len(fb) == 2:  # value printed with 6 decimals: allow one unit in the last place
            assert abs(float(fa[1]) - float(fb[1])) <= 1.01e-6, (a, b)

    # parsed back (the official file as well as ours) the rmse are pose_metrics' ATE / RPE
    path = tmp_path / "alley_2_eval_metric.txt"
    write_eval_metric_txt(path, "alley_2", pred, gt)
    (tmp_path / "official.txt").write_text(_official_text("alley_2", pred, gt))
    m = pose_metrics(pred, gt)
    for p in (path, tmp_path / "official.txt"):
        r = read_eval_metric_txt(p)
        assert r["seq"] == "alley_2"
        for k in ("ate", "rpe_trans", "rpe_rot"):
            assert r[k]["rmse"] == pytest.approx(m[k], abs=1e-6)
            assert set(r[k]) == {"max", "mean", "median", "min", "rmse", "sse", "std"}


def test_read_eval_metric_rejects_other_files(tmp_path):
    p = tmp_path / "x_eval_metric.txt"
    p.write_text("ATE 0.1\n")
    with pytest.raises(ValueError, match="x_eval_metric.txt: not an eval_metric file"):
        read_eval_metric_txt(p)
    p.write_text("Seq: x \n\nAPE w.r.t. translation part (m)\n\n      rmse\t0.1\n")
    with pytest.raises(ValueError, match=r"no rmse found for \['rpe_rot', 'rpe_trans'\]"):
        read_eval_metric_txt(p)
