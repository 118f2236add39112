"""`tuned_jit`: `jax.jit` with per-function XLA:CPU compiler options for the geometry/alignment kernels.

Why: jaxlib 0.10's CPU backend routes eligible elementwise/reduction fusions to YNNPACK and matmuls to
XNNPACK by default. For the alignment kernels (long pixel axes, many small fused expressions, K-heavy
GEMMs such as (207, 36864) @ (36864, 207)) both are slower than XLA's own loop emitter and Eigen GEMM
on the 2-core Xeon we test on: the LM per-frame system ran 1.7x faster without YNN fusions and its
Schur GEMM 2.2x faster without XNNPACK (measured side by side, `benchmarks/align_lm.py`, BENCHMARKS.md).
The options are applied per function (``jax.jit(..., compiler_options=...)``), never process-wide, and
only when the default backend is the CPU (on GPU/TPU the function is a plain ``jax.jit``).
``MONST3R_JAX_DEFAULT_XLA=1`` turns the tuning off (plain jit everywhere) for comparisons.
"""

from __future__ import annotations

import functools
import os

import jax

CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_use_xnnpack": False}


def compiler_options() -> dict | None:
    if os.environ.get("MONST3R_JAX_DEFAULT_XLA", "") not in ("", "0"):
        return None
    return dict(CPU_OPTIONS) if jax.default_backend() == "cpu" else None


def tuned_jit(fun=None, **jit_kwargs):
    """Decorator like ``jax.jit`` (same keyword arguments); the backend is looked up at the first call,
    so importing a module that uses it does not initialise JAX."""
    if fun is None:
        return functools.partial(tuned_jit, **jit_kwargs)
    cache: dict = {}

    @functools.wraps(fun)
    def wrapped(*args, **kwargs):
        f = cache.get("jit")
        if f is None:
            f = cache["jit"] = jax.jit(fun, compiler_options=compiler_options(), **jit_kwargs)
        return f(*args, **kwargs)

    wrapped.lower = lambda *a, **k: (cache.get("jit") or cache.setdefault(
        "jit", jax.jit(fun, compiler_options=compiler_options(), **jit_kwargs))).lower(*a, **k)
    return wrapped
