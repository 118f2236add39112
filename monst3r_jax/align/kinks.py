"""Distances of an alignment optimum from the objective's kinks (where the implicit adjoint does not apply)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.objective import AlignData
from monst3r_jax.align.params import AlignParams, cam_to_world, focal_values, pair_transforms, principal_point
from monst3r_jax.geometry.camera import depth_to_points, transform_points


def nonsmooth_margins(p: AlignParams, data: AlignData, cfg: AlignConfig) -> dict:
    """Distances of ``p`` from the objective's kinks (host floats): ``align`` = min ||r|| over the alignment
    residuals with positive weight, ``temporal_rot`` / ``temporal_trans`` = min ||R_rel - I||_F / ||t_rel||
    over consecutive frames (inf for one frame). Where one is ~0 the optimum sits on a kink and the implicit
    derivative (which differentiates the norm as if smooth there) is not the derivative of the re-solve."""
    n, h, w = p.log_depth.shape
    e = p.pw_poses.shape[0]
    c2w = cam_to_world(p)
    pp = jnp.broadcast_to(principal_point((h, w), p.log_depth.dtype), (n, 2))
    world = transform_points(c2w, depth_to_points(jnp.exp(p.log_depth), focal_values(p), pp))  # (N, H, W, 3)
    P = pair_transforms(p, cfg.norm_pw_scale)

    def edge(k):  # one edge at a time: no (E, H, W, 3) temporaries
        big = jnp.asarray(jnp.inf, world.dtype)
        out = []
        for fr, pred, conf in ((data.ei, data.pred_i, data.conf_i), (data.ej, data.pred_j, data.conf_j)):
            r = jnp.linalg.norm(world[fr[k]] - transform_points(P[k], pred[k]), axis=-1)
            out.append(jnp.min(jnp.where(conf[k] > 1, r, big)))  # weight ln conf > 0
        return jnp.minimum(*out)

    align = float(jnp.min(jax.lax.map(edge, jnp.arange(e))))
    if n < 2:
        return dict(align=align, temporal_rot=float("inf"), temporal_trans=float("inf"))
    R, t = c2w[:, :3, :3], c2w[:, :3, 3]
    rrel = jnp.einsum("nji,njk->nik", R[:-1], R[1:]) - jnp.eye(3, dtype=R.dtype)
    trel = jnp.einsum("nji,nj->ni", R[:-1], t[1:] - t[:-1])
    return dict(align=align, temporal_rot=float(jnp.min(jnp.linalg.norm(rrel.reshape(n - 1, 9), axis=-1))),
                temporal_trans=float(jnp.min(jnp.linalg.norm(trel, axis=-1))))
