"""Pose metrics vs the official fixtures (functions.npz vo_*, official runs) and vs evo; analytic cases."""

import json
import warnings

import numpy as np
import pytest
from conftest import shared_path
from scipy.spatial.transform import Rotation

from monst3r_jax.eval.pose import DegenerateAlignmentWarning, associate_timestamps, pose_metrics, umeyama_sim3
from monst3r_jax.io.trajectory_files import tum_rows_to_c2w


def _poses(R, t):
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = R
    out[:, :3, 3] = t
    return out


def _random_traj(rng, n):
    R = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.1, (n, 3)), 0)).as_matrix()
    t = np.cumsum(rng.normal(0, 0.3, (n, 3)), 0)
    return _poses(R, t)


def _sim3(c2w, s, R, t):
    out = c2w.copy()
    out[:, :3, :3] = R @ c2w[:, :3, :3]
    out[:, :3, 3] = s * c2w[:, :3, 3] @ R.T + t
    return out


def test_vo_fixture_matches_official_eval_metrics():
    d = np.load(shared_path("bench", "functions.npz"))
    ref = json.loads(shared_path("bench", "functions.json").read_text())["vo_eval"]
    for pred, gt in [(d["vo_pred_c2w"], d["vo_gt_c2w"]),
                     (tum_rows_to_c2w(d["vo_pred_tum"]), tum_rows_to_c2w(d["vo_gt_tum"]))]:
        m = pose_metrics(pred, gt)
        # official values are evo float64: agreement to 1e-12 relative
        assert m["ate"] == pytest.approx(ref["ATE"], rel=1e-12)
        assert m["rpe_trans"] == pytest.approx(ref["RPE_trans"], rel=1e-12)
        assert m["rpe_rot"] == pytest.approx(ref["RPE_rot_deg"], rel=1e-12)


@pytest.mark.parametrize("scene", ["room_orbit", "street_walk", "room_handheld"])
def test_official_run_pose_metrics(scene):
    f = np.load(shared_path("bench", "scenes", scene, "official", "full.npz"))
    gt = np.load(shared_path("bench", "scenes", scene, "gt.npz"))["c2w"]
    ref = json.loads(shared_path("bench", "scenes", scene, "official", "full.json").read_text())["metrics"]
    for state in ("init", "final"):
        m = pose_metrics(f[f"{state}_c2w"], gt)
        r = ref[state]["pose"]
        assert m["ate"] == pytest.approx(r["ATE"], rel=1e-9)
        # the official path goes through quaternions of the float32 matrices (re-orthonormalised): 1e-6
        assert m["rpe_trans"] == pytest.approx(r["RPE_trans"], rel=1e-6)
        assert m["rpe_rot"] == pytest.approx(r["RPE_rot_deg"], rel=1e-6)


def _evo_metrics(pred, gt):
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D
    from evo.main_ape import ape
    from evo.main_rpe import rpe

    ts = np.arange(len(gt), dtype=float)
    ref = PoseTrajectory3D(poses_se3=list(gt), timestamps=ts)
    est = PoseTrajectory3D(poses_se3=list(pred), timestamps=ts)
    a = ape(ref, est, pose_relation=metrics.PoseRelation.translation_part, align=True, correct_scale=True)
    kw = dict(align=True, correct_scale=True, delta=1, delta_unit=metrics.Unit.frames, rel_delta_tol=0.01,
              all_pairs=True)
    rt = rpe(ref, est, pose_relation=metrics.PoseRelation.translation_part, **kw)
    rr = rpe(ref, est, pose_relation=metrics.PoseRelation.rotation_angle_deg, **kw)
    return a.stats["rmse"], rt.stats["rmse"], rr.stats["rmse"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_against_evo_random(seed):
    pytest.importorskip("evo")
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 40))
    gt = _random_traj(rng, n)
    R = Rotation.random(random_state=seed).as_matrix()
    pred = _sim3(gt, float(rng.uniform(0.2, 3)), R, rng.normal(size=3))
    noise = _poses(Rotation.from_rotvec(rng.normal(0, 0.05, (n, 3))).as_matrix(), rng.normal(0, 0.1, (n, 3)))
    pred = pred @ noise
    m = pose_metrics(pred, gt)
    ate, rt, rr = _evo_metrics(pred, gt)
    assert m["ate"] == pytest.approx(ate, rel=1e-6)
    assert m["rpe_trans"] == pytest.approx(rt, rel=1e-6)
    assert m["rpe_rot"] == pytest.approx(rr, rel=1e-6)


def test_sim3_invariance_and_exact_zero():
    rng = np.random.default_rng(3)
    gt = _random_traj(rng, 20)
    pred = _sim3(gt, 0.37, Rotation.random(random_state=3).as_matrix(), np.array([1.0, -2.0, 0.5]))
    m = pose_metrics(pred, gt)
    assert m["ate"] < 1e-10 and m["rpe_trans"] < 1e-10 and m["rpe_rot"] < 1e-6
    assert m["scale"] == pytest.approx(1 / 0.37, rel=1e-10)


def test_single_frame_rotation_perturbation_analytic():
    """Right-multiplying frame k's rotation by Rd (angle theta) leaves positions (ATE = 0) and gives
    rotation errors theta on pairs (k-1,k) and (k,k+1): RPE rot = theta*sqrt(2/(N-1)); the translation
    error on pair (k,k+1) is |Rd^T d - d|, d = R_k^T (p_{k+1} - p_k)."""
    rng = np.random.default_rng(4)
    n, k, theta = 12, 5, 3.0
    gt = _random_traj(rng, n)
    Rd = Rotation.from_rotvec(np.deg2rad(theta) * np.array([0.6, 0.0, 0.8])).as_matrix()
    pred = gt.copy()
    pred[k, :3, :3] = gt[k, :3, :3] @ Rd
    m = pose_metrics(pred, gt)
    assert m["ate"] < 1e-10
    assert m["rpe_rot"] == pytest.approx(theta * np.sqrt(2 / (n - 1)), rel=1e-9)
    d = gt[k, :3, :3].T @ (gt[k + 1, :3, 3] - gt[k, :3, 3])
    assert m["rpe_trans"] == pytest.approx(np.linalg.norm(Rd.T @ d - d) / np.sqrt(n - 1), rel=1e-9)


def test_degenerate_static_prediction_warns_and_is_defined():
    rng = np.random.default_rng(5)
    gt = _random_traj(rng, 10)
    pred = np.tile(np.eye(4), (10, 1, 1))  # static camera, identity rotation everywhere
    with pytest.warns(DegenerateAlignmentWarning):
        m = pose_metrics(pred, gt)
    p = gt[:, :3, 3]
    # every Sim(3) maps the single point to one point: the best is the GT centroid
    assert m["ate"] == pytest.approx(np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, 1))), rel=1e-12)
    # zero predicted motion: RPE trans = RMS of |GT relative translation|
    d = np.einsum("nji,nj->ni", gt[:-1, :3, :3], p[1:] - p[:-1])
    assert m["rpe_trans"] == pytest.approx(np.sqrt(np.mean(np.sum(d**2, 1))), rel=1e-12)
    assert np.isfinite(m["rpe_rot"]) and m["degenerate"]


def test_degenerate_colinear_exact_similarity_gives_zero():
    n = 8
    t = np.outer(np.linspace(0, 2, n), [1.0, 2.0, -0.5])  # colinear positions
    gt = _poses(Rotation.from_rotvec(np.outer(np.linspace(0, 0.3, n), [0, 1, 0])).as_matrix(), t)
    pred = _sim3(gt, 2.5, Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix(), np.array([0.3, 0, 1]))
    with pytest.warns(DegenerateAlignmentWarning):
        m = pose_metrics(pred, gt)
    assert m["ate"] < 1e-9 and m["rpe_trans"] < 1e-9  # scale is still unique on a line
    assert m["scale"] == pytest.approx(1 / 2.5, rel=1e-9)


def test_no_warning_on_regular_trajectory():
    gt = _random_traj(np.random.default_rng(6), 10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pose_metrics(gt, gt)


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(7)
    x = rng.normal(size=(30, 3))
    R = Rotation.random(random_state=7).as_matrix()
    y = 1.7 * x @ R.T + np.array([1, 2, 3])
    sim, deg = umeyama_sim3(x, y)
    assert not deg
    np.testing.assert_allclose(sim.R, R, atol=1e-12)
    assert sim.s == pytest.approx(1.7, rel=1e-12)
    np.testing.assert_allclose(sim.t, [1, 2, 3], atol=1e-12)


def test_bad_input_errors():
    gt = _random_traj(np.random.default_rng(8), 5)
    with pytest.raises(ValueError, match="4 poses"):
        pose_metrics(gt[:4], gt)
    with pytest.raises(ValueError, match="shape"):
        pose_metrics(gt[:, :3, :3], gt)
    bad = gt.copy()
    bad[0, 0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        pose_metrics(bad, gt)


def test_associate_timestamps_greedy_closest_first():
    ref = np.array([0.0, 1.0, 2.0, 3.0])
    est = np.array([0.005, 0.012, 1.019, 2.5, 2.999])
    i, j = associate_timestamps(ref, est, max_diff=0.02)
    # 0.0 takes the closer 0.005 (not 0.012); 1.0 - 1.019 within 0.02; 2.0 has none; 3.0 - 2.999
    assert i.tolist() == [0, 1, 3] and j.tolist() == [0, 2, 4]
    # |dt| == max_diff exactly (binary-exact values): kept unless strict
    i, _ = associate_timestamps(np.array([0.0, 1.0]), np.array([0.25, 1.5]), max_diff=0.5)
    assert i.tolist() == [0, 1]
    i, _ = associate_timestamps(np.array([0.0, 1.0]), np.array([0.25, 1.5]), max_diff=0.5, strict=True)
    assert i.tolist() == [0]
