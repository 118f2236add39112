"""The Schur-complement LM step equals the dense damped Gauss-Newton step of the same IRLS model.

Reference (float64, written independently of lm_blocks/lm_schur): the full residual vector of the
official objective (H5's geometry: depth_to_points, transform_points, pair_transforms, ego_flow) as a
function of the full tangent vector z = (log-depth increments, camera increments) through ``retract``,
IRLS weights at z = 0, J = jax.jacfwd over all N H W + K unknowns, (J^T J + lam D) dz = -J^T r with
D = diag(J^T J) (+ the solver's documented 1e-6 mean-diagonal floor on the cameras), gauge columns removed.
Also: the reference gradient equals A x grad of H5's objective (same objective), and the IRLS model value
equals A x the objective.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64
from lm_synth import perturb, problem

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.hold import Hold
from monst3r_jax.align.lm_blocks import build_tables, decode, n_cams, retract
from monst3r_jax.align.lm_flow import FlowLin
from monst3r_jax.align.lm_schur import StepOptions, lm_direction
from monst3r_jax.align.objective import make_align_data, objective
from monst3r_jax.align.params import cam_to_world, intrinsics, pair_transforms, principal_point
from monst3r_jax.geometry.camera import depth_to_points, transform_points
from monst3r_jax.geometry.egoflow import ego_flow

CFG = AlignConfig(chunk_size=4, temporal_smoothing_weight=0.05, flow_loss_weight=0.02, flow_loss_thre=0.0)
EPS = 1e-6


def _residuals(z, params, data, fixed):
    n, h, w = params.log_depth.shape
    npix = n * h * w
    p = retract(params, z[npix:], z[:npix].reshape(n, h, w), fixed)
    c2w, K = cam_to_world(p), intrinsics(p)
    depth = jnp.exp(p.log_depth)
    pp = jnp.broadcast_to(principal_point((h, w), depth.dtype), (n, 2))
    world = transform_points(c2w, depth_to_points(depth, K[:, 0, 0], pp))
    e = p.pw_poses.shape[0]
    P = pair_transforms(p)
    ei, ej = data.ei[:e], data.ej[:e]
    ri = world[ei] - transform_points(P, data.pred_i[:e])
    rj = world[ej] - transform_points(P, data.pred_j[:e])
    fi = ego_flow(depth[ei], K[ei], K[ej], c2w[ei], c2w[ej]) * data.static[ei][:, None] - data.flow_ij[:e]
    fj = ego_flow(depth[ej], K[ej], K[ei], c2w[ej], c2w[ei]) * data.static[ej][:, None] - data.flow_ji[:e]
    R0, R1, t0, t1 = c2w[:-1, :3, :3], c2w[1:, :3, :3], c2w[:-1, :3, 3], c2w[1:, :3, 3]
    rr = (jnp.swapaxes(R0, 1, 2) @ R1 - jnp.eye(3)).reshape(-1, 9)
    rt = jnp.einsum("nji,nj->ni", R0, t1 - t0)
    return ri, rj, fi, fj, rr, rt


def _weights(res, data, kept, A):
    ri, rj, fi, fj, rr, rt = res
    e = ri.shape[0]
    wa = jnp.log(data.conf_i[:e]) / jnp.maximum(jnp.linalg.norm(ri, axis=-1), EPS)
    wb = jnp.log(data.conf_j[:e]) / jnp.maximum(jnp.linalg.norm(rj, axis=-1), EPS)

    def hub(d, cnt):
        ad = jnp.abs(d)
        loss = jnp.where(ad < 1, 0.5 * d * d, ad - 0.5)
        return jnp.where(ad < 1, 1.0, 1.0 / ad) * (loss < CFG.pxl_thre) * A * CFG.flow_loss_weight / cnt

    wt = A * CFG.temporal_smoothing_weight
    return (wa, wb, hub(fi, kept[0]), hub(fj, kept[1]),
            wt / jnp.maximum(jnp.linalg.norm(rr, axis=-1), EPS),
            wt * CFG.translation_weight / jnp.maximum(jnp.linalg.norm(rt, axis=-1), EPS))


def _weighted(z, params, data, fixed, wts):
    res = _residuals(z, params, data, fixed)
    out = []
    for r, wv, vec in zip(res, wts, (True, True, False, False, True, True)):
        out.append((jnp.sqrt(wv)[..., None] * r if vec else jnp.sqrt(wv) * r).ravel())
    return jnp.concatenate(out)


@pytest.mark.slow
def test_schur_step_equals_dense_gauss_newton():
    pairs, exact, _ = problem(frames=(0, 3, 6), stride=24, noise=1.0, flow_noise=1.5)
    with enable_x64():
        data = make_align_data(pairs, CFG)
        data = jax.tree.map(lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, data)
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), perturb(exact, seed=3))
        n, h, w = params.log_depth.shape
        e = params.pw_poses.shape[0]
        K, npix = n_cams(n, e), n * h * w
        A = float(data.area)
        fixed = 1
        _, terms0 = objective(params, data, CFG, epoch=CFG.flow_start_iter)
        kept = jnp.stack([terms0["flow_kept_i"], terms0["flow_kept_j"]])  # the flow normalisers
        fl = FlowLin(scale=A * CFG.flow_loss_weight / kept, pxl_thre=CFG.pxl_thre)
        tab = build_tables(data.ei, data.ej, data.valid)
        z0 = jnp.zeros(npix + K)
        wts = _weights(_residuals(z0, params, data, fixed), data, kept, A)
        r0 = _weighted(z0, params, data, -1, wts)
        J = jax.jit(jax.jacfwd(_weighted), static_argnums=3)(z0, params, data, -1, wts)
        H, g = np.asarray(J.T @ J), np.asarray(J.T @ r0)
        # same objective: the reference gradient is A x the gradient of H5's objective
        tot, terms = objective(params, data, CFG, epoch=CFG.flow_start_iter)
        gobj = jax.jit(jax.grad(lambda z: objective(retract(params, z[npix:], z[:npix].reshape(n, h, w), -1), data,
                                                    CFG, epoch=CFG.flow_start_iter)[0]))(z0)
        np.testing.assert_allclose(g, A * np.asarray(gobj), rtol=1e-7, atol=1e-9 * np.abs(g).max())

        step = jax.jit(lm_direction, static_argnames=("opts",))

        def held(pose_fixed, depth_fixed, focal_fixed):
            h = Hold(poses=tuple(pose_fixed.tolist()), depths=tuple(depth_fixed.tolist()), focal=focal_fixed,
                     pair_scale=True)
            return h.arrays(params.pw_poses.shape[0])

        def opts(tile=None, stride=1):
            return StepOptions(w_t=CFG.temporal_smoothing_weight, tw=CFG.translation_weight, tile_pixels=tile,
                               stride=stride)
        diag = np.diag(H).copy()
        diag[npix:] += 1e-6 * np.mean(np.abs(diag[npix:]))
        p_frame = npix // n
        # (gauge frame only, whole frames) and (frozen frame: pose + depths held, focal held, row tiles)
        cases = [(np.arange(n) == fixed, np.zeros(n, bool), False, None),
                 (np.arange(n) == 1, np.arange(n) == 1, True, 2 * w)]
        for (pose_fixed, depth_fixed, focal_fixed, tile), lam in itertools.product(cases, (1e-3, 1.0)):
            free = np.ones(npix + K, bool)
            for k in np.flatnonzero(pose_fixed):
                free[npix + 6 * k: npix + 6 * k + 6] = False
            for k in np.flatnonzero(depth_fixed):
                free[k * p_frame:(k + 1) * p_frame] = False
            free[npix + 6 * n] &= not focal_fixed
            free[npix + 6 * n + 1 + 6] = False  # sigma_0
            free[:npix] &= np.diag(H)[:npix] > 0
            dc, dl, pred, value = step(params, decode(params), data, tab, fl, lam, EPS,
                                       held(pose_fixed, depth_fixed, focal_fixed), opts=opts(tile))
            # same objective: the IRLS model value at the iterate is A x H5's objective
            np.testing.assert_allclose(float(value), A * float(tot), rtol=1e-9)
            Hf = H[np.ix_(free, free)] + lam * np.diag(diag[free])
            dz = np.zeros(npix + K)
            dz[free] = np.linalg.solve(Hf, -g[free])
            scale = np.abs(dz).max()
            np.testing.assert_allclose(np.asarray(dc), dz[npix:], rtol=0, atol=1e-8 * scale)
            np.testing.assert_allclose(np.asarray(dl).ravel(), dz[:npix], rtol=0, atol=1e-8 * scale)
            # model decrease -(g.dz + dz.H.dz/2)
            np.testing.assert_allclose(float(pred), -(g @ dz + 0.5 * dz @ H @ dz), rtol=1e-7)

        # stride 2: the camera Hessian from the pixels of every 2nd row and column (x ratio), everything else
        # exact. Reference: the Schur complement of the dense Hessian of those pixels' residuals (x ratio, the
        # temporal rows as they are), the exact reduced gradient, the exact back-substitution and model decrease.
        ys, xs = np.meshgrid(np.arange(h) % 2 == 0, np.arange(w) % 2 == 0, indexing="ij")
        on = ys & xs
        ratio = on.size / on.sum()
        e_, t_ = params.pw_poses.shape[0], n - 1
        pix = np.where(on, ratio, 0.0)
        rw = np.concatenate([np.broadcast_to(pix[None, :, :, None], (e_, h, w, 3)).ravel()] * 2
                            + [np.broadcast_to(pix[None, None], (e_, 2, h, w)).ravel()] * 2
                            + [np.ones(t_ * 9), np.ones(t_ * 3)])
        Hs = np.asarray(J.T @ (rw[:, None] * J))
        lam = 1e-2
        pose_fixed = np.arange(n) == fixed
        free = np.ones(npix + K, bool)
        free[npix + 6 * fixed: npix + 6 * fixed + 6] = False
        free[npix + 6 * n + 1 + 6] = False
        free[:npix] &= np.diag(H)[:npix] > 0
        dc, dl, pred, _ = step(params, decode(params), data, tab, fl, lam, EPS,
                               held(pose_fixed, np.zeros(n, bool), False), opts=opts(stride=2))
        d_idx = np.flatnonzero(free[:npix])
        c_idx = npix + np.flatnonzero(free[npix:])
        s_idx = d_idx[on.ravel()[d_idx % p_frame]]  # the Hessian pixels
        hdd = np.diag(H)[d_idx] * (1 + lam)
        g_red = g[c_idx] - H[np.ix_(c_idx, d_idx)] @ (g[d_idx] / hdd)
        dcs = np.diag(Hs)[npix:].copy()
        dcs += 1e-6 * np.mean(np.abs(dcs))
        S = (Hs[np.ix_(c_idx, c_idx)] + lam * np.diag(dcs[c_idx - npix])
             - Hs[np.ix_(c_idx, s_idx)] @ (Hs[np.ix_(s_idx, c_idx)] / (np.diag(Hs)[s_idx] * (1 + lam))[:, None]))
        dz = np.zeros(npix + K)
        dz[c_idx] = np.linalg.solve(S, -g_red)
        dz[d_idx] = -(g[d_idx] + H[np.ix_(d_idx, c_idx)] @ dz[c_idx]) / hdd
        scale = np.abs(dz).max()
        np.testing.assert_allclose(np.asarray(dc), dz[npix:], rtol=0, atol=1e-8 * scale)
        np.testing.assert_allclose(np.asarray(dl).ravel(), dz[:npix], rtol=0, atol=1e-8 * scale)
        np.testing.assert_allclose(float(pred), -(g @ dz + 0.5 * dz @ H @ dz), rtol=1e-7)
        # an inexact step, but a descent direction with a positive model decrease
        assert g @ dz < 0 and float(pred) > 0
