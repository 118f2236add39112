"""SAM2.1 (hiera) in Flax, as MonST3R uses it to refine its dynamic masks.

Public surface (imported lazily): ``SAM2Config``, ``sam2_config``, ``load_sam2``, ``save_sam2``,
``refine_dynamic_masks``. Modules: ``config`` (sizes, variants, yaml), ``hiera`` / ``neck`` / ``image_encoder``
(the backbone), ``keys_encoder`` + ``load`` (released checkpoints, orbax), ``resize`` (torch-exact resampling).
"""

from __future__ import annotations

from monst3r_jax.lazy import lazy_exports

_EXPORTS = {
    "SAM2Config": "monst3r_jax.sam2.config",
    "sam2_config": "monst3r_jax.sam2.yaml_config",
    "load_sam2": "monst3r_jax.sam2.load",
    "save_sam2": "monst3r_jax.sam2.load",
    "refine_dynamic_masks": "monst3r_jax.sam2.refine",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
