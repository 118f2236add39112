"""Damped Gauss-Newton (LM) step of the IRLS model with the depths eliminated by a Schur complement.

Full system, unknowns = depths (N P, diagonal block ``Hdd``) and cameras c (K = 6N + 1 + 7E):

    [Hdd  Hdc] [dl]     [gd]            Hdd + lam diag(Hdd),  Hcc + lam diag(Hcc)   (Marquardt damping)
    [Hcd  Hcc] [dc] = - [gc]

``S = Hcc - Hcd Hdd^-1 Hdc`` is accumulated frame by frame (``lax.scan`` over frames: the per-frame cross
block B_n (P, Kn) against the frame's local camera slots is built, reduced to B_n^T Hdd^-1 B_n and
scattered; nothing larger than one frame's occurrences is alive), then the raw log-scale coordinates are
applied (T = diag(I, P), P = I - 11^T/E on the sigma entries), the gauge (pose of ``fixed_frame`` and
sigma_0: the objective is invariant to a rigid world motion and to a common sigma shift) is removed, and
the dense K x K system is solved by Cholesky. A second scan back-substitutes the depths.

Cost (XLA:CPU is memory-bound here): no (D, P, 3, 14) Jacobian is ever formed. Alignment camera blocks come
from (D, 10, 10) weighted feature moments (the Jacobian is linear in (a, dphi, b, 1), ``ALIGN_C``), the
depth-camera cross terms in closed form; the flow Jacobian has only 7 independent rows per pixel
(``FlowTerms.E`` expands them); the other-frame pose slots are shared between the two directed edges
of a frame pair (``Tables.uo``); all per-pixel arrays are pixel-last, so contractions over P are GEMMs.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.lm_blocks import (
    ALIGN_C,
    ALIGN_CC,
    FlowLin,
    LinState,
    Tables,
    align_lin,
    cross3,
    dot3,
    flow_blocks,
    flow_expansion,
    n_cams,
    row_tile,
    temporal_blocks,
)
from monst3r_jax.align.objective import AlignData


def _frame_system(n, ld, st: LinState, data: AlignData, tab: Tables, fl: FlowLin | None, eps, rows=None):
    """Per-frame blocks: Hdd (P,), gd (P,), B^T (Kn, P), idxB (Kn,), camera blocks [(blocks, grads, idx)],
    model value (IRLS objective x A at the current iterate).

    Alignment camera blocks from the (D, 10, 10) weighted moments of the features f = (a, dphi, b, 1)
    (the Jacobian is linear in f, ``ALIGN_C``); depth-camera cross terms in closed form; flow blocks as
    plain contractions over the pixels (all arrays pixel-last so XLA:CPU emits GEMMs over P)."""
    N = st.R.shape[0]
    e, o = tab.e[n], tab.o[n]
    fi = 6 * N
    dt = ld.dtype
    pose_n = 6 * n + jnp.arange(6)
    pair_idx = 6 * N + 1 + 7 * e[:, None] + jnp.arange(7)  # (D, 7)
    al = align_lin(n, ld, st, data, tab, eps, rows)
    d_, p_ = al.w.shape
    wsum = jnp.sum(al.w, 0)  # (P,)
    Hdd = wsum * jnp.sum(al.a * al.a, 0)
    gd = jnp.sum(al.w * jnp.sum(al.r * al.a[None], 1), 0)
    F = jnp.concatenate([jnp.broadcast_to(al.a[None], (d_, 3, p_)), jnp.broadcast_to(al.phi[None], (d_, 3, p_)),
                         al.b, jnp.ones((d_, 1, p_), dt)], 1)  # (D, 10, P)
    Fw = F * al.w[:, None]
    # one batched dot for the moments and the gradient moments (two cost 1.4x as much on XLA:CPU)
    MG = jnp.einsum("dkp,dlp->dkl", Fw, jnp.concatenate([F, al.r], 1))  # (D, 10, 13)
    M, G = MG[..., :10], MG[..., 10:]  # (D, 10, 10), (D, 10, 3)
    Hc = [(M.reshape(d_, 100) @ jnp.asarray(ALIGN_CC, dt)).reshape(d_, 14, 14)]
    gc = [G.reshape(d_, 30) @ jnp.asarray(ALIGN_C.reshape(30, 14), dt)]
    own_idx = jnp.concatenate([pose_n, jnp.array([fi])])
    idx = [jnp.concatenate([jnp.broadcast_to(own_idx, (d_, 7)), pair_idx], -1)]
    A = tuple(al.a[i][None] for i in range(3))
    B3 = tuple(al.b[:, i] for i in range(3))
    # a^T J: zero on dtheta_n ([a]x a = 0), a on dt_n, a.dphi on dphi; a x b, -a, -a.b on the pair
    own = wsum * jnp.concatenate([jnp.zeros((3, p_), dt), al.a, jnp.sum(al.a * al.phi, 0, keepdims=True)], 0)
    ab = cross3(A, B3)
    cols = [(al.w[:, None] * jnp.stack([ab[0], ab[1], ab[2], -jnp.broadcast_to(A[0], ab[0].shape),
                                         -jnp.broadcast_to(A[1], ab[0].shape), -jnp.broadcast_to(A[2], ab[0].shape),
                                         -dot3(A, B3)], 1)).reshape(-1, p_)]
    idxB = [own_idx, pair_idx.reshape(-1)]
    value = jnp.sum(al.val)
    if fl is not None:
        ft = flow_blocks(n, ld, st, data, tab, fl, rows=rows)
        Hdd = Hdd + jnp.sum(ft.w * ft.Jd * ft.Jd, (0, 1))
        gd = gd + jnp.sum(ft.w * ft.Jd * ft.d, (0, 1))
        Jw = ft.J7 * ft.w.reshape(d_, 1, -1)  # (D, 7, 2P)
        H7 = jnp.einsum("dip,djp->dij", Jw, ft.J7)
        Hc.append(jnp.einsum("dai,dij,dbj->dab", ft.E, H7, ft.E))
        gc.append(jnp.einsum("dai,di->da", ft.E, jnp.einsum("dip,dp->di", Jw, ft.d.reshape(d_, -1))))
        # sum over the two flow components as two lane slices (a size-2 middle-axis reduction is slow)
        wjd = ft.w * ft.Jd
        h7 = ft.J7[..., :p_] * wjd[:, None, 0] + ft.J7[..., p_:] * wjd[:, None, 1]  # (D, 7, P)
        hf = jnp.concatenate([h7[:, :6], jnp.einsum("dai,dip->dap", ft.E[:, 6:], h7)], 1)  # (D, 13, P)
        oth = 6 * o[:, None] + jnp.arange(6)  # (D, 6)
        idx.append(jnp.concatenate([jnp.broadcast_to(pose_n, (d_, 6)), oth, jnp.full((d_, 1), fi)], -1))
        own = own + jnp.concatenate([jnp.sum(hf[:, :6], 0), jnp.sum(hf[:, 12:], 0)], 0)
        u_ = tab.uo.shape[1]
        onehot = (tab.slot[n][None, :] == jnp.arange(u_)[:, None]).astype(dt)  # (U, D)
        cols.append(jnp.einsum("ud,dkp->ukp", onehot, hf[:, 6:12]).reshape(-1, p_))
        idxB.append((6 * tab.uo[n][:, None] + jnp.arange(6)).reshape(-1))
        value = value + jnp.sum(ft.loss * fl.scale[tab.v[n]][:, None, None])
    Bt = jnp.concatenate([own] + cols, 0)
    return Hdd, gd, Bt, jnp.concatenate(idxB), list(zip(Hc, gc, idx)), value


def _frame_backsub(n, ld, st: LinState, data: AlignData, tab: Tables, fl: FlowLin | None, eps, dc_eff, rows=None):
    """Hdd (P,), gd (P,) and B_n dc (P,) computed matrix-free (J v in closed form), for the depth
    back-substitution."""
    N = st.R.shape[0]
    e, o = tab.e[n], tab.o[n]
    fi = 6 * N
    pose_n = 6 * n + jnp.arange(6)
    al = align_lin(n, ld, st, data, tab, eps, rows)
    Hdd = jnp.sum(al.w, 0) * jnp.sum(al.a * al.a, 0)
    gd = jnp.sum(al.w * jnp.sum(al.r * al.a[None], 1), 0)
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
    if fl is not None:
        i_f = jnp.concatenate([jnp.broadcast_to(pose_n, (d_, 6)), 6 * o[:, None] + jnp.arange(6),
                               jnp.full((d_, 1), fi)], -1)
        v7 = jnp.einsum("dai,da->di", flow_expansion(n, st, tab), dc_eff[i_f])  # (D, 7)
        ft = flow_blocks(n, ld, st, data, tab, fl, v7=v7, rows=rows)
        Hdd = Hdd + jnp.sum(ft.w * ft.Jd * ft.Jd, (0, 1))
        gd = gd + jnp.sum(ft.w * ft.Jd * ft.d, (0, 1))
        Jcv = ft.J7  # (D, 2, P) = J7 v7
        bdc = bdc + jnp.sum(ft.w * ft.Jd * Jcv, (0, 1))
    return Hdd, gd, bdc


_BACKSUB_MATRIX_FREE = True  # False: B_n @ dc via the full per-frame system (reference)


def _scatter(M, g, blocks):
    for Hb, gb, ib in blocks:
        M = M.at[ib[..., :, None], ib[..., None, :]].add(Hb)
        g = g.at[ib].add(gb)
    return M, g


def _inv_damped(Hdd, lam):
    pos = Hdd > 0
    return jnp.where(pos, 1.0 / jnp.where(pos, Hdd * (1.0 + lam), 1.0), 0.0)


def lm_direction(params, st: LinState, data: AlignData, tab: Tables, fl: FlowLin | None, lam,
                 w_t: float, tw: float, eps, pose_fixed, max_dl: float | None = None,
                 tile_pixels: int | None = None, depth_fixed=None, focal_fixed=None, norm_pw_scale: bool = True,
                 groups: tuple | None = None):
    """Solve the damped IRLS-GN system. Returns (dc_raw (K,), dl (N,H,W), pred (model decrease x A),
    value (IRLS model value x A at the current iterate)).

    ``max_dl``: optional per-pixel trust region on the back-substituted log-depth step (|dl| clipped).
    The GN model is linear in log-depth while the alignment residual is linear in depth, so pixels with a
    residual much larger than their depth (outliers) get steps of e^10 that no damping of the camera
    system fixes; clipping them keeps the rest of the step acceptable (then ``pred`` is approximate).

    ``pose_fixed`` (N,) bool: frames whose pose is held (the gauge frame, or frozen frames); ``depth_fixed``
    (N,) bool: frames whose depths are held (their pixels are constants: not eliminated, dl = 0);
    ``focal_fixed``: hold the focal.
    ``norm_pw_scale`` (as in `decode`): with the official geometric-mean normalisation a common shift of the
    raw log-scales is a null direction of the parameterisation (projected out, sigma_0 held). Without it the
    raw log-scales are the effective ones: sigma_0 is then held only while no depth is frozen (a free global
    scale); with frozen depths the common scale is a real unknown and stays free.

    ``tile_pixels``: both scans run over (frame, row band) with at most this many pixels per band (every
    quantity is per pixel or a sum over pixels, so the result does not depend on it); it bounds the live
    per-pixel temporaries, i.e. the solver's peak memory beyond the data. None = whole frames.

    ``groups`` (`occurrence_groups`, static): frames scanned together with only as many occurrence slots as
    the group needs (frames at the ends of a sliding-window graph have far fewer pairs than D); the step is
    the same up to float summation order. None = one scan over every frame with D slots."""
    N, h, w = params.log_depth.shape
    E = params.pw_poses.shape[0]
    K = n_cams(N, E)
    dt = params.log_depth.dtype
    hr = row_tile(h, w, tile_pixels)
    nt = h // hr
    ld = params.log_depth.reshape(N * nt, hr * w)  # row bands of each frame, frame-major
    A = data.area.astype(dt)
    dfix = jnp.zeros(N, bool) if depth_fixed is None else jnp.asarray(depth_fixed, bool)
    if groups is None:
        groups = ((tab.e.shape[1], tab.uo.shape[1], tuple(range(N))),)
    # per group: its slot-sliced tables and scan inputs (frame, first row, band index)
    scans = []
    for d_g, u_g, frames in groups:
        tg = tab._replace(e=tab.e[:, :d_g], v=tab.v[:, :d_g], o=tab.o[:, :d_g], ok=tab.ok[:, :d_g],
                          slot=tab.slot[:, :d_g], uo=tab.uo[:, :u_g])
        band = np.asarray([f * nt + b for f in frames for b in range(nt)], np.int32)  # (bands,) frame-major
        scans.append((tg, (jnp.asarray(band // nt), jnp.asarray((band % nt) * hr), jnp.asarray(band))))

    def inv_hdd(Hdd, n):  # frozen depths: nothing to eliminate
        return jnp.where(dfix[n], 0.0, _inv_damped(Hdd, lam))

    def body(tg, carry, x):
        Hcc, gc, Ss, rs, val = carry
        n, r, k = x
        Hdd, gd, Bt, idxB, blocks, v = _frame_system(n, ld[k], st, data, tg, fl, eps, (r, hr))
        Hcc, gc = _scatter(Hcc, gc, blocks)
        Bi = Bt * inv_hdd(Hdd, n)[None]
        Ss = Ss.at[idxB[:, None], idxB[None, :]].add(Bi @ Bt.T)
        rs = rs.at[idxB].add(Bi @ gd)
        return (Hcc, gc, Ss, rs, val + v), None

    z = jnp.zeros((K, K), dt)
    zk = jnp.zeros((K,), dt)
    carry = (z, zk, z, zk, jnp.zeros((), dt))
    for tg, xs in scans:
        carry, _ = jax.lax.scan(functools.partial(body, tg), carry, xs)
    Hcc, gc, Ss, rs, value = carry
    Ht, gt, vt = temporal_blocks(st, A * w_t, tw, eps)
    tidx = jnp.concatenate([6 * jnp.arange(N - 1)[:, None] + jnp.arange(6),
                            6 * jnp.arange(1, N)[:, None] + jnp.arange(6)], -1)
    Hcc, gc = _scatter(Hcc, gc, [(Ht, gt, tidx)])
    value = value + jnp.sum(vt)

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
    rhs = proj_vec(gc - rs)
    fixed = jnp.concatenate([jnp.repeat(jnp.asarray(pose_fixed, bool), 6),
                             jnp.asarray(False if focal_fixed is None else focal_fixed, bool)[None],
                             jnp.zeros(7 * E, bool)])
    fixed = fixed.at[sidx[0]].set(True if norm_pw_scale else ~jnp.any(dfix))
    S = jnp.where(fixed[:, None] | fixed[None, :], 0.0, S) + jnp.diag(fixed.astype(dt))
    rhs = jnp.where(fixed, 0.0, rhs)
    S = 0.5 * (S + S.T)
    L = jnp.linalg.cholesky(S)
    dc = -jax.scipy.linalg.cho_solve((L, True), rhs)
    dc_eff = proj_vec(dc)

    def back(tg, carry, x):
        gdl, ddl = carry
        n, r, k = x
        if _BACKSUB_MATRIX_FREE:
            Hdd, gd, bdc = _frame_backsub(n, ld[k], st, data, tg, fl, eps, dc_eff, (r, hr))
        else:
            Hdd, gd, Bt, idxB, _, _ = _frame_system(n, ld[k], st, data, tg, fl, eps, (r, hr))
            bdc = dc_eff[idxB] @ Bt
        dl = -inv_hdd(Hdd, n) * (gd + bdc)
        if max_dl is not None:
            dl = jnp.clip(dl, -max_dl, max_dl)
        return (gdl + jnp.sum(gd * dl), ddl + jnp.sum(Hdd * dl * dl)), dl

    carry, dls = (jnp.zeros((), dt), jnp.zeros((), dt)), []
    for tg, xs in scans:
        carry, dl_g = jax.lax.scan(functools.partial(back, tg), carry, xs)
        dls.append(dl_g)
    gdl, ddl = carry
    dl = dls[0]
    if len(dls) > 1:  # the groups' bands back in frame-major order (a static permutation)
        order = np.argsort([f * nt + b for _, _, frames in groups for f in frames for b in range(nt)])
        dl = jnp.concatenate(dls)[order]
    gdelta = jnp.dot(g_raw, dc) + gdl
    pred = -0.5 * gdelta + 0.5 * lam * (jnp.sum(Dc * dc * dc) + ddl)
    return dc, dl.reshape(N, h, w), pred, value
