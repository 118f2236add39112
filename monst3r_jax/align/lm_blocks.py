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

Per-frame blocks (`lm_schur`; the flow term in `lm_flow`): every depth pixel of frame n appears only in the
residuals of its "occurrences" (edge e, view v) with frame n = edges[e, v] — the alignment residual of that view and the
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
    sliding-window graph the end frames have about half as many pairs as the middle ones (a fifth of the
    slots are padding); scanning each group with its own slot count removes most of that
    work. Returns ``((D_g, U_g, frames_g), ...)`` (slots, distinct other frames, frame indices): the cheapest
    split into at most ``max_groups`` groups, a group added only while it saves at least ``min_gain`` of the
    cost (each is one more scan body to compile), or None for one group (the plain scan)."""
    ok, slot = np.asarray(tab.ok), np.asarray(tab.slot)
    count = ok.sum(1)  # (N,) occurrences per frame (the real slots come first in each row)
    others = np.where(ok, slot, -1).max(1) + 1  # (N,) distinct other frames (slot = index into uo)
    levels = sorted(set(count.tolist()))

    # cost of a group: frames x D^2. The step time grows faster than the slots: the cross block has ~10 D rows
    # (its Schur product ~D^2) and the per-band temporaries outgrow the caches (`benchmarks/align_lm.py`)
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
