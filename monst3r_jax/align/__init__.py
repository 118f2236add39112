"""Global alignment of pairwise pointmaps (PIPELINE §5): `global_align` and what it is configured with.

The names a user needs, imported lazily (``from monst3r_jax.align import AlignConfig`` loads neither JAX nor a
solver); the building blocks live in the submodules (``params``, ``objective``, ``mst``, ``window``, ...).
"""

from __future__ import annotations

from monst3r_jax.lazy import lazy_exports

_EXPORTS = {
    "AlignConfig": "monst3r_jax.align.config",
    "global_align": "monst3r_jax.align.api",
    "AlignResult": "monst3r_jax.align.result",
    "Preset": "monst3r_jax.align.result",
    "Hold": "monst3r_jax.align.hold",
    "LMConfig": "monst3r_jax.align.lm",
    "LMSolver": "monst3r_jax.align.lm",
    "AdamSolver": "monst3r_jax.align.adam",
    "OptxSolver": "monst3r_jax.align.lm_optx",
    "Solution": "monst3r_jax.align.solution",
    "Stop": "monst3r_jax.align.solution",
    "PairsData": "monst3r_jax.align.pairs_io",
    "load_pairs": "monst3r_jax.align.pairs_io",
    "save_pairs": "monst3r_jax.align.pairs_io",
    "make_pairs": "monst3r_jax.align.graph",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
