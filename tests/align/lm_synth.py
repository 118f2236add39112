"""Tiny synthetic global-alignment problems for the LM tests (exact GT + simulated predictions).

A few frames of the bench scene room_orbit, subsampled (the depth map is simply used as a smaller
image with focal f/stride and principal point (W/2, H/2), so the scene stays exactly consistent),
predictions from ``monst3r_jax.simulate.simulate_pair_predictions`` and, as optical flow, the exact
ego-motion flow of the GT (so with noise=0 and no temporal term the exact solution has objective ~0).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from conftest import shared_path

from monst3r_jax.align.lm_blocks import n_cams, retract
from monst3r_jax.align.pairs_io import PairsData
from monst3r_jax.align.params import encode_params
from monst3r_jax.geometry.egoflow import ego_flow
from monst3r_jax.simulate import simulate_pair_predictions


def problem(frames=(0, 2, 4, 6), stride=12, wcrop=240, seed=0, noise=0.0, flow=True, flow_noise=0.0):
    """Returns (pairs: PairsData, exact: AlignParams, gt: dict(depth, c2w, f) in the exact gauge)."""
    gt = np.load(shared_path("bench", "scenes", "room_orbit", "gt.npz"))
    d = gt["depth"][list(frames), :, :wcrop][:, ::stride, ::stride].astype(np.float64)
    c2w = gt["c2w"][list(frames)].astype(np.float64)
    n, h, w = d.shape
    f = float(gt["K"][0, 0]) / stride
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    edges = np.array([(i, j) for i in range(n) for j in range(n) if i != j], np.int32)
    sim = simulate_pair_predictions(d, c2w, K, edges, None, seed=seed, noise=noise)
    # the pair scales of the simulation (exact with noise=0: pts1 is frame i in camera i, scaled)
    scales = np.array([np.median(sim["pts1"][k][..., 2] / d[i]) for k, (i, _) in enumerate(edges)])
    kw = {}
    if flow:
        c2 = jnp.asarray(c2w, jnp.float32)
        dd = jnp.asarray(d, jnp.float32)
        Km = jnp.broadcast_to(jnp.asarray(K, jnp.float32), (len(edges), 3, 3))
        fij = np.asarray(ego_flow(dd[edges[:, 0]], Km, Km, c2[edges[:, 0]], c2[edges[:, 1]]))
        fji = np.asarray(ego_flow(dd[edges[:, 1]], Km, Km, c2[edges[:, 1]], c2[edges[:, 0]]))
        rng = np.random.default_rng(seed + 100)
        fij = fij + flow_noise * rng.standard_normal(fij.shape).astype(np.float32)
        fji = fji + flow_noise * rng.standard_normal(fji.shape).astype(np.float32)
        kw = dict(flow_ij=fij, flow_ji=fji, dynamic_masks=np.zeros((n, h, w), bool))
    pairs = PairsData(edges=edges, pts1=sim["pts1"], conf1=sim["conf1"], pts2=sim["pts2"], conf2=sim["conf2"],
                      images=np.zeros((n, h, w, 3), np.uint8), **kw).validate("lm_synth")
    # exact solution in the official gauge: geometric mean of the pair scales = 0.5
    k = 0.5 * np.exp(np.mean(np.log(scales)))
    s = k / scales
    c2w_k = c2w.copy()
    c2w_k[:, :3, 3] *= k
    exact = encode_params(c2w_k, f, d * k, (c2w_k[edges[:, 0], :3, :3], c2w_k[edges[:, 0], :3, 3], s))
    return pairs, exact, dict(depth=d * k, c2w=c2w_k, f=f)


def perturb(p, seed=1, rot_deg=2.0, trans=0.05, depth=0.05, focal=0.05, pair=0.03):
    """Random tangent perturbation of every parameter (no frame held)."""
    rng = np.random.default_rng(seed)
    n, e = p.poses.shape[0], p.pw_poses.shape[0]
    dc = np.zeros(n_cams(n, e))
    dc[: 6 * n] = np.concatenate([rng.normal(0, np.deg2rad(rot_deg), (n, 3)), rng.normal(0, trans, (n, 3))],
                                 1).ravel()
    dc[6 * n] = 20 * rng.normal(0, focal)
    dq = np.concatenate([rng.normal(0, np.deg2rad(rot_deg), (e, 3)), rng.normal(0, trans, (e, 3)),
                         rng.normal(0, pair, (e, 1))], 1)
    dc[6 * n + 1:] = dq.ravel()
    dl = rng.normal(0, depth, p.log_depth.shape)
    dt = p.log_depth.dtype
    return retract(p, jnp.asarray(dc, dt), jnp.asarray(dl, dt), -1)
