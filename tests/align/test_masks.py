"""Dynamic masks from the global solution (align/masks.py): analytic two-camera constructions and one bench IoU."""

import numpy as np
import pytest
from conftest import shared_path

from monst3r_jax.align.masks import GlobalMaskConfig, directed_maps, mask_iou, update_masks_global

H, W, F, Z, TX = 48, 64, 50.0, 5.0, 0.5
S = F * TX / Z  # static disparity: camera 1 is TX to the right of camera 0 -> static flow 0->1 is (-S, 0)
ROWS, COLS = slice(14, 30), slice(20, 36)  # the object in frame 0
CFG = GlobalMaskConfig(chunk=2)  # one compilation shared by the synthetic tests (2 frames, 1 forward edge)


def _cams(n=2):
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = TX * np.arange(n)
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    return c2w, np.broadcast_to(K, (n, 3, 3)).copy()


def _scene(d_px=0.0, depth_scale=1.0, rows=ROWS, cols=COLS):
    """Fronto-parallel wall at depth Z seen by two cameras; an object moves by d_px (x) on top of the camera
    motion (flow cue) and/or has depth_scale x its depth in frame 1 (motion along the ray: depth cue).

    The flows are exact and forward-backward consistent on the object: frame 0's object at ROWS x COLS lands
    at COLS + (d_px - S) in frame 1, whose flow there is the exact inverse.
    """
    assert float(d_px - S).is_integer()
    shift = int(d_px - S)
    fij = np.zeros((2, 2, H, W), np.float32)
    fji = np.zeros((2, 2, H, W), np.float32)
    fij[0, 0], fji[0, 0] = -S, S
    fij[0, 0][rows, cols] = -S + d_px
    cols1 = slice(cols.start + shift, cols.stop + shift)
    fji[0, 0][rows, cols1] = S - d_px
    D = np.full((2, H, W), Z, np.float32)
    D[1][rows, cols1] = Z * depth_scale
    obj = np.zeros((2, H, W), bool)
    obj[0][rows, cols] = True
    obj[1][rows, cols1] = True
    # symmetrised layout: edge 1 = (1, 0), flows swapped
    fij[1], fji[1] = fji[0], fij[0]
    return D, fij, fji, np.array([[0, 1], [1, 0]]), obj


def _far_from(obj, r=3):
    from scipy import ndimage

    return ~ndimage.binary_dilation(obj, iterations=r)


def test_flow_cue_flags_the_moving_object():
    c2w, K = _cams()
    D, fij, fji, edges, obj = _scene(d_px=6.0)  # 6 px of object motion > alpha * 0.5 px floor = 2 px
    g = update_masks_global(c2w, K, D, fij, fji, edges, cfg=CFG)
    for n in range(2):
        # corners of the square are lost to the 5x5 majority filter, so not exactly 1
        assert mask_iou(g.global_masks[n], obj[n]) > 0.9, n
        assert not g.global_masks[n][_far_from(obj[n])].any(), n
    # validity of frame 0, exactly: object pixels land on the object (consistent backward flow); static pixels
    # land S px to the left, invalid when outside (first S columns) or on the object of frame 1 (occluded)
    rr, cc = np.mgrid[0:H, 0:W]
    occluded = (rr >= ROWS.start) & (rr < ROWS.stop) & (cc - S >= COLS.start + 1) & (cc - S < COLS.stop + 1)
    expect = obj[0] | (~obj[0] & (cc >= S) & ~occluded)
    np.testing.assert_array_equal(g.n_valid[0] == 1, expect)


def test_an_object_over_half_the_valid_pixels_is_still_flagged():
    """A 40 x 40 object (52 % of frame 0, 62 % of its valid pixels; ~38 % are valid static pixels): the median
    residual is the object's own 6 px, so the median scale (every map voting) puts the threshold at 24 px and
    misses it; 3 x the 0.25 quantile is a static pixel's 0 px, floored to 0.5 px: the 2 px threshold finds it."""
    c2w, K = _cams()
    D, fij, fji, edges, obj = _scene(d_px=6.0, rows=slice(4, 44), cols=slice(16, 56))
    g = update_masks_global(c2w, K, D, fij, fji, edges, cfg=CFG)
    assert (CFG.scale_quantile, CFG.scale_ratio) == (0.25, 3.0)
    assert mask_iou(g.global_masks[0], obj[0]) > 0.9
    med_cfg = GlobalMaskConfig(chunk=2, scale_ratio=float("inf"), max_flow_scale=float("inf"), bimodal=1.0)
    median = update_masks_global(c2w, K, D, fij, fji, edges, cfg=med_cfg)
    assert not median.global_masks[0].any()


def test_a_mover_over_most_of_the_valid_pixels_is_found_by_the_lower_mode():
    """A 44 x 54 object (77 % of frame 0, ~85 % of its valid pixels) moving 6 px: the median and the 0.25 quantile
    are both the object's 6 px, so the one-mode rule's scale is 6 px > max_flow_scale and the map does not vote;
    the residuals have two modes (0 px static, 6 px object), the lower one's median 0 px is floored to 0.5 px and
    the 2 px threshold finds the object."""
    c2w, K = _cams()
    D, fij, fji, edges, obj = _scene(d_px=6.0, rows=slice(2, 46), cols=slice(4, 58))
    assert CFG.bimodal == 0.7
    g = update_masks_global(c2w, K, D, fij, fji, edges, cfg=CFG)
    assert mask_iou(g.global_masks[0], obj[0]) > 0.9
    one_mode = update_masks_global(c2w, K, D, fij, fji, edges, cfg=GlobalMaskConfig(chunk=2, bimodal=1.0))
    assert not one_mode.global_masks.any() and one_mode.n_valid.sum() == 0


def test_a_map_whose_flow_failed_does_not_vote():
    """Flows 8 px off everywhere (forward-backward consistent, like DIS dragged by a large mover): the map's flow
    scale 8 px > max_flow_scale 5 px, so no pixel counts as measured by it."""
    c2w, K = _cams()
    D, fij, fji, edges, _ = _scene(d_px=0.0)
    ok = update_masks_global(c2w, K, D, fij, fji, edges, cfg=CFG)
    g = update_masks_global(c2w, K, D, fij + np.float32(8.0) * np.array([1, 0], np.float32)[None, :, None, None],
                            fji - np.float32(8.0) * np.array([1, 0], np.float32)[None, :, None, None], edges, cfg=CFG)
    assert ok.n_valid.sum() > 0.8 * 2 * H * W and not ok.global_masks.any()
    assert g.n_valid.sum() == 0 and not g.global_masks.any()


def test_small_motion_and_static_scene_stay_static():
    c2w, K = _cams()
    D, fij, fji, edges, _ = _scene(d_px=1.0)  # 1 px < 2 px threshold
    assert not update_masks_global(c2w, K, D, fij, fji, edges, cfg=CFG).global_masks.any()


def test_depth_cue_flags_motion_along_the_ray():
    c2w, K = _cams()
    D, fij, fji, edges, obj = _scene(d_px=0.0, depth_scale=0.8)  # flow exactly rigid, depth 20 % smaller
    g = update_masks_global(c2w, K, D, fij, fji, edges, cfg=CFG)
    # |log 0.8| = 0.22 > beta * 0.005; the cue tests the depth of the *target* frame, so frame 0 sees it
    assert mask_iou(g.global_masks[0], obj[0]) > 0.9
    no_depth = GlobalMaskConfig(chunk=2, beta=0.0)
    assert not update_masks_global(c2w, K, D, fij, fji, edges, cfg=no_depth).global_masks.any()


def test_union_with_initial_masks_and_chunking():
    c2w, K = _cams()
    D, fij, fji, edges, obj = _scene(d_px=6.0)
    init = np.zeros((2, H, W), bool)
    init[0, 40:44, 2:6] = True  # an initial blob the global test does not see
    # the pair twice (still the symmetric layout): 2 chunks of 1 edge vs 1 chunk of 2, same fractions as once
    e2 = np.array([[0, 1], [0, 1], [1, 0], [1, 0]])
    f2ij, f2ji = fij[[0, 0, 1, 1]], fji[[0, 0, 1, 1]]
    a = update_masks_global(c2w, K, D, f2ij, f2ji, e2, init_masks=init, cfg=GlobalMaskConfig(chunk=1))
    b = update_masks_global(c2w, K, D, f2ij, f2ji, e2, cfg=CFG)
    c = update_masks_global(c2w, K, D, fij, fji, edges, cfg=CFG)
    np.testing.assert_array_equal(a.masks, b.global_masks | init)
    np.testing.assert_array_equal(a.global_masks, c.global_masks)
    np.testing.assert_allclose(a.score, c.score, atol=1e-6)
    np.testing.assert_array_equal(a.n_valid, 2 * c.n_valid)
    assert a.masks[0, 40:44, 2:6].all()


def test_directed_maps_offsets():
    # symmetrised: only the first half; frame 3 only has offset-3 maps -> they are used despite max_offset 1
    e = np.array([[0, 1], [1, 2], [0, 3], [1, 0], [2, 1], [3, 0]])
    idx, ui, uj = directed_maps(e, 4, max_offset=1)
    np.testing.assert_array_equal(idx, [0, 1, 2])
    np.testing.assert_array_equal(ui, [True, True, False])  # frame 0 has an offset-1 map: skip (0, 3)
    np.testing.assert_array_equal(uj, [True, True, True])
    idx, _, _ = directed_maps(e[:3], 4, max_offset=1)  # not symmetric: every edge
    np.testing.assert_array_equal(idx, [0, 1, 2])


def test_bad_inputs():
    c2w, K = _cams()
    D, fij, fji, edges, _ = _scene(d_px=6.0)
    with pytest.raises(ValueError, match=r"flows must be \(2, 2, 48, 64\)"):
        update_masks_global(c2w, K, D, fij[:, :, :-1], fji, edges)
    with pytest.raises(ValueError, match="edge indices"):
        update_masks_global(c2w, K, D, fij, fji, edges + 1)
    with pytest.raises(ValueError, match="init_masks"):
        update_masks_global(c2w, K, D, fij, fji, edges, init_masks=np.zeros((2, H, 3), bool))
    with pytest.raises(ValueError, match="odd"):
        GlobalMaskConfig(smooth=4)
    from monst3r_jax.align.masks import robust_self_masks

    pts = np.ones((2, H, W, 3), np.float32)
    conf = np.ones((2, H, W), np.float32)
    with pytest.raises(ValueError, match="not the reverse"):  # PairViewer needs both directions of each pair
        robust_self_masks(pts, conf, pts, conf, np.array([[0, 1], [0, 1]]), fij, fji, 2)


def test_bench_iou_room_orbit_8_frames():
    """First 8 frames of room_orbit, DIS flow computed as the bench's export_pairs.py --flow does (OpenCV DIS
    medium on grey frames, rounded to float16), the official final poses / depths as the global solution.
    IoU of the global test with gt.npz: 0.661 when measured (2026-12-13); threshold 0.6 (the issue's target)."""
    cv2 = pytest.importorskip("cv2")
    scene = shared_path("bench", "scenes", "room_orbit")
    edges = np.array([e for e in np.load(scene / "pred.npz")["edges"] if max(e) < 8])
    grey = [cv2.cvtColor(cv2.imread(str(scene / "rgb" / f"{n:03d}.png")), cv2.COLOR_BGR2GRAY) for n in range(8)]
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)

    def flow(a, b):
        return np.moveaxis(dis.calc(grey[a], grey[b], None), -1, 0).astype(np.float16).astype(np.float32)

    fij = np.stack([flow(i, j) for i, j in edges])
    fji = np.stack([flow(j, i) for i, j in edges])
    off = np.load(scene / "official" / "full.npz")
    gt = np.load(scene / "gt.npz")["dynamic_mask"][:8]
    g = update_masks_global(off["final_c2w"][:8], off["final_K"][:8], off["final_depth_f16"][:8].astype(np.float32),
                            fij, fji, edges)
    iou = mask_iou(g.global_masks, gt)
    assert iou >= 0.6, iou
    assert mask_iou(off["final_dynamic_mask"][:8], gt) < 0.3  # the official masks on the same frames, for contrast


def test_opening_matches_scipy():
    from scipy import ndimage

    from monst3r_jax.align.mask_votes import _opening

    m = np.random.default_rng(0).random((2, 30, 40)) > 0.4
    m[:, 10:20, 10:25] = True
    st = np.ones((3, 3))
    # erosion with the outside as foreground, dilation with the outside as background
    ref = np.stack([ndimage.binary_dilation(ndimage.binary_erosion(x, st, iterations=2, border_value=1), st,
                                            iterations=2, border_value=0) for x in m])
    np.testing.assert_array_equal(np.asarray(_opening(m, 2)), ref)
    np.testing.assert_array_equal(np.asarray(_opening(m, 0)), m)


@pytest.mark.slow
def test_self_masks_from_precomputed_geometry_equal_the_one_call_path():
    """global_align runs `pair_geometries` before the flows exist and passes it to `robust_self_masks`: the
    masks must be those of the one-call path, and the geometry that of `pair_viewer` (the bench pair (2, 5) of
    room_orbit in both directions, its DIS flows)."""
    from monst3r_jax.align.masks import pair_geometries, robust_self_masks
    from monst3r_jax.geometry.pair_viewer import pair_viewer

    fx = np.load(shared_path("bench", "functions.npz"))
    p1, c1, p2, c2 = fx["pv_pred1_pts"], fx["pv_pred1_conf"], fx["pv_pred2_pts"], fx["pv_pred2_conf"]
    edges = np.array([[0, 1], [1, 0]])
    fij = np.concatenate([fx["pv_flow_ij"], fx["pv_flow_ji"]])
    fji = np.concatenate([fx["pv_flow_ji"], fx["pv_flow_ij"]])
    geo = pair_geometries(p1, c1, p2, c2, edges)
    pv = pair_viewer(*(a[None] for a in (p1, c1, p2, c2)), pnp="jax")
    # a batch of 2 (the padded chunk) vs 1 vectorises the PnP's loops differently: measured 1 ulp (2e-7 on the
    # pose, 5e-7 on depths ~3), so 4 ulp of tolerance
    np.testing.assert_allclose(geo.depth_i, np.asarray(pv.depth[:, 0]), rtol=5e-7, atol=0)
    np.testing.assert_allclose(geo.c2w_j, np.asarray(pv.c2w[:, 1]), rtol=0, atol=1e-6)
    one = robust_self_masks(p1, c1, p2, c2, edges, fij, fji, 2)
    two = robust_self_masks(p1, c1, p2, c2, edges, fij, fji, 2, geometry=geo)
    np.testing.assert_array_equal(one, two)
    assert 0 < one.sum() < one.size  # something moves in this pair, not everything
    with pytest.raises(ValueError, match="geometry depths"):
        robust_self_masks(p1, c1, p2, c2, edges, fij, fji, 2, geometry=geo._replace(depth_i=geo.depth_i[:, :-1]))
