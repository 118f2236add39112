"""Simulated pairwise network predictions from exact ground truth.

A stand-in for the network when one wants to exercise (or demo) everything downstream of it —
flow, static masks, MST init, global alignment, outputs — with known answers. The error model
follows the one used for the shared reference bench (per-pair scale, focal error, relative pose
error growing with the frame gap, smooth multiplicative depth distortion, per-pixel noise, a few
gross outliers, confidences that drop with the noise, on moving objects and out of view).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def _unproject(depth: np.ndarray, k: np.ndarray) -> np.ndarray:  # (H, W) -> (H, W, 3) on the integer grid
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([(u - k[0, 2]) / k[0, 0] * depth, (v - k[1, 2]) / k[1, 1] * depth, depth], -1)


def _distortion(rng: np.random.Generator, h: int, w: int, amp: float) -> np.ndarray:
    yn, xn = np.mgrid[0:h, 0:w].astype(np.float64)
    xn, yn = (xn - w / 2) / (w / 2), (yn - h / 2) / (h / 2)
    c = rng.normal(0.0, amp, 6)
    return c[0] + c[1] * xn + c[2] * yn + c[3] * xn * yn + c[4] * xn**2 + c[5] * yn**2


def simulate_pair_predictions(depth: np.ndarray, c2w: np.ndarray, K: np.ndarray, edges: np.ndarray,
                              dynamic: np.ndarray | None = None, seed: int = 0, noise: float = 1.0) -> dict:
    """Return pts1/conf1/pts2/conf2 (E,H,W,3)/(E,H,W) float32 as the network would give them.

    depth (N,H,W) z-depth, c2w (N,4,4), K (3,3) or (N,3,3), edges (E,2), dynamic (N,H,W) bool.
    pts1[e] = frame i in camera i; pts2[e] = frame j (at time j) in camera i, both scaled by the
    pair's unknown scale. `noise` scales every error term (0 gives exact pointmaps).
    """
    depth = np.asarray(depth, np.float64)
    n, h, w = depth.shape
    K = np.broadcast_to(np.asarray(K, np.float64), (n, 3, 3))
    dyn = np.zeros((n, h, w), bool) if dynamic is None else np.asarray(dynamic, bool)
    rng = np.random.default_rng(seed)
    e_count = len(edges)
    out = {k: np.empty((e_count, h, w, 3), np.float32) for k in ("pts1", "pts2")}
    out.update({k: np.empty((e_count, h, w), np.float32) for k in ("conf1", "conf2")})
    med = float(np.median(depth))
    for e, (i, j) in enumerate(np.asarray(edges)):
        gap = abs(int(j) - int(i))
        scale = np.exp(rng.uniform(np.log(0.5), np.log(2.0)))
        w2c_i = np.linalg.inv(c2w[i])
        for k, (frame, tag) in enumerate(((i, "1"), (j, "2"))):
            x_cam = _unproject(depth[frame], K[frame])
            rel = w2c_i @ c2w[frame]  # camera `frame` -> camera i
            x = x_cam @ rel[:3, :3].T + rel[:3, 3]
            if k == 1:  # relative pose error of the second view grows with the gap
                rot = Rotation.from_rotvec(np.deg2rad(rng.normal(0, (0.25 + 0.12 * gap) * noise, 3))).as_matrix()
                x = x @ rot.T + rng.normal(0, (0.004 + 0.003 * gap) * med * noise, 3)
            feps = rng.normal(0, 0.025 * noise)
            x = x * np.array([1 / (1 + feps), 1 / (1 + feps), 1.0])
            delta = _distortion(rng, h, w, (0.01 + 0.004 * k * gap) * noise)
            x = x * (1 + delta)[..., None]
            logd = np.log(np.maximum(depth[frame], 1e-6))
            edge = np.zeros((h, w))
            edge[:, 1:] = np.maximum(edge[:, 1:], np.abs(np.diff(logd, axis=1)))
            edge[:, :-1] = np.maximum(edge[:, :-1], np.abs(np.diff(logd, axis=1)))
            edge[1:] = np.maximum(edge[1:], np.abs(np.diff(logd, axis=0)))
            edge[:-1] = np.maximum(edge[:-1], np.abs(np.diff(logd, axis=0)))
            ew = 1 - np.exp(-edge / 0.08)
            sxy = (0.006 + 0.004 * k) * noise
            nz = rng.standard_normal((h, w, 3))
            x = x + (x[..., 2] * (1 + 3 * ew))[..., None] * nz * np.array([sxy, sxy, 1.5 * sxy])
            outlier = rng.random((h, w)) < (0.02 + 0.005 * k) * min(noise, 1.0)
            x = np.where(outlier[..., None], x * np.exp(0.35 * rng.standard_normal((h, w)))[..., None], x)
            a = (6.0 if k == 0 else 2.0) * np.exp(-0.05 * gap)
            c = a * np.exp(-0.25 * np.sum(nz**2, -1)) * (1 - 0.85 * ew) * np.exp(-np.abs(delta) / 0.04)
            c = c * np.where(dyn[frame], 0.6 if k else 0.85, 1.0)
            c = np.where(outlier & (rng.random((h, w)) < 0.75), 0.3 * rng.random((h, w)), c)
            out["pts" + tag][e] = (scale * x).astype(np.float32)
            out["conf" + tag][e] = (1.0 + c).astype(np.float32)
    return out


# ------------------------------------------------------------------------------------------------------------
# The shared bench's error model (bench/README §3), per directed pair from legacy-RandomState seeds, so that a
# procedural clip's predictions are statistically like the bench scenes' (confidences on the same scale:
# view 1 median ~7, view 2 ~2.5, which the PnP mask im_conf > 3 and the alignment weights see).
def _bench_pair_seed(scene_seed: int, i: int, j: int, k: int) -> int:
    return int((scene_seed * 1000003 + i * 1009 + j * 31 + k) % (2**32))


def _rodrigues(w: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(w).as_matrix()


def bench_pair_params(scene_seed: int, i: int, j: int, depth_i: np.ndarray, c2w_i: np.ndarray,
                      c2w_j: np.ndarray) -> dict:
    """Per directed pair (i, j) error parameters of the bench model (deterministic in (scene_seed, i, j)).

    Returns G (2, 3, 4) (view 1 / view 2 camera-to-pair transforms with the pose and focal errors), C (2, 6)
    quadratic distortion coefficients, sz / sxy / p_out / A (2,) noise, outlier and confidence amplitudes,
    seed (2,) per-view pixel-noise seeds and scale (the pair's unknown scale)."""
    rs = np.random.RandomState(_bench_pair_seed(scene_seed, i, j, 7))
    g = abs(i - j)
    med = float(np.median(depth_i))
    scale = float(np.exp(rs.uniform(np.log(0.5), np.log(2.0))))
    a = 1.0 / (1.0 + float(np.clip(rs.normal(0, 0.025), -0.07, 0.07)))
    focal_err = np.diag([a, a, 1.0])
    dR = _rodrigues(rs.normal(0, np.deg2rad(0.25 + 0.12 * g), size=3))
    dt = rs.normal(0, med * (0.004 + 0.003 * g), size=3)
    rel = np.linalg.inv(c2w_i) @ c2w_j
    g1 = focal_err @ np.eye(3, 4)
    g2 = focal_err @ np.concatenate([dR @ rel[:3, :3], (dR @ rel[:3, 3] + dt)[:, None]], 1)
    c1 = np.concatenate([[0.0], rs.normal(0, 0.015, size=5)])
    c2 = np.concatenate([rs.normal(0, 0.005 + 0.0015 * g, size=1), rs.normal(0, 0.015 + 0.002 * g, size=5)])
    a1 = rs.uniform(14, 26)
    a2 = rs.uniform(7, 15) * np.exp(-g / 14)
    return dict(G=np.stack([g1, g2]), C=np.stack([c1, c2]), sz=np.array([0.006, 0.008 + 0.0015 * g]),
                sxy=np.array([0.0015, 0.002 + 0.0004 * g]), p_out=np.array([0.02, 0.025]), A=np.array([a1, a2]),
                seed=np.array([_bench_pair_seed(scene_seed, i, j, 1), _bench_pair_seed(scene_seed, i, j, 2)]),
                scale=scale)


def _log_depth_edges(depth: np.ndarray) -> np.ndarray:
    """(H, W) max |Δ log depth| over the existing 4-neighbours."""
    L = np.log(depth)
    e = np.zeros_like(L)
    dh, dv = np.abs(np.diff(L, axis=1)), np.abs(np.diff(L, axis=0))
    for sl, d in (((slice(None), slice(None, -1)), dh), ((slice(None), slice(1, None)), dh),
                  ((slice(None, -1),), dv), ((slice(1, None),), dv)):  # in turn: each sees the previous
        e[sl] = np.maximum(e[sl], d)
    return e


def bench_decode_view(depth: np.ndarray, dynamic: np.ndarray, focal: float, p: dict, k: int):
    """View k (0: frame i in camera i, 1: frame j in camera i) of one pair from its parameters ``p``
    (:func:`bench_pair_params`); depth (H, W) as stored (float16 in the bench), dynamic (H, W) bool.
    Returns pts (H, W, 3), conf (H, W) float32 (bench/README §3 steps 1-7)."""
    D = np.asarray(depth, np.float64)
    h, w = D.shape
    cx, cy = w / 2.0, h / 2.0
    x = np.arange(w, dtype=np.float64)[None, :]
    y = np.arange(h, dtype=np.float64)[:, None]
    ray = np.stack(np.broadcast_arrays((x - cx) / focal, (y - cy) / focal, np.ones((h, w))), -1)
    G = p["G"][k]
    P0 = np.einsum("hwc,rc->hwr", D[..., None] * ray, G[:, :3]) + G[:, 3]
    xn, yn = np.broadcast_to((x - cx) / cx, (h, w)), np.broadcast_to((y - cy) / cy, (h, w))
    C = p["C"][k]
    delta = C[0] + C[1] * xn + C[2] * yn + C[3] * xn * yn + C[4] * xn**2 + C[5] * yn**2
    P1 = P0 * (1.0 + delta)[..., None]
    ew = 1.0 - np.exp(-_log_depth_edges(D) / 0.08)
    rs = np.random.RandomState(int(p["seed"][k]))
    n = rs.standard_normal((h, w, 3))
    u, g, b = rs.random_sample((h, w)), rs.standard_normal((h, w)), rs.random_sample((h, w))
    P2 = P1 + (P1[..., 2] * (1.0 + 3.0 * ew))[..., None] * n * np.array([p["sxy"][k], p["sxy"][k], p["sz"][k]])
    out = u < p["p_out"][k]
    P3 = np.where(out[..., None], P2 * np.exp(0.35 * g)[..., None], P2)
    c = p["A"][k] * np.exp(-0.25 * (n**2).sum(-1)) * (1.0 - 0.85 * ew) * np.exp(-np.abs(delta) / 0.04)
    if k == 1:
        with np.errstate(divide="ignore", invalid="ignore"):
            xp = focal * P0[..., 0] / P0[..., 2] + cx
            yp = focal * P0[..., 1] / P0[..., 2] + cy
        oov = (P0[..., 2] <= 0) | ~(xp >= 0) | ~(xp <= w - 1) | ~(yp >= 0) | ~(yp <= h - 1)
        c = np.where(oov, 0.35 * c, c)
        c = np.where(dynamic, 0.6 * c, c)
    else:
        c = np.where(dynamic, 0.85 * c, c)
    c = np.where(out & (b < 0.75), 0.4 * b, c)
    return (p["scale"] * P3).astype(np.float32), (1.0 + c).astype(np.float32)


def simulate_bench_predictions(depth: np.ndarray, dynamic: np.ndarray, c2w: np.ndarray, focal: float,
                               edges: np.ndarray, seed: int) -> dict:
    """pts1/conf1/pts2/conf2 (E, H, W, 3)/(E, H, W) float32 of the bench error model.

    depth (N, H, W) z-depth (the bench uses its float16 values), dynamic (N, H, W) bool, c2w (N, 4, 4),
    shared focal with the principal point at (W/2, H/2), edges (E, 2). Each directed pair depends only on
    (seed, i, j), not on the edge list."""
    depth = np.asarray(depth)
    n, h, w = depth.shape
    edges = np.asarray(edges)
    out = {k: np.empty((len(edges), h, w, 3), np.float32) for k in ("pts1", "pts2")}
    out.update({k: np.empty((len(edges), h, w), np.float32) for k in ("conf1", "conf2")})
    for e, (i, j) in enumerate(edges):
        i, j = int(i), int(j)
        p = bench_pair_params(seed, i, j, depth[i].astype(np.float64), c2w[i], c2w[j])
        for k, v in ((0, i), (1, j)):
            out[f"pts{k + 1}"][e], out[f"conf{k + 1}"][e] = bench_decode_view(depth[v], dynamic[v], focal, p, k)
    return out
