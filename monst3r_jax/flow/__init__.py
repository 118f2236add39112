"""Optical flow for the flow loss and the motion masks (PIPELINE §5.5).

* :class:`FlowBackend` - the protocol every backend follows; :class:`CallableFlow` wraps a pair function.
* :class:`DISFlow` - default: OpenCV DIS (medium preset) on grey frames, as the bench's official run.
* :func:`occlusion_valid_mask` - the official OccMask validity (computed but unused by the official losses).
* Learned networks (Flax): :class:`SEARAFT` (MonST3R's ``RAFT2``, spring-M) and :class:`RAFTv1` (basic /
  small), configs :class:`SeaRaftConfig` / :class:`RaftV1Config` / :func:`flow_variant`, checkpoints
  :func:`load_flow_model` / :func:`save_flow_model`::

      model, variables = load_flow_model("Tartan-C-T-TSKH-spring540x960-M.pth")
      flow = model.apply(variables, image1, image2, iters=20)   # (B,H,W,3) in [0,255] -> (B,H,W,2) (dx, dy)

* :class:`RAFTFlow` - the FlowBackend running such a network on every edge (batched, jitted, sharded).

Names are imported lazily (the networks pull in flax, DIS pulls in OpenCV).
"""

from __future__ import annotations

from monst3r_jax.lazy import lazy_exports

_EXPORTS = {
    "FlowBackend": "monst3r_jax.flow.base",
    "CallableFlow": "monst3r_jax.flow.base",
    "check_flow_inputs": "monst3r_jax.flow.base",
    "round_float16": "monst3r_jax.flow.base",
    "DISFlow": "monst3r_jax.flow.dis",
    "dis_flow_pair": "monst3r_jax.flow.dis",
    "occlusion_valid_mask": "monst3r_jax.flow.occlusion",
    "SeaRaftConfig": "monst3r_jax.flow.flow_config",
    "RaftV1Config": "monst3r_jax.flow.flow_config",
    "flow_variant": "monst3r_jax.flow.flow_config",
    "SEARAFT": "monst3r_jax.flow.sea_raft",
    "RAFTv1": "monst3r_jax.flow.raft_v1",
    "load_flow_model": "monst3r_jax.flow.flow_load",
    "save_flow_model": "monst3r_jax.flow.flow_load",
    "init_flow_model": "monst3r_jax.flow.flow_params",
    "build_flow_model": "monst3r_jax.flow.flow_params",
    "RAFTFlow": "monst3r_jax.flow.raft_backend",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
