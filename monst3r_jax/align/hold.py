"""`Hold`: which coordinates of the alignment stay at their values (held values and the gauge), built once.

Every solver and the implicit adjoint read the held coordinates from one `Hold`, so they solve (and
differentiate) the same problem:

* **held values** (``poses``, ``depths``, ``focal``): frames whose pose / depths and the focal stay at their
  values in the parameters: window-wise mode's frozen overlap frames, a previous output's preset frames,
  known intrinsics (``Hold.frames(n, focal=True)`` + preset focal) or known poses (``poses=True`` + preset
  poses, `params.set_frames`).
* **gauge** (`Hold.with_gauge`, for the second-order solvers and the adjoint; Adam, like the official
  optimiser, moves every free coordinate): the objective is invariant to a rigid world motion, so one
  ``gauge_frame``'s pose is held unless a held pose fixes it; and to a common shift of the raw pair
  log-scales sigma, so ``pair_scale`` (sigma_0) is held unless that shift is a physical unknown, i.e.
  without the geometric-mean normalisation (``norm_pw_scale=False``) and with held values that fix the world
  scale (a held depth map, or two held poses).

The camera vector these masks index is the LM tangent vector ``(6 per frame (rotation, translation), 1
focal, 7 per pair (rotation, translation, log-scale))``, K = 6N + 1 + 7E (`lm_blocks.n_cams`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.params import AlignParams


def _frames(sel, n: int, name: str) -> tuple[bool, ...]:
    """None / False (none), True (all), frame indices or an (N,) bool mask -> (N,) tuple of bools."""
    m = np.zeros(n, bool)
    if sel is None or sel is False:
        return tuple(m.tolist())
    if sel is True:
        return tuple((~m).tolist())
    sel = np.asarray(sel)
    if sel.dtype == bool:
        if sel.shape != (n,):
            raise ValueError(f"{name}: bool frame mask must be ({n},), got {sel.shape}")
        return tuple(sel.tolist())
    sel = sel.astype(int).reshape(-1)
    if sel.size and (sel.min() < 0 or sel.max() >= n):
        raise ValueError(f"{name} must be in 0..{n - 1}, got {sel.tolist()}")
    m[sel] = True
    return tuple(m.tolist())


class Held(NamedTuple):
    """A `Hold` as arrays for a jitted kernel (a pytree; `Hold.arrays`)."""

    pose: jnp.ndarray  # (N,) bool, the gauge frame included
    depth: jnp.ndarray  # (N,) bool
    camera: jnp.ndarray  # (K,) bool over the LM camera vector


@dataclasses.dataclass(frozen=True)
class Hold:
    """Held coordinates (hashable: usable as a static argument). Build with `Hold.frames`."""

    poses: tuple[bool, ...]  # (N,) pose held at its value
    depths: tuple[bool, ...]  # (N,) depth map held at its value
    focal: bool = False  # the (shared) focal held
    gauge_frame: int | None = None  # pose held only to fix the rigid gauge (`with_gauge`)
    pair_scale: bool = False  # sigma_0 held (the common pair log-scale; `with_gauge`)

    @classmethod
    def frames(cls, n: int, frozen=None, poses=None, depths=None, focal: bool = False,
               name: str = "frozen_frames") -> Hold:
        """Held values for ``n`` frames: ``frozen`` holds pose AND depths; ``poses`` / ``depths`` one of them
        (each None, True, indices or an (N,) bool mask)."""
        f = np.asarray(_frames(frozen, n, name))
        return cls(poses=tuple((f | np.asarray(_frames(poses, n, "held poses"))).tolist()),
                   depths=tuple((f | np.asarray(_frames(depths, n, "held depths"))).tolist()), focal=bool(focal))

    @property
    def n(self) -> int:
        return len(self.poses)

    @property
    def any_values(self) -> bool:
        """Whether any value is held (beyond the gauge)."""
        return any(self.poses) or any(self.depths) or self.focal

    def with_gauge(self, params, norm_pw_scale: bool, fixed_frame: int | None = None) -> Hold:
        """This hold plus the gauge (module docstring). ``fixed_frame``: the gauge frame when no pose is held
        (None: this hold's gauge frame if it has one, else the frame with the smallest stored translation,
        the MST world camera)."""
        n = self.n
        gauge = None
        if not any(self.poses):
            if fixed_frame is None:
                fixed_frame = self.gauge_frame
            if fixed_frame is None:
                fixed_frame = int(np.argmin(np.abs(np.asarray(params.poses)[:, 4:7]).sum(-1)))
            if not 0 <= int(fixed_frame) < n:
                raise ValueError(f"fixed_frame must be in 0..{n - 1}, got {fixed_frame}")
            gauge = int(fixed_frame)
        scale_fixed = any(self.depths) or sum(self.poses) >= 2
        return dataclasses.replace(self, gauge_frame=gauge, pair_scale=bool(norm_pw_scale or not scale_fixed))

    @property
    def pose_fixed(self) -> np.ndarray:
        """(N,) bool: held poses, the gauge frame included."""
        m = np.asarray(self.poses, bool).copy()
        if self.gauge_frame is not None:
            m[self.gauge_frame] = True
        return m

    @property
    def depth_fixed(self) -> np.ndarray:
        """(N,) bool."""
        return np.asarray(self.depths, bool)

    def camera_fixed(self, n_pairs: int) -> np.ndarray:
        """(K,) bool over the LM camera vector (module docstring)."""
        n = self.n
        fixed = np.concatenate([np.repeat(self.pose_fixed, 6), [self.focal], np.zeros(7 * n_pairs, bool)])
        fixed[6 * n + 1 + 6] = self.pair_scale
        return fixed

    def arrays(self, n_pairs: int) -> Held:
        return Held(pose=jnp.asarray(self.pose_fixed), depth=jnp.asarray(self.depth_fixed),
                    camera=jnp.asarray(self.camera_fixed(n_pairs)))

    def freeze_tree(self) -> AlignParams | None:
        """Boolean `AlignParams` pytree (True = held) for a first-order solver, or None when nothing is held.
        The gauge is not part of it (the official optimiser moves every free coordinate)."""
        if not self.any_values:
            return None
        return AlignParams(pw_poses=jnp.full((1, 1), False), log_depth=jnp.asarray(self.depth_fixed)[:, None, None],
                           poses=jnp.asarray(np.asarray(self.poses, bool))[:, None],
                           focals=jnp.full((1,), self.focal))
