"""Linearisation of the global-alignment objective for the second-order solver (`lm.py`).

Local chart (tangent update ``delta`` around the current decoded state; ``retract`` re-encodes into the
official parameterisation of `params.AlignParams`):

* frame n:  R_n <- Exp(dtheta_n) R_n,  t_n <- t_n + dt_n            (cam-to-world, world-frame increments)
* focal:    phi <- phi + dphi,  phi = 20 ln f                        (shared focal only)
* pair e:   Y = s_e R_e x + u_e (u_e = s_e T_e) becomes exp(dsig_e') Exp(domega_e) (s_e R_e x) + u_e + dtau_e,
            with dsig' = dsig - mean(dsig): the raw log-scale increments go through the official
            geometric-mean normalisation, which is LINEAR in sigma (projection P = I - 11^T/E).
* depth:    log_depth <- log_depth + dl.

Global camera-vector layout (K = 6N + 1 + 7E): pose n at [6n, 6n+6) (dtheta, dt), focal at 6N,
pair e at 6N+1+7e + (domega 0:3, dtau 3:6, dsig 6).

Per-frame blocks (``frame_blocks``): every depth pixel of frame n appears only in the residuals of its
"occurrences" (edge e, view v) with frame n = edges[e, v] — the alignment residual of that view and the
ego-flow residual whose source is frame n (flow_ij for v=0, flow_ji for v=1). For one frame this returns
the per-pixel diagonal Hdd (P,), the depth gradient (P,), the cross block B (P, Kn) against the frame's
local camera slots (pose n, focal, pair e_k, pose of the other frame o_k) and the camera-camera blocks.

IRLS weights (robust terms at the current iterate, all objective terms multiplied by A = E H W so the
numbers are O(1) in float32):
* alignment ``c ||r||``      -> weight c / max(||r||, eps)  (majoriser |r| <= (|r|^2/m + m)/2, m = max(|r|, eps))
* smooth-L1 per element d  -> weight 1 (|d| < 1) or 1/|d| (Huber majoriser), times A w_f / n_kept,
  elements with loss >= pxl_thre or on dynamic pixels have weight 0;
* temporal norms           -> A w_t / max(||r||, eps) (and x translation_weight).
With these weights 1/2 sum w ||r||^2 has the same gradient as the objective (times A).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.objective import AlignData
from monst3r_jax.align.params import (
    FOCAL_BREAK,
    AlignParams,
    pw_scales,
    signed_expm1_parity,
)
from monst3r_jax.geometry.rotation import quat_xyzw_to_rotmat, rotmat_to_quat_xyzw, rotvec_to_rotmat, signed_log1p
from monst3r_jax.jit import materialize


class Tables(NamedTuple):
    """Static per-frame occurrence tables (numpy -> device), D = max occurrences of a frame."""

    e: jnp.ndarray  # (N, D) int32 edge index
    v: jnp.ndarray  # (N, D) int32 view (0: frame = edges[e,0], 1: frame = edges[e,1])
    o: jnp.ndarray  # (N, D) int32 the other frame of the edge
    ok: jnp.ndarray  # (N, D) bool, False on padding
    # the other frame of an edge occurs twice per frame for symmetric edge sets ((n, o) and (o, n)): its
    # pose slot is shared, so the cross block gets one column group per distinct other frame (U <= D)
    uo: jnp.ndarray  # (N, U) int32 distinct other frames (padding repeats the first, with zero columns)
    slot: jnp.ndarray  # (N, D) int32 index of o in uo (U on padding: dropped)


def build_tables(ei, ej, valid) -> Tables:
    ei, ej, valid = (np.asarray(a) for a in (ei, ej, valid))
    ne = int(valid.sum())
    if not np.all(valid[:ne]) or np.any(valid[ne:]):
        raise ValueError("lm: AlignData.valid must be True for the real edges followed by padding")
    ei, ej = ei[:ne], ej[:ne]
    n = int(max(ei.max(), ej.max())) + 1
    occ = [[] for _ in range(n)]
    for e in range(ne):
        occ[ei[e]].append((e, 0, ej[e]))
        occ[ej[e]].append((e, 1, ei[e]))
    d = max(len(x) for x in occ)
    tab = np.zeros((4, n, d), np.int32)
    for k, lst in enumerate(occ):
        for s, (e, v, o) in enumerate(lst):
            tab[:, k, s] = (e, v, o, 1)
    uniq = [sorted({o for _, _, o in lst}) for lst in occ]
    u = max(len(x) for x in uniq)
    uo = np.zeros((n, u), np.int32)
    slot = np.full((n, d), u, np.int32)
    for k, lst in enumerate(occ):
        uo[k] = uniq[k] + [uniq[k][0]] * (u - len(uniq[k]))
        for s, (_, _, o) in enumerate(lst):
            slot[k, s] = uniq[k].index(o)
    return Tables(*(jnp.asarray(t) for t in tab[:3]), ok=jnp.asarray(tab[3].astype(bool)), uo=jnp.asarray(uo),
                  slot=jnp.asarray(slot))


class LinState(NamedTuple):
    """Decoded current state (the linearisation point)."""

    R: jnp.ndarray  # (N, 3, 3) cam-to-world rotations
    t: jnp.ndarray  # (N, 3)
    f: jnp.ndarray  # () shared focal [px]
    pR: jnp.ndarray  # (E, 3, 3) pair rotations
    ps: jnp.ndarray  # (E,) effective (normalised) pair scales
    pu: jnp.ndarray  # (E, 3) pair translations s_e T_e


def decode(params: AlignParams, norm_pw_scale: bool = True) -> LinState:
    pw = params.pw_poses
    s = pw_scales(params, norm_pw_scale)
    return LinState(R=quat_xyzw_to_rotmat(params.poses[:, :4]), t=signed_expm1_parity(params.poses[:, 4:7]),
                    f=jnp.exp(params.focals[0] / FOCAL_BREAK), pR=quat_xyzw_to_rotmat(pw[:, :4]), ps=s,
                    pu=s[:, None] * signed_expm1_parity(pw[:, 4:7]))


def n_cams(n: int, e: int) -> int:
    return 6 * n + 1 + 7 * e


def retract(params: AlignParams, dc, dl, pose_fixed, norm_pw_scale: bool = True) -> AlignParams:
    """Apply a tangent step (dc: (K,) raw camera vector, dl: (N, H, W)) and re-encode; frames with
    ``pose_fixed`` (N,) bool (or the single frame index) keep their exact pose parameters."""
    n, e = params.poses.shape[0], params.pw_poses.shape[0]
    st = decode(params, norm_pw_scale)
    dp = dc[: 6 * n].reshape(n, 6)
    R = rotvec_to_rotmat(dp[:, :3]) @ st.R
    t = st.t + dp[:, 3:]
    poses = jnp.concatenate([rotmat_to_quat_xyzw(R), signed_log1p(t)], -1)
    pf = jnp.asarray(pose_fixed)
    keep = (pf if pf.ndim == 1 else jnp.arange(n) == pf)[:, None]
    poses = jnp.where(keep, params.poses, poses)  # the gauge frame keeps its exact parameters
    dq = dc[6 * n + 1:].reshape(e, 7)
    sig = params.pw_poses[:, 7] + dq[:, 6]
    new = params._replace(pw_poses=params.pw_poses.at[:, 7].set(sig))
    s_new = pw_scales(new, norm_pw_scale)
    pR = rotvec_to_rotmat(dq[:, :3]) @ st.pR
    T = (st.pu + dq[:, 3:6]) / s_new[:, None]
    pw = jnp.concatenate([rotmat_to_quat_xyzw(pR), signed_log1p(T), sig[:, None]], -1)
    return AlignParams(pw_poses=pw, log_depth=params.log_depth + dl, poses=poses,
                       focals=params.focals + dc[6 * n])


def rays(hw, f, dtype, rows=None):
    """(P, 3) K^-1 (u, v, 1) on the integer grid, pp (W/2, H/2); ``rows`` = (r0, hr): only rows r0..r0+hr."""
    h, w = hw
    r0, hr = (0, h) if rows is None else rows
    v, u = jnp.meshgrid(r0 + jnp.arange(hr, dtype=dtype), jnp.arange(w, dtype=dtype), indexing="ij")
    return jnp.stack([(u - w / 2.0) / f, (v - h / 2.0) / f, jnp.ones_like(u)], -1).reshape(-1, 3)


def pixel_coords(w, dtype, rows):
    """(u, v) (P,) integer pixel coordinates of the row band ``rows`` = (r0, hr)."""
    r0, hr = rows
    q = jnp.arange(hr * w)
    return (q % w).astype(dtype), (r0 + q // w).astype(dtype)


def occurrence_groups(tab: Tables, max_groups: int = 3, min_gain: float = 0.05) -> tuple | None:
    """Frames grouped by their number of occurrences, for `lm_schur.lm_direction`'s ``groups``.

    Every frame is computed with D slots (the largest count; `Tables`), the padding slots masked. On a
    sliding-window graph the end frames have about half as many pairs as the middle ones (room_orbit: 10-20
    of 20, 21 % of the slots are padding); scanning each group with its own slot count removes most of that
    work. Returns ``((D_g, U_g, frames_g), ...)`` (slots, distinct other frames, frame indices): the cheapest
    split into at most ``max_groups`` groups, a group added only while it saves at least ``min_gain`` of the
    cost (each is one more scan body to compile), or None for one group (the plain scan)."""
    ok, slot = np.asarray(tab.ok), np.asarray(tab.slot)
    count = ok.sum(1)  # (N,) occurrences per frame (the real slots come first in each row)
    others = np.where(ok, slot, -1).max(1) + 1  # (N,) distinct other frames (slot = index into uo)
    levels = sorted(set(count.tolist()))

    # cost of a group: frames x D^2. The step time grows faster than the slots: the cross block has ~10 D rows
    # (its Schur product ~D^2) and the per-band temporaries outgrow the caches (room_orbit, side by side: 1, 2
    # and 3 groups = 480, 420 and 400 slots took 3.44, 2.87 and 2.54 s per step)
    def split(k):  # (cost, group tops) of the best split into k groups: group g holds counts in (top_g-1, top_g]
        out = None
        for cuts in itertools.combinations(levels[:-1], k - 1):
            tops = list(cuts) + [levels[-1]]
            cost = sum(int(np.sum((count <= t) & (count > lo))) * t * t for lo, t in zip([-1] + tops[:-1], tops))
            if out is None or cost < out[0]:
                out = (cost, tops)
        return out

    best = split(1)
    for k in range(2, min(max_groups, len(levels)) + 1):
        cand = split(k)
        if cand[0] > (1.0 - min_gain) * best[0]:
            break  # one more group would save too little
        best = cand
    if len(best[1]) == 1:
        return None
    groups, lo = [], -1
    for t in best[1]:  # every top is a frame's count: no group is empty
        sel = (count <= t) & (count > lo)
        groups.append((int(t), int(others[sel].max()), tuple(int(f) for f in np.flatnonzero(sel))))
        lo = t
    return tuple(groups)


def row_tile(h: int, w: int, target_pixels: int | None) -> int:
    """Rows per pixel tile: the largest divisor of h whose band has at most ``target_pixels`` pixels (>= 1 row).
    Every LM quantity is a sum over pixels or per pixel, so tiles only bound the live per-pixel temporaries."""
    if not target_pixels or h * w <= target_pixels:
        return h
    best = 1
    for d in range(1, h + 1):
        if h % d == 0 and d * w <= target_pixels:
            best = d
    return best


def take_rows(arr, e, axis: int, rows):
    """arr[e] restricted to rows r0..r0+hr of its image axis ``axis`` (one gather, no full-frame copy)."""
    r0, hr = rows

    def one(ei):
        start = [jnp.asarray(ei, jnp.int32)] + [jnp.int32(0)] * (arr.ndim - 1)
        start[axis] = jnp.asarray(r0, jnp.int32)
        size = [1] + list(arr.shape[1:])
        size[axis] = hr
        return jax.lax.dynamic_slice(arr, start, size)[0]

    return jax.vmap(one)(e)


def _skew(v):  # (..., 3) -> (..., 3, 3) with skew(v) x = v x x
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


class FlowLin(NamedTuple):
    """Flow-term constants at the linearisation point."""

    scale: jnp.ndarray  # (2,) A w_f / n_kept per direction (0 when gated / off)
    pxl_thre: float


def cross3(a, b):
    """Cross product of component tuples (x, y, z) (broadcasting arrays, no stacked (..., 3) copies)."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _align_basis() -> np.ndarray:
    """(10, 3, 14) constant C_k with J_p = sum_k f_pk C_k for the alignment Jacobian of one pixel over
    [dtheta_n, dt_n, dphi, domega_e, dtau_e, dsig'_e], features f = (a, dphi, b, 1):
    J = [-[a]x, I, dphi, [b]x, -I, -b]."""
    C = np.zeros((10, 3, 14))
    for k in range(3):
        e = np.eye(3)[k]
        sk = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])  # skew(e_k)
        C[k, :, 0:3] = -sk
        C[3 + k, k, 6] = 1.0
        C[6 + k, :, 7:10] = sk
        C[6 + k, k, 13] = -1.0
    C[9, :, 3:6] = np.eye(3)
    C[9, :, 10:13] = -np.eye(3)
    return C


ALIGN_C = _align_basis()
ALIGN_CC = np.einsum("kmi,lmj->klij", ALIGN_C, ALIGN_C).reshape(100, 196)  # J^T J = sum_kl f_k f_l C_k^T C_l


class AlignLin(NamedTuple):
    """Alignment residuals of frame n's occurrences (D) and the per-pixel quantities the Jacobian is made of."""

    r: jnp.ndarray  # (D, 3, P) residual X - (s R x + u)
    w: jnp.ndarray  # (D, P) IRLS weight
    val: jnp.ndarray  # (D, P) c ||r||
    a: jnp.ndarray  # (3, P) R_n (depth ray) = dX / d log-depth
    phi: jnp.ndarray  # (3, P) dX / dphi
    b: jnp.ndarray  # (D, 3, P) s R_e x


def align_lin(n, ld, st: LinState, data: AlignData, tab: Tables, eps, rows=None) -> AlignLin:
    """Alignment terms of frame n (pixels of the row band ``rows`` = (r0, hr), default all; ``ld`` is the
    band's log-depth); Jacobian row block of a pixel J = [-[a]x, I, dphi, [b]x, -I, -b]
    over [dtheta_n, dt_n, dphi, domega_e, dtau_e, dsig'_e] (never materialised: see ``ALIGN_C``)."""
    h, w = data.pred_i.shape[1:3]
    rows = (0, h) if rows is None else rows
    p = rows[1] * w
    dt = ld.dtype
    ray = rays((h, w), st.f, dt, rows)
    depth = jnp.exp(ld)  # (P,)
    a_cam = depth[:, None] * ray
    a = a_cam @ st.R[n].T  # (P, 3)
    dphi = -(a_cam * jnp.array([1.0, 1.0, 0.0], dt)) @ st.R[n].T / FOCAL_BREAK  # (P, 3)
    X = a + st.t[n]
    e, v, ok = tab.e[n], tab.v[n], tab.ok[n]
    x = jnp.where((v == 0)[:, None, None], take_rows(data.pred_i, e, 1, rows).reshape(-1, p, 3),
                  take_rows(data.pred_j, e, 1, rows).reshape(-1, p, 3))
    c = jnp.log(jnp.where((v == 0)[:, None], take_rows(data.conf_i, e, 1, rows).reshape(-1, p),
                          take_rows(data.conf_j, e, 1, rows).reshape(-1, p))) * ok[:, None]
    # NB: a broadcast multiply-sum here gave different float32 steps on the fixture (kept as einsum)
    b = st.ps[e][:, None, None] * jnp.einsum("dij,dpj->dip", st.pR[e], x)  # (D, 3, P)
    r = X.T[None] - b - st.pu[e][:, :, None]
    nr = jnp.sqrt(jnp.sum(r * r, 1))
    wgt = c / jnp.maximum(nr, eps)
    # one buffer each: r, w and b feed a dozen fusions and batched dots (jit.materialize)
    return AlignLin(*materialize((r, wgt, c * nr, a.T, dphi.T, b), jnp.asarray(n) >= 0))


class FlowFactors(NamedTuple):
    """Per-pixel factors of the 7 independent flow Jacobian rows [rn x g_c, disp g_c, dq_c/dphi] (c = x, y)."""

    g: tuple  # 2 x 3 x (D, P): g_c = R_o dq_c/da, world frame
    rn: tuple  # 3 x (1, P): R_n ray
    disp: jnp.ndarray  # (P,) 1 / (depth + 1e-6)
    sphi: tuple  # 2 x (D, P): dq_c/dphi


def flow_rows(fac: FlowFactors, sub=None):
    """(D, 7, 2P') Jacobian rows, pixels of flow x then of flow y, on the pixels ``sub`` selects (a function
    of the last axis; default all). Unmasked: every consumer weighs them with the flow weights, which are 0
    off the mask."""
    sub = sub or (lambda x: x)
    rn, disp = tuple(sub(x) for x in fac.rn), sub(fac.disp)
    rows = []
    for c in range(2):
        g = tuple(sub(x) for x in fac.g[c])
        rows.append(jnp.stack([jnp.broadcast_to(x, g[0].shape)
                               for x in list(cross3(rn, g)) + [disp * gi for gi in g] + [sub(fac.sphi[c])]], 1))
    return jnp.concatenate(rows, -1)


def flow_grad7(fac: FlowFactors, wds):
    """(D, 7, k) J7^T (w d) summed over the pixels, for k weighted residuals wds = k x 2 x (D, P) (components),
    without forming the rows: with q = sum_c wd_c g_c the rows give [sum rn x q, sum disp q, sum_c sphi_c wd_c].
    The pixel sums are contractions (XLA:CPU turns long plain reductions into slow reduce-window trees)."""
    d_, p = fac.g[0][0].shape
    dt = fac.disp.dtype
    q = jnp.stack([jnp.stack([wd[0] * fac.g[0][i] + wd[1] * fac.g[1][i] for i in range(3)], 1)
                   for wd in wds], 2).reshape(d_, -1, p)  # (D, 3 k, P)
    lhs = jnp.concatenate([jnp.concatenate(fac.rn, 0), fac.disp[None]], 0)  # (4, P)
    m = jnp.einsum("jp,dlp->djl", lhs, q).reshape(d_, 4, 3, -1)  # (D, 4, 3, k): sum rn_j q_l, sum disp q_l
    rq = jnp.stack([m[:, 1, 2] - m[:, 2, 1], m[:, 2, 0] - m[:, 0, 2], m[:, 0, 1] - m[:, 1, 0]], 1)  # sum rn x q
    s = jnp.stack([fac.sphi[0] * wd[0] + fac.sphi[1] * wd[1] for wd in wds], 1)  # (D, k, P)
    sp = jnp.einsum("dkp,p->dk", s, jnp.ones((p,), dt))[:, None]  # (D, 1, k)
    return jnp.concatenate([rq, m[:, 3], sp], 1)


class FlowTerms(NamedTuple):
    """Ego-flow residuals with source frame n and their Jacobian (masked)."""

    d: jnp.ndarray  # (D, 2, P) residual
    w: jnp.ndarray  # (D, 2, P) IRLS weight
    loss: jnp.ndarray  # (D, 2, P) kept smooth-L1 loss
    Jd: jnp.ndarray  # (D, 2, P) d/d log-depth
    E: jnp.ndarray  # (D, 13, 7) Jacobian over [dtheta_n, dt_n, dtheta_o, dt_o, dphi] = E J7
    fac: FlowFactors | None  # the factors of the 7 rows J7 (`flow_rows`, `flow_grad7`); None with v7
    Jv: jnp.ndarray | None  # (D, 2, P) the product J7 v7 when v7 is given, else None


def flow_expansion(n, st: LinState, tab: Tables):
    """(D, 13, 7) E with J = E J7 over [dtheta_n, dt_n, dtheta_o, dt_o, dphi]: the dtheta_o row
    g x wv = -(rn x g) - [dtr]x (disp g) since wv = rn + dtr disp (dtr = t_n - t_o constant per occurrence)."""
    dtr = st.t[n][None] - st.t[tab.o[n]]  # (D, 3)
    d_, dt = dtr.shape[0], dtr.dtype
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dt), (d_, 3, 3))
    zero = jnp.zeros((d_, 3, 3), dt)
    zc = jnp.zeros((d_, 3, 1), dt)
    return jnp.concatenate([
        jnp.concatenate([eye, zero, zc], -1), jnp.concatenate([zero, eye, zc], -1),
        jnp.concatenate([-eye, -_skew(dtr), zc], -1), jnp.concatenate([zero, -eye, zc], -1),
        jnp.concatenate([jnp.zeros((d_, 1, 6), dt), jnp.ones((d_, 1, 1), dt)], -1)], 1)


def flow_blocks(n, ld, st: LinState, data: AlignData, tab: Tables, fl: FlowLin, v7=None, rows=None) -> FlowTerms:
    """Ego-flow residuals with source frame n (official ``warp_by_disp`` numerics, analytic derivatives).

    a = R_o^T (R_n ray + (t_n - t_o) disp), disp = 1/(D + 1e-6); flow = (f a_xy + c a_z)/(a_z + 1e-6) - p.
    With g_c = R_o (dq_c/da) (the gradient of flow component c w.r.t. the world vector) the Jacobian row is
    [rn x g, disp g, g x wv, -disp g, g.d(rn)/dphi + explicit focal term]; only 7 rows are independent
    (their factors are returned as ``fac``, see `flow_rows`, with the per-occurrence constant expansion E).
    With ``v7`` (D, 7) given, ``Jv`` holds the product J7 v7 (D, 2, P) instead (back-substitution).
    """
    h, w = data.pred_i.shape[1:3]
    rows = (0, h) if rows is None else rows
    p = rows[1] * w
    dt = ld.dtype
    e, v, o, ok = tab.e[n], tab.v[n], tab.o[n], tab.ok[n]
    F = jnp.where((v == 0)[:, None, None], take_rows(data.flow_ij, e, 2, rows).reshape(-1, 2, p),
                  take_rows(data.flow_ji, e, 2, rows).reshape(-1, 2, p)).astype(dt)
    m = take_rows(data.static, n[None], 1, rows).reshape(1, p) & ok[:, None]  # (D, P)
    mf = m[:, None].astype(dt)  # (D, 1, P)
    ray = rays((h, w), st.f, dt, rows)  # (P, 3)
    depth = jnp.exp(ld)
    disp = 1.0 / (depth + 1e-6)
    ddisp = -depth * disp * disp  # d disp / d log-depth
    rn = (ray @ st.R[n].T).T  # (3, P) R_n ray
    dray = (-(ray * jnp.array([1.0, 1.0, 0.0], dt)) @ st.R[n].T / FOCAL_BREAK).T  # (3, P) d(R_n ray)/dphi
    Ro, to = st.R[o], st.t[o]  # (D, 3, 3), (D, 3)
    dtr = st.t[n][None] - to  # (D, 3)
    wv = tuple(rn[i][None] + dtr[:, i, None] * disp[None] for i in range(3))  # (D, P) x3 world vector
    ac = tuple(sum(Ro[:, j, i, None] * wv[j] for j in range(3)) for i in range(3))  # R_o^T wv
    zt = ac[2] + 1e-6
    cx, cy = w / 2.0, h / 2.0
    f = st.f
    u, vv = pixel_coords(w, dt, rows)
    iz = 1.0 / zt
    qx = (f * ac[0] + cx * ac[2]) / zt
    qy = (f * ac[1] + cy * ac[2]) / zt
    ego = jnp.stack([qx - u, qy - vv], 1)  # (D, 2, P)
    # dq_c/da (camera frame of o), then g_c = R_o dq_c/da (world frame)
    z = jnp.zeros_like(zt)
    pi = [(f * iz, z, (cx * 1e-6 - f * ac[0]) * iz * iz), (z, f * iz, (cy * 1e-6 - f * ac[1]) * iz * iz)]
    g = [tuple(sum(Ro[:, i, j, None] * pc[j] for j in range(3)) for i in range(3)) for pc in pi]
    foc = (ac[0] * iz * (f / FOCAL_BREAK), ac[1] * iz * (f / FOCAL_BREAK))
    # materialise the shared per-pixel factors: fused into the 26 row slices below they would be recomputed
    # for every slice (jit.materialize: optimization_barrier does not stop XLA:CPU's fusion)
    g, wv, foc, zt, ac, mf = materialize((g, wv, foc, zt, ac, mf), n >= 0)
    ddep = tuple(dtr[:, i, None] * ddisp[None] for i in range(3))  # (D, P) d wv / d log-depth
    rnt, drt = tuple(rn[i][None] for i in range(3)), tuple(dray[i][None] for i in range(3))
    sphi = [dot3(g[c], drt) + foc[c] for c in range(2)]  # dq_c/dphi
    jd = [dot3(g[c], ddep) for c in range(2)]
    fac = Jv = None
    if v7 is None:  # the caller forms the rows on the pixels it needs
        fac = FlowFactors(g=g, rn=rnt, disp=disp, sphi=tuple(sphi))
    else:  # J7 v7 = g.(v_theta x rn + disp v_t) + dq/dphi v_phi, without forming the rows
        th = tuple(v7[:, i, None] for i in range(3))
        q = cross3(th, rnt)
        q = tuple(q[i] + disp * v7[:, 3 + i, None] for i in range(3))
        Jv = jnp.stack([dot3(g[c], q) + sphi[c] * v7[:, 6, None] for c in range(2)], 1) * mf  # (D, 2, P)
    Jd = jnp.stack(jd, 1) * mf  # (D, 2, P)
    E = flow_expansion(n, st, tab)
    d = ego * mf - F * mf
    ad = jnp.abs(d)
    loss = jnp.where(ad < 1.0, 0.5 * d * d, ad - 0.5)
    kept = m[:, None] & (loss < fl.pxl_thre)
    hub = jnp.where(ad < 1.0, 1.0, 1.0 / jnp.maximum(ad, 1.0))
    wgt = hub * kept * fl.scale[v][:, None, None]
    # materialise once: otherwise XLA fuses the weight chain above into every consumer (the 7-row broadcasts
    # of the Jacobian products, the reductions), recomputing it per output element (jit.materialize)
    if v7 is None:
        d, wgt, loss, Jd = materialize((d, wgt, loss * kept, Jd), n >= 0)
    else:
        d, wgt, loss, Jd, Jv = materialize((d, wgt, loss * kept, Jd, Jv), n >= 0)
    return FlowTerms(d, wgt, loss, Jd, E, fac, Jv)


def temporal_blocks(st: LinState, w_t: float, tw: float, eps):
    """Temporal term (times A applied by the caller): per consecutive pair (t, t+1) the 12x12 GN block,
    12-gradient and value, over [dtheta_t, dt_t, dtheta_t+1, dt_t+1]."""

    def res(tan, R0, t0, R1, t1):
        R0p = rotvec_to_rotmat(tan[0:3]) @ R0
        R1p = rotvec_to_rotmat(tan[6:9]) @ R1
        rr = (R0p.T @ R1p - jnp.eye(3, dtype=R0.dtype)).reshape(9)
        rt = R0p.T @ (t1 + tan[9:12] - t0 - tan[3:6])
        return rr, rt

    def one(R0, t0, R1, t1):
        tan0 = jnp.zeros(12, R0.dtype)
        rr, rt = res(tan0, R0, t0, R1, t1)
        Jr, Jt = jax.jacfwd(res)(tan0, R0, t0, R1, t1)
        nrr, nrt = jnp.linalg.norm(rr), jnp.linalg.norm(rt)
        wr, wt = w_t / jnp.maximum(nrr, eps), w_t * tw / jnp.maximum(nrt, eps)
        H = wr * Jr.T @ Jr + wt * Jt.T @ Jt
        g = wr * Jr.T @ rr + wt * Jt.T @ rt
        return H, g, w_t * (nrr + tw * nrt)

    return jax.vmap(one)(st.R[:-1], st.t[:-1], st.R[1:], st.t[1:])
