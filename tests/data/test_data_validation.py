"""Mask-validation scene generator: a fixed design and split, deterministic renders, mover coverage."""

import numpy as np

from monst3r_jax.data import validation as val


def test_design_and_split_are_fixed_and_balanced():
    recipes = [val.recipe(k) for k in range(val.N_SCENES)]
    assert val.N_SCENES >= 20 and len(set(recipes)) == val.N_SCENES
    halves = {h: [k for k in range(val.N_SCENES) if val.split(k) == h] for h in ("tune", "held")}
    assert len(halves["tune"]) == len(halves["held"]) == val.N_SCENES // 2
    for h in halves.values():  # every camera motion in both halves, twice
        cams = [val.recipe(k)[0] for k in h]
        assert sorted(cams) == sorted(val.CAMERAS * 2)
    assert {val.recipe(k)[1] for k in range(val.N_SCENES)} == set(val.MOVERS)
    assert [val.split(k) for k in range(val.N_SCENES)] == [val.split(k) for k in range(val.N_SCENES)]


def test_extra_tuning_scenes_leave_the_split_unchanged():
    """The 20-scene split is pinned; the extra scenes are large movers, all tuning, under the four camera motions
    that the 20-scene tuning half has no large mover for."""
    assert [k for k in range(val.N_SCENES) if val.split(k) == "tune"] == [1, 2, 5, 9, 10, 11, 12, 13, 18, 19]
    extra = range(val.N_SCENES, val.N_ALL)
    assert all(val.split(k) == "tune" and val.recipe(k)[1] == "large" for k in extra)
    tune_large = {val.recipe(k)[0] for k in range(val.N_ALL) if val.split(k) == "tune" and val.recipe(k)[1] == "large"}
    assert tune_large == set(val.CAMERAS)


def _tiny(k):
    return val.make_validation_scene(k, n_frames=4, H=36, W=64, ss=1)


def test_render_is_deterministic():
    a, b = _tiny(9), _tiny(9)  # 'several': three movers
    for key in ("rgb", "depth", "dynamic_mask", "c2w", "K"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert len(a.spec.movers) == 3 and a.dynamic_mask.any(axis=(1, 2)).all()
    assert np.all(a.depth > 0) and np.isfinite(a.depth).all()


def test_coverage_of_small_and_large_movers_is_in_range():
    by_type = {val.recipe(k)[1]: k for k in range(val.N_SCENES)}
    small = _tiny(by_type["small"]).dynamic_mask.mean()
    large = _tiny(by_type["large"]).dynamic_mask.mean()
    assert val.SMALL_COVERAGE[0] <= small <= val.SMALL_COVERAGE[1], small
    assert val.LARGE_COVERAGE[0] <= large <= val.LARGE_COVERAGE[1], large
