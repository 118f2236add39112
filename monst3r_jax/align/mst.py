"""MST initialisation of the global alignment (PIPELINE §5.8, bench README §8.7).

1. Edge score = mean(conf1) * mean(conf2) (raw conf). scipy's ``minimum_spanning_tree`` of the negated
   scores (both directions in one N x N matrix) keeps, for each tree link, the stronger direction.
2. The strongest tree edge (i*, j*) seeds the world = camera i*: pts3d[i*] = pred1, pts3d[j*] = pred2,
   pose[i*] = I, focal[i*] = Weiszfeld(pred1).
3. Remaining tree edges, strongest first: if i is placed, conf1-weighted Sim(3) Procrustes of pred1 onto
   pts3d[i] places pts3d[j] (and pose[i] = [R | T] if unset); else if j is placed, the same through pred2;
   otherwise the edge goes to the back of the queue. A missing focal[i] is estimated when the edge is
   popped -- in the official code from pred1 of the *previously processed* edge (a stale variable):
   ``parity=True`` keeps that quirk, the default uses the popped edge itself.
4. Missing focals: all edges best to worst, focal[i] = Weiszfeld(pred1). Missing poses: PnP-RANSAC of
   pts3d[i] (mask im_conf > min_conf_thr) with the known focal; identity on failure.
5. ``init_from_pts3d``: every pair pose = Procrustes(pred1[e] -> pts3d[i_e], conf1) stored as
   (q, signed_log1p(T/s), ln s); then translations and points are scaled by exp(ln 0.5 - mean ln s);
   depth = z of pts3d[n] in camera n; focal = mean of the per-frame focals when shared.

PnP: ``pnp='cv2'`` (default) is the official cv2.solvePnPRansac call (10 iterations, SQPNP, 5 px);
``pnp='jax'`` uses :func:`monst3r_jax.geometry.pnp.fast_pnp` (pure JAX RANSAC; poses within a few tenths of
a degree of cv2's on the bench, not bit-exact, bench README §7).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import minimum_spanning_tree

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.pairs_io import PairsData
from monst3r_jax.align.params import BASE_SCALE, AlignParams, encode_params
from monst3r_jax.geometry.focal import estimate_focal_knowing_depth
from monst3r_jax.geometry.pair_viewer import cv2_pnp
from monst3r_jax.geometry.pnp import jitted_fast_pnp
from monst3r_jax.geometry.procrustes import rigid_points_registration
from monst3r_jax.jit import tuned_jit
from monst3r_jax.utils import to_device_shared


class MSTInit(NamedTuple):
    params: AlignParams  # the initial optimiser parameters
    tree_edges: np.ndarray  # (N-1, 2) tree edges in processing order
    focals: np.ndarray  # (N,) per-frame focal estimates before averaging
    poses: np.ndarray  # (N, 4, 4) cam-to-world before the scale normalisation
    scores: np.ndarray  # (E,) edge scores mean(conf1) * mean(conf2)
    pnp_frames: list  # frames whose pose came from PnP


def edge_scores(pairs: PairsData) -> np.ndarray:
    """(E,) mean(conf1[e]) * mean(conf2[e]) in float64 of float32 means (as the official .mean())."""
    m1 = pairs.conf1.reshape(pairs.n_edges, -1).mean(1, dtype=np.float32)
    m2 = pairs.conf2.reshape(pairs.n_edges, -1).mean(1, dtype=np.float32)
    return (m1 * m2).astype(np.float64)


def image_confidence(pairs: PairsData) -> np.ndarray:
    """(N, H, W) per-frame max of the raw conf over all its occurrences (official im_conf)."""
    n, (h, w) = pairs.n_frames, pairs.hw
    out = np.zeros((n, h, w), np.float32)
    for e, (i, j) in enumerate(pairs.edges.tolist()):
        np.maximum(out[i], pairs.conf1[e], out=out[i])
        np.maximum(out[j], pairs.conf2[e], out=out[j])
    return out


# persist: in a new process these load as executables, not traced and lowered again (monst3r_jax.aot)
@functools.partial(tuned_jit, tuned=False, persist=True)
def _focal_jit(pts):
    h, w = pts.shape[:2]
    return estimate_focal_knowing_depth(pts[None], jnp.array([[w / 2.0, h / 2.0]], pts.dtype))[0]


def _focal(pts) -> float:
    """Weiszfeld focal of one camera-frame pointmap (H, W, 3), pp = (W/2, H/2)."""
    return float(_focal_jit(jnp.asarray(pts, jnp.float32)))


_procrustes = tuned_jit(rigid_points_registration, tuned=False, persist=True)
# one program instead of ~40 eager ops, each looked up and loaded again in every new process
_encode = tuned_jit(encode_params, static_argnames=("shared_focal",), tuned=False, persist=True)


def _register(src, dst, conf):
    s, R, T = _procrustes(jnp.asarray(src.reshape(-1, 3)), jnp.asarray(dst.reshape(-1, 3)),
                          jnp.asarray(conf.reshape(-1)))
    return float(s), np.asarray(R, np.float64), np.asarray(T, np.float64)


def spanning_tree(pairs: PairsData, scores: np.ndarray) -> list[tuple[float, int, int]]:
    """Tree edges as (score, i, j) sorted ascending (the official pop order is from the end)."""
    n = pairs.n_frames
    rows, cols = pairs.edges[:, 0], pairs.edges[:, 1]
    graph = sp.coo_matrix((-scores, (rows, cols)), shape=(n, n)).tocsr()
    msp = minimum_spanning_tree(graph).tocoo()
    return sorted(zip((-msp.data).tolist(), msp.row.tolist(), msp.col.tolist()))


def _pnp(pts3d, focal, mask, method: str, key, niter_cv2: int):
    """-> (focal, c2w (4,4) float64, ok). 'cv2': the official solvePnPRansac (SQPNP, 5 px, niter_cv2
    iterations); 'jax': geometry.pnp.fast_pnp (pure JAX RANSAC, its default hypothesis count)."""
    if method == "cv2":
        h, w = pts3d.shape[:2]
        if focal is None:  # official: try the 21-value grid, keep the most inliers
            raise NotImplementedError("mst_init(pnp='cv2') with an unknown focal; use pnp='jax'")
        if int(mask.sum()) < 4:
            return focal, np.eye(4), False
        c2w, ok = cv2_pnp(pts3d.astype(np.float32), mask, focal, (w / 2.0, h / 2.0), iterations=niter_cv2)
        return focal, np.asarray(c2w, np.float64), ok
    key = jax.random.key(0) if key is None else key  # fast_pnp's default, made explicit for the jit
    pts, msk = jnp.asarray(pts3d, jnp.float32), jnp.asarray(mask)
    if focal is None:  # focal search over the official grid
        f, c2w, ok = jitted_fast_pnp(search_focal=True)(pts, msk, key)
    else:
        f, c2w, ok = jitted_fast_pnp()(pts, msk, key, jnp.float32(focal))
    return float(f), np.asarray(c2w, np.float64), bool(ok)


def mst_init(pairs: PairsData, cfg: AlignConfig | None = None, parity: bool = True, pnp: str = "cv2",
             niter_pnp: int = 10, pnp_key=None) -> MSTInit:
    """Official MST initialisation -> initial :class:`AlignParams` (module docstring).

    Args:
      pairs: validated pairwise predictions; cfg: min_conf_thr and shared_focal are used;
      parity: keep the stale-focal quirk of the official loop (default True: the official init);
      pnp: 'cv2' (official solvePnPRansac, ``niter_pnp`` = 10 iterations, deterministic) or 'jax'
        (geometry.pnp.fast_pnp; ``pnp_key`` seeds it, default key 0).
    """
    cfg = cfg or AlignConfig()
    if pnp not in ("cv2", "jax"):
        raise ValueError(f"mst_init: pnp must be 'cv2' or 'jax', got {pnp!r}")
    n = pairs.n_frames
    eid = {(int(i), int(j)): e for e, (i, j) in enumerate(pairs.edges.tolist())}
    scores = edge_scores(pairs)
    todo = spanning_tree(pairs, scores)
    if len(todo) != n - 1:
        raise ValueError(f"mst_init: the pair graph is not connected ({len(todo) + 1} of {n} frames reachable)")
    pts3d: list = [None] * n
    poses: list = [None] * n
    focals: list = [None] * n

    _, i, j = todo.pop()
    e = eid[(i, j)]
    pts3d[i], pts3d[j] = pairs.pts1[e].astype(np.float64), pairs.pts2[e].astype(np.float64)
    done = {i, j}
    poses[i] = np.eye(4)
    focals[i] = _focal(pairs.pts1[e])
    tree = [(i, j)]
    last = e  # the official loop's variable, updated only when an edge is processed
    while todo:
        score, i, j = todo.pop()
        if focals[i] is None:
            focals[i] = _focal(pairs.pts1[last if parity else eid[(i, j)]])
        e = eid[(i, j)]
        if i in done or j in done:
            src, dst, conf, other = ((pairs.pts1[e], pts3d[i], pairs.conf1[e], pairs.pts2[e]) if i in done
                                     else (pairs.pts2[e], pts3d[j], pairs.conf2[e], pairs.pts1[e]))
            s, R, T = _register(src, dst, conf)
            placed = s * other.astype(np.float64) @ R.T + T
            if i in done:
                pts3d[j] = placed
                done.add(j)
            else:
                pts3d[i] = placed
                done.add(i)
            tree.append((i, j))
            last = e
            if poses[i] is None:
                poses[i] = np.eye(4)
                poses[i][:3, :3], poses[i][:3, 3] = R, T
        else:
            todo.insert(0, (score, i, j))  # retry after the others

    for e in np.argsort(-scores, kind="stable").tolist():  # best to worst
        i = int(pairs.edges[e, 0])
        if focals[i] is None:
            focals[i] = _focal(pairs.pts1[e])
    im_conf = image_confidence(pairs)
    pnp_frames = []
    for i in range(n):
        if poses[i] is None:
            key = jax.random.key(0) if pnp_key is None else jax.random.fold_in(pnp_key, i)
            f, c2w, ok = _pnp(pts3d[i], focals[i], im_conf[i] > cfg.min_conf_thr, pnp, key, niter_pnp)
            poses[i] = c2w if ok else np.eye(4)
            focals[i] = f if focals[i] is None else focals[i]
            pnp_frames.append(i)

    return _from_pts3d(pairs, cfg, pts3d, np.stack(poses), np.asarray(focals, np.float64), tree, scores,
                       pnp_frames)


@functools.partial(tuned_jit, static_argnames=("chunk",), tuned=False, persist=True)
def _pair_registration(pts1, world, ei, conf1, chunk: int):
    """Weighted Sim(3) of every edge's view-1 points onto its frame's world points, ``chunk`` edges at a time
    (a vmap over all E edges holds ~5 (E, P, 3) temporaries)."""
    e = pts1.shape[0]
    ep = -(-e // chunk) * chunk
    rows = jnp.minimum(jnp.arange(ep), e - 1).reshape(-1, chunk)  # padding repeats the last edge (dropped)

    def one(r):
        return jax.vmap(rigid_points_registration)(pts1[r], world[ei[r]], conf1[r])

    s, R, T = jax.lax.map(one, rows)
    return s.reshape(ep)[:e], R.reshape(ep, 3, 3)[:e], T.reshape(ep, 3)[:e]


def _from_pts3d(pairs, cfg, pts3d, poses, focals, tree, scores, pnp_frames) -> MSTInit:
    """Official init_from_pts3d: pair poses by Procrustes, scale normalisation, depths, focal."""
    e_all = pairs.n_edges
    h, w = pairs.hw
    ei = pairs.edges[:, 0]
    world = jnp.asarray(np.stack(pts3d).astype(np.float32)).reshape(-1, h * w, 3)  # (N, P, 3)
    s, R, T = _pair_registration(to_device_shared(pairs.pts1).reshape(e_all, h * w, 3), world,
                                 jnp.asarray(ei, jnp.int32), to_device_shared(pairs.conf1).reshape(e_all, -1),
                                 chunk=cfg.chunk_size)
    k = float(np.exp(np.log(BASE_SCALE) - np.mean(np.log(np.asarray(s, np.float64)))))
    c2w = poses.copy()
    c2w[:, :3, 3] *= k
    pts = np.stack(pts3d) * k  # (N, H, W, 3) world points
    rel = np.einsum("nji,nhwj->nhwi", c2w[:, :3, :3], pts - c2w[:, None, None, :3, 3])
    depth = rel[..., 2]
    params = _encode(c2w, focals, depth, (R, T, s), shared_focal=cfg.shared_focal)
    return MSTInit(params=params, tree_edges=np.asarray(tree, np.int32), focals=focals, poses=poses,
                   scores=scores, pnp_frames=pnp_frames)
