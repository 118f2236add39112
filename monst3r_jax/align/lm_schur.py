"""Damped Gauss-Newton (LM) step of the IRLS model with the depths eliminated by a Schur complement.

Full system, unknowns = depths (N P, diagonal block ``Hdd``) and cameras c (K = 6N + 1 + 7E):

    [Hdd  Hdc] [dl]     [gd]            Hdd + lam diag(Hdd),  Hcc + lam diag(Hcc)   (Marquardt damping)
    [Hcd  Hcc] [dc] = - [gc]

``S = Hcc - Hcd Hdd^-1 Hdc`` is accumulated frame by frame (``lax.scan`` over frames: the per-frame cross
block B_n (P, Kn) against the frame's local camera slots is built, reduced to B_n^T Hdd^-1 B_n and
scattered; nothing larger than one frame's occurrences is alive), then the raw log-scale coordinates are
applied (T = diag(I, P), P = I - 11^T/E on the sigma entries), the held coordinates (`hold.Hold`: the gauge
and any held values) are removed, and
the dense K x K system is solved by Cholesky. A second scan back-substitutes the depths.

Default (``stride`` 2, `lm.LMConfig.hessian_stride`): S and the camera blocks come from every 2nd pixel row
and column, the gradient, the reduced gradient (from depth-corrected residual moments) and the back-
substitution from every pixel, and the model decrease of the step is computed exactly (matrix-free): a
subsampled-Hessian inexact-Newton step with the full problem's fixed point.

Cost (XLA:CPU is memory-bound here): no (D, P, 3, 14) Jacobian is ever formed. Alignment camera blocks come
from (D, 10, 10) weighted feature moments (the Jacobian is linear in (a, dphi, b, 1), ``ALIGN_C``), the
depth-camera cross terms in closed form; the flow Jacobian has only 7 independent rows per pixel
(``FlowTerms.E`` expands them); the other-frame pose slots are shared between the two directed edges
of a frame pair (``Tables.uo``); all per-pixel arrays are pixel-last, so contractions over P are GEMMs.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.hold import Held
from monst3r_jax.align.lm_blocks import (
    ALIGN_C,
    ALIGN_CC,
    LinState,
    Tables,
    align_lin,
    cross3,
    dot3,
    n_cams,
    row_tile,
    temporal_blocks,
)
from monst3r_jax.align.lm_flow import FlowLin, flow_blocks, flow_expansion, flow_grad7, flow_rows
from monst3r_jax.align.objective import AlignData
from monst3r_jax.jit import materialize


def subsample(x, w: int, s: int):
    """(..., P) -> (..., P_s): the pixels of every s-th row and column of a row band of width w (P = rows w)."""
    if s == 1:
        return x
    lead, p = x.shape[:-1], x.shape[-1]
    return x.reshape(lead + (p // w, w))[..., ::s, ::s].reshape(lead + (-1,))


def _depth_terms(al, ft):
    """(Hdd, gd) (P,) each: the per-pixel log-depth diagonal and gradient of the alignment and (ft) flow terms."""
    Hdd = jnp.sum(al.w, 0) * jnp.sum(al.a * al.a, 0)
    gd = jnp.sum(al.w * jnp.sum(al.r * al.a[None], 1), 0)
    if ft is not None:
        Hdd = Hdd + jnp.sum(ft.w * ft.Jd * ft.Jd, (0, 1))
        gd = gd + jnp.sum(ft.w * ft.Jd * ft.d, (0, 1))
    return Hdd, gd


def _frame_flow(n, ft, fl: FlowLin, tab: Tables, x, sub, ratio, ps: int, pose_n, fi: int, o, dt):
    """The flow term's share of `_frame_system`: ((camera block, gradient, reduced gradient, idx), own-slot
    cross rows (7, P_s), other-pose cross columns (6U, P_s), their indices (6U,), model value)."""
    d_ = ft.w.shape[0]
    wd = ft.w * ft.d
    wdr = ft.w * (ft.d - ft.Jd * x)
    g7 = jnp.einsum("dai,dik->dka", ft.E, flow_grad7(ft.fac, ((wd[:, 0], wd[:, 1]), (wdr[:, 0], wdr[:, 1]))))
    J7 = materialize(flow_rows(ft.fac, sub), jnp.asarray(n) >= 0)  # (D, 7, 2 P_s): one buffer, 3 consumers
    H7 = jnp.einsum("dip,djp->dij", J7 * sub(ft.w).reshape(d_, 1, -1), J7) * ratio
    Hb = jnp.einsum("dai,dij,dbj->dab", ft.E, H7, ft.E)
    # sum over the two flow components as two lane slices (a size-2 middle-axis reduction is slow)
    wjd = sub(ft.w * ft.Jd)
    h7 = J7[..., :ps] * wjd[:, None, 0] + J7[..., ps:] * wjd[:, None, 1]  # (D, 7, P_s)
    hf = jnp.concatenate([h7[:, :6], jnp.einsum("dai,dip->dap", ft.E[:, 6:], h7)], 1)  # (D, 13, P_s)
    oth = 6 * o[:, None] + jnp.arange(6)  # (D, 6)
    ib = jnp.concatenate([jnp.broadcast_to(pose_n, (d_, 6)), oth, jnp.full((d_, 1), fi)], -1)
    own = jnp.concatenate([jnp.sum(hf[:, :6], 0), jnp.sum(hf[:, 12:], 0)], 0)
    u_ = tab.uo.shape[1]
    onehot = (tab.slot[n][None, :] == jnp.arange(u_)[:, None]).astype(dt)  # (U, D)
    col = jnp.einsum("ud,dkp->ukp", onehot, hf[:, 6:12]).reshape(-1, ps)
    ibx = (6 * tab.uo[n][:, None] + jnp.arange(6)).reshape(-1)
    value = jnp.sum(ft.loss * fl.scale[tab.v[n]][:, None, None])
    return (Hb, g7[:, 0], g7[:, 1], ib), own, col, ibx, value


def _frame_system(n, ld, st: LinState, data: AlignData, tab: Tables, fl: FlowLin | None, eps, inv_hdd, rows=None,
                  stride: int = 1):
    """Per-frame pieces of the reduced camera system: camera blocks [(H blocks, gradient, reduced gradient,
    idx)], B^T (Kn, P_s) and its per-pixel weights (P_s,) for the Schur product, idxB (Kn,), model value
    (IRLS objective x A at the current iterate).

    The reduced gradient g_c - Hcd Hdd^-1 g_d equals J_c^T W (r - J_d x) with x = Hdd^-1 g_d per pixel: the
    camera gradient of the residuals after the depth-only step, from the same moments as the gradient (no
    cross block needed). The camera Hessian (camera blocks and the Schur product) is taken over the pixels of
    every ``stride``-th row and column (P_s = P / stride^2, scaled by P / P_s): an inexact-Newton step whose
    gradient stays exact, so the LM fixed point is unchanged (see `lm_direction`).

    Alignment camera blocks from the (D, 10, 10) weighted moments of the features f = (a, dphi, b, 1)
    (the Jacobian is linear in f, ``ALIGN_C``); depth-camera cross terms in closed form; flow blocks as
    plain contractions over the pixels (all arrays pixel-last so XLA:CPU emits GEMMs over P)."""
    N = st.R.shape[0]
    e, o = tab.e[n], tab.o[n]
    fi = 6 * N
    dt = ld.dtype
    wimg = data.pred_i.shape[2]

    def sub(x):
        return subsample(x, wimg, stride)

    pose_n = 6 * n + jnp.arange(6)
    pair_idx = 6 * N + 1 + 7 * e[:, None] + jnp.arange(7)  # (D, 7)
    al = align_lin(n, ld, st, data, tab, eps, rows)
    d_, p_ = al.w.shape
    wsum = jnp.sum(al.w, 0)  # (P,)
    ft = None if fl is None else flow_blocks(n, ld, st, data, tab, fl, rows=rows)
    Hdd, gd = _depth_terms(al, ft)
    inv = inv_hdd(Hdd)  # (P,) damped; 0 where a depth is not eliminated
    x = inv * gd  # minus the depth-only step
    rr = jnp.concatenate([al.r, al.r - al.a[None] * x], 1)  # (D, 6, P) residuals before / after the depth step
    a_s, phi_s, b_s, w_s = sub(al.a), sub(al.phi), sub(al.b), sub(al.w)
    ps = w_s.shape[-1]
    ratio = p_ / ps

    # gradient moments over every pixel, without the D-fold broadcasts of a and dphi
    U = al.w[:, None] * rr
    shared = jnp.concatenate([al.a, al.phi, jnp.ones((1, p_), dt)], 0)  # (7, P)
    G7 = jnp.einsum("kp,dlp->dkl", shared, U)  # (D, 7, 6)
    G = jnp.concatenate([G7[:, :6], jnp.einsum("dkp,dlp->dkl", al.b, U), G7[:, 6:]], 1)  # (D, 10, 6)
    # Hessian moments on the Hessian pixels, f = (a, dphi, b, 1)
    Fs = jnp.concatenate([jnp.broadcast_to(a_s[None], (d_, 3, ps)), jnp.broadcast_to(phi_s[None], (d_, 3, ps)), b_s,
                          jnp.ones((d_, 1, ps), dt)], 1)  # (D, 10, P_s)
    M = jnp.einsum("dkp,dlp->dkl", Fs * w_s[:, None], Fs)  # (D, 10, 10)
    C = jnp.asarray(ALIGN_C.reshape(30, 14), dt)
    Hc = [(M.reshape(d_, 100) @ jnp.asarray(ALIGN_CC, dt)).reshape(d_, 14, 14) * ratio]
    gc = [G[..., :3].reshape(d_, 30) @ C]
    gr = [G[..., 3:].reshape(d_, 30) @ C]
    own_idx = jnp.concatenate([pose_n, jnp.array([fi])])
    idx = [jnp.concatenate([jnp.broadcast_to(own_idx, (d_, 7)), pair_idx], -1)]
    # the cross block, on the Hessian pixels
    A = tuple(a_s[i][None] for i in range(3))
    B3 = tuple(b_s[:, i] for i in range(3))
    # a^T J: zero on dtheta_n ([a]x a = 0), a on dt_n, a.dphi on dphi; a x b, -a, -a.b on the pair
    own = sub(wsum) * jnp.concatenate([jnp.zeros((3, ps), dt), a_s, jnp.sum(a_s * phi_s, 0, keepdims=True)], 0)
    ab = cross3(A, B3)
    cols = [(w_s[:, None] * jnp.stack([ab[0], ab[1], ab[2], -jnp.broadcast_to(A[0], ab[0].shape),
                                       -jnp.broadcast_to(A[1], ab[0].shape), -jnp.broadcast_to(A[2], ab[0].shape),
                                       -dot3(A, B3)], 1)).reshape(-1, ps)]
    idxB = [own_idx, pair_idx.reshape(-1)]
    value = jnp.sum(al.val)
    if ft is not None:
        (hb, g0, g1, ib), own_f, col, ibx, val = _frame_flow(n, ft, fl, tab, x, sub, ratio, ps, pose_n, fi, o, dt)
        Hc.append(hb)
        gc.append(g0)
        gr.append(g1)
        idx.append(ib)
        own = own + own_f
        cols.append(col)
        idxB.append(ibx)
        value = value + val
    Bt = jnp.concatenate([own] + cols, 0)
    return list(zip(Hc, gc, gr, idx)), Bt, sub(inv) * ratio, jnp.concatenate(idxB), value


def _frame_backsub(n, ld, st: LinState, data: AlignData, tab: Tables, fl: FlowLin | None, eps, dc_eff, rows=None):
    """Hdd (P,), gd (P,), B_n dc (P,) and sum_k w_k (J_c,k dc)^2 (P,) over the frame's residuals k, computed
    matrix-free (J v in closed form): the depth back-substitution and the exact model decrease of the step."""
    N = st.R.shape[0]
    e, o = tab.e[n], tab.o[n]
    fi = 6 * N
    pose_n = 6 * n + jnp.arange(6)
    al = align_lin(n, ld, st, data, tab, eps, rows)
    d_ = e.shape[0]
    own_idx = jnp.concatenate([pose_n, jnp.array([fi])])
    ia = jnp.concatenate([jnp.broadcast_to(own_idx, (d_, 7)), 6 * N + 1 + 7 * e[:, None] + jnp.arange(7)], -1)
    v = dc_eff[ia]  # (D, 14)
    A = tuple(al.a[i][None] for i in range(3))
    B3 = tuple(al.b[:, i] for i in range(3))
    th, om = tuple(v[:, i, None] for i in range(3)), tuple(v[:, 7 + i, None] for i in range(3))
    txo, bxo = cross3(th, A), cross3(B3, om)
    # J v = dtheta x a + dt + dphi_vec dphi + b x domega - dtau - b dsig
    Jv = [txo[i] + v[:, 3 + i, None] + al.phi[i][None] * v[:, 6, None] + bxo[i] - v[:, 10 + i, None]
          - B3[i] * v[:, 13, None] for i in range(3)]
    bdc = jnp.sum(al.w * dot3(A, Jv), 0)
    jj = jnp.sum(al.w * dot3(Jv, Jv), 0)
    ft = None
    if fl is not None:
        i_f = jnp.concatenate([jnp.broadcast_to(pose_n, (d_, 6)), 6 * o[:, None] + jnp.arange(6),
                               jnp.full((d_, 1), fi)], -1)
        v7 = jnp.einsum("dai,da->di", flow_expansion(n, st, tab), dc_eff[i_f])  # (D, 7)
        ft = flow_blocks(n, ld, st, data, tab, fl, v7=v7, rows=rows)
    Hdd, gd = _depth_terms(al, ft)
    if ft is not None:
        Jcv = ft.Jv  # (D, 2, P) = J7 v7
        bdc = bdc + jnp.sum(ft.w * ft.Jd * Jcv, (0, 1))
        jj = jj + jnp.sum(ft.w * Jcv * Jcv, (0, 1))
    return Hdd, gd, bdc, jj


def _scatter(M, gs, blocks):
    """Adds the blocks (H, g_1 .. g_k, idx) into M (K, K) and the k vectors gs."""
    for Hb, *gb, ib in blocks:
        M = M.at[ib[..., :, None], ib[..., None, :]].add(Hb)
        gs = tuple(g.at[ib].add(b) for g, b in zip(gs, gb, strict=True))
    return M, gs


def _inv_damped(Hdd, lam):
    pos = Hdd > 0
    return jnp.where(pos, 1.0 / jnp.where(pos, Hdd * (1.0 + lam), 1.0), 0.0)


def _scan_plan(tab: Tables, groups, N: int, h: int, w: int, tile_pixels):
    """Row bands and, per occurrence group, its slot-sliced tables and scan inputs (frame, first row, band).
    Returns (band height, bands per frame, groups, [(tables, xs)])."""
    hr = row_tile(h, w, tile_pixels)
    nt = h // hr
    if groups is None:
        groups = ((tab.e.shape[1], tab.uo.shape[1], tuple(range(N))),)
    scans = []
    for d_g, u_g, frames in groups:
        tg = tab._replace(e=tab.e[:, :d_g], v=tab.v[:, :d_g], o=tab.o[:, :d_g], ok=tab.ok[:, :d_g],
                          slot=tab.slot[:, :d_g], uo=tab.uo[:, :u_g])
        band = np.asarray([f * nt + b for f in frames for b in range(nt)], np.int32)  # (bands,) frame-major
        scans.append((tg, (jnp.asarray(band // nt), jnp.asarray((band % nt) * hr), jnp.asarray(band))))
    return hr, nt, groups, scans


def _camera_solve(Hcc, Ss, gc, gr, lam, held: Held, N: int, E: int, norm_pw_scale: bool):
    """The damped reduced camera system in raw log-scale coordinates, held coordinates removed, by Cholesky.
    Returns (dc (K,), dc through the scale projection (K,), projected gradient (K,))."""
    dt = Hcc.dtype
    sidx = 6 * N + 1 + 7 * jnp.arange(E) + 6

    def proj_vec(v):  # P on the sigma entries
        if not norm_pw_scale:
            return v
        return v.at[sidx].add(-jnp.mean(v[sidx]))

    def proj_mat(M):
        if not norm_pw_scale:
            return M
        M = M.at[:, sidx].add(-jnp.mean(M[:, sidx], 1, keepdims=True))
        return M.at[sidx, :].add(-jnp.mean(M[sidx, :], 0, keepdims=True))

    Hraw = proj_mat(Hcc)
    Dc = jnp.diagonal(Hraw)
    Dc = Dc + 1e-6 * jnp.mean(jnp.abs(Dc))
    S = proj_mat(Hcc - Ss) + jnp.diag(lam * Dc)
    g_raw = proj_vec(gc)
    rhs = proj_vec(gr)
    fixed = jnp.asarray(held.camera, bool)
    S = jnp.where(fixed[:, None] | fixed[None, :], 0.0, S) + jnp.diag(fixed.astype(dt))
    rhs = jnp.where(fixed, 0.0, rhs)
    S = 0.5 * (S + S.T)
    L = jnp.linalg.cholesky(S)
    dc = -jax.scipy.linalg.cho_solve((L, True), rhs)
    return dc, proj_vec(dc), g_raw


@dataclasses.dataclass(frozen=True)
class StepOptions:
    """The static part of `lm_direction` (hashable): weights and the shape of the scans.

    ``w_t`` / ``tw``: temporal smoothing weight and translation weight (`AlignConfig`); ``max_dl``,
    ``tile_pixels``, ``norm_pw_scale``, ``groups``, ``stride``: see `lm_direction`."""

    w_t: float
    tw: float
    max_dl: float | None = None
    tile_pixels: int | None = None
    norm_pw_scale: bool = True
    groups: tuple | None = None
    stride: int = 1


def lm_direction(params, st: LinState, data: AlignData, tab: Tables, fl: FlowLin | None, lam, eps, held: Held,
                 opts: StepOptions):
    """Solve the damped IRLS-GN system. Returns (dc_raw (K,), dl (N,H,W), pred (model decrease x A),
    value (IRLS model value x A at the current iterate)).

    ``held`` (`hold.Held`): held poses (N,), held depths (N,: not eliminated, dl = 0) and held camera-vector
    entries (K,) of one `hold.Hold` (gauge and held values). ``opts`` (`StepOptions`, static): the rest.
    ``max_dl``: per-pixel trust region on the back-substituted log-depth step (|dl| clipped): outlier pixels
    (residual >> depth) get log-depth steps no camera damping fixes; clipping keeps the rest acceptable.
    ``norm_pw_scale`` (as in `decode`): the common raw log-scale shift is projected out (`Hold` holds sigma_0).

    ``tile_pixels``: both scans run over (frame, row band) with at most this many pixels per band (the result
    does not depend on it); it bounds the live per-pixel temporaries. None = whole frames.

    ``groups`` (`occurrence_groups`): frames scanned together with only the occurrence slots they need (the
    same step up to float summation order); None = one scan over every frame with D slots.

    ``stride``: the camera Hessian (camera blocks and the Schur product) from the pixels of every stride-th
    row and column, scaled by the pixel ratio; gradient, reduced gradient and back-substitution stay exact:
    an inexact-Newton step with the full problem's fixed point, and ``pred`` the exact model decrease of the
    step taken (matrix-free), so the accept / damping logic sees the true model."""
    N, h, w = params.log_depth.shape
    E = params.pw_poses.shape[0]
    K = n_cams(N, E)
    dt = params.log_depth.dtype
    hr, nt, groups, scans = _scan_plan(tab, opts.groups, N, h, w, opts.tile_pixels)
    ld = params.log_depth.reshape(N * nt, hr * w)  # row bands of each frame, frame-major
    A = data.area.astype(dt)
    dfix = jnp.asarray(held.depth, bool)

    def inv_hdd(Hdd, n):  # frozen depths: nothing to eliminate
        return jnp.where(dfix[n], 0.0, _inv_damped(Hdd, lam))

    def body(tg, carry, x):
        Hcc, gc, gr, Ss, val = carry
        n, r, k = x
        blocks, Bt, wB, idxB, v = _frame_system(n, ld[k], st, data, tg, fl, eps,
                                                functools.partial(inv_hdd, n=n), (r, hr), opts.stride)
        Hcc, (gc, gr) = _scatter(Hcc, (gc, gr), blocks)
        Ss = Ss.at[idxB[:, None], idxB[None, :]].add((Bt * wB[None]) @ Bt.T)
        return (Hcc, gc, gr, Ss, val + v), None

    z = jnp.zeros((K, K), dt)
    zk = jnp.zeros((K,), dt)
    carry = (z, zk, zk, z, jnp.zeros((), dt))
    for tg, xs in scans:
        carry, _ = jax.lax.scan(functools.partial(body, tg), carry, xs)
    Hcc, gc, gr, Ss, value = carry
    Ht, gt, vt = temporal_blocks(st, A * opts.w_t, opts.tw, eps)
    tidx = jnp.concatenate([6 * jnp.arange(N - 1)[:, None] + jnp.arange(6),
                            6 * jnp.arange(1, N)[:, None] + jnp.arange(6)], -1)
    Hcc, (gc, gr) = _scatter(Hcc, (gc, gr), [(Ht, gt, gt, tidx)])
    value = value + jnp.sum(vt)
    dc, dc_eff, g_raw = _camera_solve(Hcc, Ss, gc, gr, lam, held, N, E, opts.norm_pw_scale)

    def back(tg, carry, x):
        gdl, qdl = carry
        n, r, k = x
        Hdd, gd, bdc, jj = _frame_backsub(n, ld[k], st, data, tg, fl, eps, dc_eff, (r, hr))
        dl = -inv_hdd(Hdd, n) * (gd + bdc)
        if opts.max_dl is not None:
            dl = jnp.clip(dl, -opts.max_dl, opts.max_dl)
        # sum_k w_k (J_k dz)^2 over the band's residuals, dz = (dl, dc): (J_c dc)^2 + 2 dl Hdc dc + dl^2 Hdd
        return (gdl + jnp.sum(gd * dl), qdl + jnp.sum(jj + dl * (2.0 * bdc + Hdd * dl))), dl

    carry, dls = (jnp.zeros((), dt), jnp.zeros((), dt)), []
    for tg, xs in scans:
        carry, dl_g = jax.lax.scan(functools.partial(back, tg), carry, xs)
        dls.append(dl_g)
    gdl, qdl = carry
    dl = dls[0]
    if len(dls) > 1:  # the groups' bands back in frame-major order (a static permutation)
        order = np.argsort([f * nt + b for _, _, frames in groups for f in frames for b in range(nt)])
        dl = jnp.concatenate(dls)[order]
    # the model decrease -(g.dz + dz.H.dz / 2) of the step taken (exact also for an inexact camera solve or
    # clipped depth steps); the temporal term is the only camera-only residual
    vt_ = dc_eff[tidx]  # (N - 1, 12)
    qt = jnp.sum(jnp.einsum("ti,tij,tj->t", vt_, Ht, vt_))
    pred = -(jnp.dot(g_raw, dc) + gdl + 0.5 * (qdl + qt))
    return dc, dl.reshape(N, h, w), pred, value
