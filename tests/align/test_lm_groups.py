"""Occurrence groups of the LM step (`lm_blocks.occurrence_groups`, ``lm_direction(groups=...)``).

The grouped step scans frames with fewer pairs using fewer occurrence slots; the padding slots it skips
contribute exactly zero, so in float64 the step must equal the one-scan step to round-off."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import enable_x64
from lm_synth import perturb, problem

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.hold import Hold
from monst3r_jax.align.lm_blocks import build_tables, decode, occurrence_groups
from monst3r_jax.align.lm_flow import FlowLin
from monst3r_jax.align.lm_schur import StepOptions, lm_direction
from monst3r_jax.align.objective import make_align_data, objective

CFG = AlignConfig(chunk_size=4, temporal_smoothing_weight=0.05, flow_loss_weight=0.02, flow_loss_thre=0.0)


def _window_edges(n, k):
    """Both directions of every pair at most k frames apart (a non-cyclic sliding window)."""
    return np.array([(i, j) for i in range(n) for j in range(n) if i != j and abs(i - j) <= k], np.int32)


def test_groups_partition_the_frames_by_occurrence_count():
    n = 24
    e = _window_edges(n, 5)  # counts 2 * (number of neighbours within 5): 10 at the ends, 20 in the middle
    count = np.bincount(e.ravel(), minlength=n)
    tab = build_tables(e[:, 0], e[:, 1], np.ones(len(e), bool))
    assert occurrence_groups(tab, max_groups=1) is None
    for g in (2, 3):
        groups = occurrence_groups(tab, max_groups=g, min_gain=0.0)
        assert len(groups) == g
        frames = np.concatenate([np.asarray(f) for _, _, f in groups])
        assert sorted(frames.tolist()) == list(range(n))  # each frame exactly once
        for d, u, f in groups:
            assert d == count[list(f)].max()  # slots: the group's largest count, nothing more
            assert u == d // 2  # symmetric edge set: each other frame twice
        assert [d for d, _, _ in groups] == sorted(d for d, _, _ in groups)
    # cost frames x D^2 (8376 for this split; 8448 and 8576 for cuts at 16 and 12)
    two = occurrence_groups(tab, max_groups=2)
    assert [d for d, _, _ in two] == [14, 20]
    assert two[0][2] == (0, 1, 2, 21, 22, 23)  # counts 10, 12, 14 at each end
    # a complete graph: every frame has the same count, nothing to group
    full = _window_edges(6, 6)
    assert occurrence_groups(build_tables(full[:, 0], full[:, 1], np.ones(len(full), bool)), max_groups=3) is None


def test_grouped_step_equals_one_scan_step():
    pairs, exact, _ = problem(frames=(0, 2, 4, 6, 8), stride=24, noise=1.0, flow_noise=1.5)
    keep = np.abs(pairs.edges[:, 0] - pairs.edges[:, 1]) <= 2  # frame counts 4, 6, 8, 6, 4
    sub = {f.name: getattr(pairs, f.name) for f in dataclasses.fields(pairs)}
    for name in ("edges", "pts1", "conf1", "pts2", "conf2", "flow_ij", "flow_ji"):
        sub[name] = sub[name][keep]
    pairs = dataclasses.replace(pairs, **sub)
    with enable_x64():
        data = make_align_data(pairs, CFG)
        data = jax.tree.map(lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, data)
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), perturb(exact, seed=3))
        params = params._replace(pw_poses=params.pw_poses[np.flatnonzero(keep)])
        n, _, w = params.log_depth.shape
        _, terms = objective(params, data, CFG, epoch=CFG.flow_start_iter)
        kept = jnp.stack([terms["flow_kept_i"], terms["flow_kept_j"]])
        fl = FlowLin(scale=float(data.area) * CFG.flow_loss_weight / kept, pxl_thre=CFG.pxl_thre)
        tab = build_tables(data.ei, data.ej, data.valid)
        groups = occurrence_groups(tab, max_groups=3, min_gain=0.0)
        assert [d for d, _, _ in groups] == [4, 6, 8]
        step = jax.jit(lm_direction, static_argnames=("opts",))
        # row bands (3 per frame: the bands of the groups are put back in frame order) and a frozen frame
        for tile, depth_fixed in ((2 * w, np.arange(n) == 1),):
            held = Hold(poses=tuple((np.arange(n) == 0).tolist()), depths=tuple(depth_fixed.tolist()),
                        pair_scale=True).arrays(params.pw_poses.shape[0])
            args = (params, decode(params), data, tab, fl, 1e-2, 1e-6, held)
            opts = StepOptions(w_t=CFG.temporal_smoothing_weight, tw=CFG.translation_weight, max_dl=1.0,
                               tile_pixels=tile)
            ref = step(*args, opts=opts)
            got = step(*args, opts=dataclasses.replace(opts, groups=groups))
            scale = float(jnp.max(jnp.abs(ref[0])))
            np.testing.assert_allclose(np.asarray(got[0]), np.asarray(ref[0]), rtol=0, atol=1e-10 * scale)  # dc
            np.testing.assert_allclose(np.asarray(got[1]), np.asarray(ref[1]), rtol=0, atol=1e-10)  # dl
            np.testing.assert_allclose(float(got[2]), float(ref[2]), rtol=1e-10)  # pred
            np.testing.assert_allclose(float(got[3]), float(ref[3]), rtol=1e-10)  # value
            assert float(jnp.max(jnp.abs(ref[1]))) > 1e-3  # a real depth step was compared
