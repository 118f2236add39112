"""monst3r-jax: MonST3R / DUSt3R in JAX and Flax.

The public API, kept small on purpose (submodules hold the rest):

* network: ``ModelConfig``, ``model_config``, ``AsymmetricCroCo3DStereo``, ``load_model``, ``save_model``,
  ``pairwise_inference``
* video graph and alignment: ``make_pairs``, ``PairsData``, ``load_pairs``, ``save_pairs``, ``AlignConfig``,
  ``global_align``, ``AlignResult``, ``LMConfig``
* end to end: ``PipelineConfig``, ``reconstruct``, ``Reconstruction``, ``write_output_folder``, ``load_frames``

Names are imported lazily so that ``import monst3r_jax`` (and the CLI's ``--help``) stays fast.
"""

from __future__ import annotations

from monst3r_jax.lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    "ModelConfig": "monst3r_jax.config",
    "model_config": "monst3r_jax.config",
    "AsymmetricCroCo3DStereo": "monst3r_jax.model",
    "load_model": "monst3r_jax.io.checkpoint",
    "save_model": "monst3r_jax.io.checkpoint",
    "pairwise_inference": "monst3r_jax.inference",
    "make_pairs": "monst3r_jax.align.graph",
    "PairsData": "monst3r_jax.align.pairs_io",
    "load_pairs": "monst3r_jax.align.pairs_io",
    "save_pairs": "monst3r_jax.align.pairs_io",
    "AlignConfig": "monst3r_jax.align.config",
    "global_align": "monst3r_jax.align.api",
    "AlignResult": "monst3r_jax.align.result",
    "LMConfig": "monst3r_jax.align.lm",
    "PipelineConfig": "monst3r_jax.pipeline",
    "reconstruct": "monst3r_jax.pipeline",
    "Reconstruction": "monst3r_jax.reconstruction",
    "write_output_folder": "monst3r_jax.outputs",
    "load_frames": "monst3r_jax.images",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
