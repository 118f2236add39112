"""The flow term's linearisation for the second-order solver (`lm_schur`): per frame, the ego-flow residuals
whose source is that frame, their IRLS (Huber) weights and their 7 independent Jacobian rows per pixel
(chart and camera-vector layout: `lm_blocks`)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from monst3r_jax.align.lm_blocks import LinState, Tables, cross3, dot3, pixel_coords, rays, take_rows
from monst3r_jax.align.objective import AlignData
from monst3r_jax.align.params import (
    FOCAL_BREAK,
)
from monst3r_jax.jit import materialize


def _skew(v):  # (..., 3) -> (..., 3, 3) with skew(v) x = v x x
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


class FlowLin(NamedTuple):
    """Flow-term constants at the linearisation point."""

    scale: jnp.ndarray  # (2,) A w_f / n_kept per direction (0 when gated / off)
    pxl_thre: float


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
