"""`align.background`: the pairwise cameras decide which residual mode is the static scene when the global
solution followed a large mover (analytic scene: exact flows, a mover over 45 % of every frame)."""

import dataclasses

import numpy as np
import pytest

from monst3r_jax.align.background import BackgroundConfig, check_background
from monst3r_jax.align.graph import make_pairs
from monst3r_jax.align.masks import PairGeometry, mask_iou, update_masks_global

N, H, W, F = 8, 40, 64, 48.0
Z_BG, Z_MOVER, STEP = 6.0, 2.0, 0.12  # depths (m) and the camera's sideways step per frame (m)


def _c2w(tx):
    T = np.eye(4)
    T[0, 3] = tx
    return T


@pytest.fixture(scope="module")
def scene():
    """A camera trucking sideways past a far wall, with a near box that travels with it (a large mover that
    stays in the same pixels). True cameras move STEP per frame; the cameras that follow the mover do not move.
    Flows exact: the wall moves -F STEP / Z_BG px per frame offset, the box 0; plus 0.05 px noise."""
    mover = np.zeros((N, H, W), bool)
    mover[:, 6:36, 10:48] = True  # 30 x 38 of 40 x 64 pixels: 45 %
    depth = np.where(mover, Z_MOVER, Z_BG).astype(np.float32)
    edges = make_pairs(N, "swinstride-5-noncyclic", symmetrize=True)
    rng = np.random.default_rng(0)
    flows = []
    for a, b in ((0, 1), (1, 0)):
        off = (edges[:, b] - edges[:, a]).astype(np.float32)
        fx = np.where(mover[edges[:, a]], 0.0, -F * STEP / Z_BG * off[:, None, None])
        f = np.stack([fx, np.zeros_like(fx)], 1) + 0.05 * rng.standard_normal((len(edges), 2, H, W))
        flows.append(f.astype(np.float32))
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]], np.float32)
    true = np.stack([_c2w(STEP * n) for n in range(N)]).astype(np.float32)
    fwd = edges[: len(edges) // 2]
    # the pairs' own cameras: the true relative motion (the pair's world is its first camera), 2 % off in scale
    geo = PairGeometry(depth_i=depth[fwd[:, 0]], depth_j=depth[fwd[:, 1]], K_i=np.broadcast_to(K, (len(fwd), 3, 3)),
                       K_j=np.broadcast_to(K, (len(fwd), 3, 3)),
                       c2w_i=np.broadcast_to(np.eye(4, dtype=np.float32), (len(fwd), 4, 4)),
                       c2w_j=np.stack([_c2w(1.02 * STEP * (j - i)) for i, j in fwd]).astype(np.float32))
    return dict(mover=mover, depth=depth, edges=edges, fij=flows[0], fji=flows[1], K=K, true=true, geo=geo)


def test_a_solution_that_followed_the_mover_is_flipped_and_its_low_mode_is_the_mover(scene):
    s = scene
    still = np.broadcast_to(np.eye(4, dtype=np.float32), (N, 4, 4))  # the cameras that follow the box
    Ks = np.broadcast_to(s["K"], (N, 3, 3))
    # the global rule alone (lower mode = static) takes the box for the background: IoU 0.000 here
    old = update_masks_global(still, Ks, s["depth"], s["fij"], s["fji"], s["edges"]).masks
    assert mask_iou(old, s["mover"]) < 0.1
    chk = check_background(still, Ks, s["depth"], s["fij"], s["fji"], s["edges"], s["geo"])
    assert chk.flipped and chk.n_two_mode >= BackgroundConfig().min_maps
    # the box's pair residual is F STEP / Z_MOVER = 2.9 px per frame offset, the wall's the 0.05 px noise: r = +4.7
    assert chk.log_ratio > 2.0
    # 0.9: the box is exact; the vote loses at most its outline to the 5 x 5 mean and the opening
    assert mask_iou(chk.mover, s["mover"]) > 0.9


def test_the_true_solution_is_not_flipped(scene):
    s = scene
    Ks = np.broadcast_to(s["K"], (N, 3, 3))
    chk = check_background(s["true"], Ks, s["depth"], s["fij"], s["fji"], s["edges"], s["geo"])
    assert not chk.flipped and chk.log_ratio < 0 and not chk.mover.any()
    # and the global rule finds the box there
    assert mask_iou(update_masks_global(s["true"], Ks, s["depth"], s["fij"], s["fji"], s["edges"]).masks,
                    s["mover"]) > 0.9


def test_too_few_two_mode_maps_decide_nothing(scene):
    s = scene
    still = np.broadcast_to(np.eye(4, dtype=np.float32), (N, 4, 4))
    chk = check_background(still, s["K"], s["depth"], s["fij"], s["fji"], s["edges"], s["geo"],
                           BackgroundConfig(min_maps=10_000))
    assert not chk.flipped and chk.log_ratio > 2.0 and not chk.mover.any()


def test_bad_input_is_named(scene):
    s = scene
    with pytest.raises(ValueError, match="geometry depths"):
        check_background(s["true"], s["K"], s["depth"], s["fij"], s["fji"], s["edges"],
                         s["geo"]._replace(depth_i=s["geo"].depth_i[:, :-1]))
    with pytest.raises(ValueError, match="flip_ratio"):
        BackgroundConfig(flip_ratio=0.0)


def test_global_align_solves_again_from_the_init_with_the_mover_masked(monkeypatch):
    """The driver's hook: a flipped check re-solves from the init with self masks | mover, then the usual update
    (the mover OR-ed in) and re-solve follow from that solution (check faked; 6 x 10 pixels, one LM iteration
    per solve)."""
    from lm_synth import problem

    from monst3r_jax.align import api, background
    from monst3r_jax.align.config import AlignConfig
    from monst3r_jax.align.lm import LMConfig, LMSolver

    pairs, exact, _ = problem(frames=(0, 2, 4, 6), stride=24, flow=True)
    pairs = dataclasses.replace(pairs, dynamic_masks=None)
    n, (h, w) = pairs.n_frames, pairs.hw
    self_masks = np.zeros((n, h, w), bool)
    self_masks[:, 0] = True
    mover = np.zeros((n, h, w), bool)
    mover[..., : w // 2] = True
    geo = object()  # handed from the prepare stage to the check untouched
    monkeypatch.setattr(api, "prepare_flow_and_masks", lambda p, *a, **k: (p, self_masks, True, geo))
    checked, passes = [], []
    monkeypatch.setattr(background, "check_background",
                        lambda *a: checked.append(a[-1]) or background.BackgroundCheck(True, 1.0, 9, mover))
    real = api._solve_pass
    monkeypatch.setattr(api, "_solve_pass", lambda run, start, masks, *a: passes.append(
        (start.params().poses, masks.copy())) or real(run, start, masks, *a))
    cfg = AlignConfig(chunk_size=4, temporal_smoothing_weight=0.0)
    res = api.global_align(pairs, cfg, solver=LMSolver(LMConfig(max_iters=1)), init_params=exact, clean=False,
                           progress=False)
    assert checked == [geo] and {"background", "background_solve"} <= set(res.timings)
    assert len(passes) == 3 and len(res.history.solutions) == 3  # first solve, background solve, re-solve
    np.testing.assert_array_equal(passes[0][1], self_masks)
    np.testing.assert_array_equal(passes[1][1], self_masks | mover)
    np.testing.assert_array_equal(passes[1][0], passes[0][0])  # from the init again, not from the first solve
    assert np.all(passes[2][1] >= (self_masks | mover))  # the update ORs the mover into the self masks
    np.testing.assert_array_equal(res.dynamic_masks, passes[2][1])
    np.testing.assert_array_equal(res.init_dynamic_masks, self_masks)
