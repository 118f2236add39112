"""SAM2.1 (hiera) in Flax, as MonST3R uses it to refine its dynamic masks.

Public surface (imported lazily): ``SAM2Config``, ``sam2_config``, ``load_sam2``, ``save_sam2``,
``refine_dynamic_masks``. Modules: ``config`` (sizes, variants, yaml), ``hiera`` / ``neck`` / ``image_encoder``
(the backbone), ``keys_encoder`` + ``load`` (released checkpoints, orbax), ``resize`` (torch-exact resampling).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "SAM2Config": "monst3r_jax.sam2.config",
    "sam2_config": "monst3r_jax.sam2.yaml_config",
    "load_sam2": "monst3r_jax.sam2.load",
    "save_sam2": "monst3r_jax.sam2.load",
    "refine_dynamic_masks": "monst3r_jax.sam2.refine",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'monst3r_jax.sam2' has no attribute {name!r}")
