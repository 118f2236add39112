"""`tuned_jit`: `jax.jit` with per-function XLA:CPU compiler options for the geometry/alignment kernels.

Why: jaxlib 0.10's CPU backend routes eligible elementwise/reduction fusions to YNNPACK and matmuls to
XNNPACK by default. For the alignment kernels (long pixel axes, many small fused expressions, K-heavy
GEMMs such as (207, 36864) @ (36864, 207)) both are slower than XLA's own loop emitter and Eigen GEMM
on a 2-core Xeon: the LM per-frame system ran 1.7x faster without YNN fusions and its Schur GEMM 2.2x
faster without XNNPACK (`python benchmarks/align_lm.py`, side by side). The vmapped PnP-RANSAC gains
1.1-1.5x too (`python benchmarks/pnp.py --xla default,tuned`), so its jitted entry points
(geometry/pair_viewer.py, pipeline.py) use these options. The network forward does not: at full size it
is neutral within the noise, on small configs YNN fusions are 2x faster, and ``xla_cpu_use_xnnpack`` /
``xla_cpu_use_onednn`` leave its compiled program unchanged (`python benchmarks/forward.py --xla default,tuned`).
The options are applied per function (``jax.jit(..., compiler_options=...)``), never process-wide, and
only when the default backend is the CPU (on GPU/TPU the function is a plain ``jax.jit``).
``MONST3R_JAX_DEFAULT_XLA=1`` turns the tuning off (plain jit everywhere) for comparisons.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from monst3r_jax.aot import PersistentFunction, clear_loaded, persistent_cache_enabled
from monst3r_jax.utils import release_memory

__all__ = ["CPU_OPTIONS", "OPTION_SETS", "compiler_options", "enable_compilation_cache", "materialize", "option_sets",
           "persistent_cache_enabled", "release_programs", "tuned_jit"]

CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_use_xnnpack": False}

# Named XLA:CPU option sets for side-by-side benchmarks (``--xla default,tuned,...`` in benchmarks/).
# None = the backend's defaults (plain jax.jit).
OPTION_SETS: dict[str, dict | None] = {
    "default": None,
    "tuned": CPU_OPTIONS,
    "no_ynn": {"xla_cpu_experimental_ynn_fusion_type": ""},
    "no_xnnpack": {"xla_cpu_use_xnnpack": False},
    "no_xnn_fusion": {"xla_cpu_experimental_xnn_fusion_type": ""},
    "tuned_no_xnn_fusion": {**CPU_OPTIONS, "xla_cpu_experimental_xnn_fusion_type": ""},
    "onednn": {"xla_cpu_use_onednn": True},
    "fast_math": {"xla_cpu_enable_fast_math": True},
}


def option_sets(spec: str) -> dict[str, dict | None]:
    """'default,tuned' -> {name: options} from OPTION_SETS; unknown names raise a one-line ValueError."""
    names = [n.strip() for n in spec.split(",") if n.strip()]
    bad = [n for n in names if n not in OPTION_SETS]
    if bad or not names:
        raise ValueError(f"unknown XLA option set(s) {bad or spec!r}; choose from {', '.join(OPTION_SETS)}")
    return {n: OPTION_SETS[n] for n in names}


def compiler_options() -> dict | None:
    if os.environ.get("MONST3R_JAX_DEFAULT_XLA", "") not in ("", "0"):
        return None
    return dict(CPU_OPTIONS) if jax.default_backend() == "cpu" else None


def release_programs() -> None:
    """Drop the compiled programs JAX holds, keep its traced jaxprs, then hand the freed heap back to the OS
    (`utils.release_memory`). Called by `global_align` between stages whose programs differ, when a persistent
    compilation cache is on (`enable_compilation_cache`; the CLI turns it on).

    Why: a loaded XLA:CPU program stays resident while JAX's caches hold it, and it is large: the self-mask
    stage's PairViewer program (830 fusions at 24 frames, 190 pairs) keeps ~150 MB of kernels and compiler
    state, far more than its 23 MB of buffers; without this the stages' programs stack on the solver's peak
    (`python benchmarks/align_e2e.py --cache warm`, peak RSS). Deleting one function's cache is not enough
    (JAX's compilation caches keep the executable), so every cache is cleared (what ``jax.clear_caches``
    does) except the jit tracing cache: calling a released function again skips the tracing (~0.6 s of the
    LM's ~1.5 s reload) and compiles, or loads from the persistent cache (`enable_compilation_cache`).
    That part uses JAX internals; where they differ (another JAX version) this is ``jax.clear_caches()``.
    ``AlignConfig.release_programs=False`` keeps everything, e.g. when the caller's own jitted functions
    must stay warm."""
    clear_loaded()
    try:
        from jax._src import pjit, util
        from jax._src.lib import _jax

        keep = pjit._infer_params_cached  # (function, abstract args) -> jaxpr: no executables in it
        caches = [c for c in list(util._caches.keys()) if c is not keep]
        clear_cpp = (pjit._cpp_pjit_cache_fun_only.clear, pjit._cpp_pjit_cache_explicit_attributes.clear,
                     _jax.PjitFunctionCache.clear_all)
    except (ImportError, AttributeError):
        jax.clear_caches()
    else:
        for c in caches:
            c.cache_clear()
        for f in clear_cpp:
            f()
    release_memory()


def tuned_jit(fun=None, *, extra_cpu_options: dict | None = None, persist: bool = False, tuned: bool = True,
              **jit_kwargs):
    """Decorator like ``jax.jit`` (same keyword arguments); the backend is looked up at the first call,
    so importing a module that uses it does not initialise JAX. ``extra_cpu_options`` are added to
    CPU_OPTIONS for this function only (CPU backend only, like them); ``tuned=False``: the backend's
    default options (a plain ``jax.jit``).

    ``persist=True``: while a persistent compilation cache is on, the compiled executables are also stored
    and loaded without tracing or lowering (`monst3r_jax.aot`; for the few large programs whose tracing and
    lowering cost a second in every new process). Only with ``static_argnames`` (not ``static_argnums``)."""
    if fun is None:
        return functools.partial(tuned_jit, extra_cpu_options=extra_cpu_options, persist=persist, tuned=tuned,
                                 **jit_kwargs)
    cache: dict = {}

    def options():
        if "opts" not in cache:
            opts = compiler_options() if tuned else None
            if opts is not None and extra_cpu_options:
                opts = {**opts, **extra_cpu_options}
            cache["opts"] = opts
        return cache["opts"]

    def get():
        if "jit" not in cache:
            cache["jit"] = jax.jit(fun, compiler_options=options(), **jit_kwargs)
        return cache["jit"]

    if persist:
        if "static_argnums" in jit_kwargs:
            raise ValueError("tuned_jit(persist=True) keys static arguments by name: use static_argnames")
        names = jit_kwargs.get("static_argnames", ())
        return PersistentFunction(fun, get, (names,) if isinstance(names, str) else names, options)

    @functools.wraps(fun)
    def wrapped(*args, **kwargs):
        return get()(*args, **kwargs)

    wrapped.lower = lambda *a, **k: get().lower(*a, **k)
    return wrapped


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Turn on JAX's persistent compilation cache (compiled programs reused by later processes with the same
    shapes: the alignment's LM step takes ~15-25 s to compile on a 2-core CPU, seconds to load).

    ``path`` or ``$MONST3R_JAX_CACHE`` or ``~/.cache/monst3r_jax/xla``; ``MONST3R_JAX_CACHE=off`` disables it.
    Called by the CLI; a library user calls it (or sets ``jax_compilation_cache_dir``) explicitly.
    Returns the directory used, or None when disabled."""
    path = path or os.environ.get("MONST3R_JAX_CACHE") or os.path.join(os.path.expanduser("~"), ".cache",
                                                                        "monst3r_jax", "xla")
    if path.lower() in ("off", "0", "none", ""):
        return None
    if jax.config.jax_compilation_cache_dir:  # the user configured one already
        return jax.config.jax_compilation_cache_dir
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    # every program, however quick to compile: a fresh `align` process otherwise recompiles ~100 small ones
    # (eager ops, the mask and PnP kernels; the self-mask stage took 17.5 s at the 1 s default, 6.3 s with all
    # cached: `python benchmarks/align_e2e.py --cache warm`). The entries are small (85 of them: 1 MB).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


def materialize(tree, live):
    """Write the arrays of ``tree`` to memory once, so XLA reads them instead of re-fusing their producers
    into every consumer.

    Why: ``jax.lax.optimization_barrier`` does not do this on XLA:CPU (the CPU pipeline expands the barriers
    before fusion). A fused elementwise chain that feeds a broadcasting consumer is then recomputed for every
    element of the broadcast: the LM flow weights (mask, residual, Huber weight; (D, 2, P)) were re-evaluated
    for each of the 7 Jacobian rows in two fusions that took 1.35 of the ~5 s of one LM step
    (`python benchmarks/align_lm.py`).
    On the CPU the values pass through one branch of a ``lax.cond``; XLA compiles a branch as its own
    computation, whose results are buffers. ``live``: a traced bool that is True at run time and that the
    compiler cannot fold (e.g. ``n >= 0`` for a scanned frame index; a conditional on a constant is removed);
    the other branch, never taken, returns zeros. Elsewhere (GPU, TPU: a conditional there reads its
    predicate on the host) this is ``optimization_barrier``.
    """
    if jax.default_backend() != "cpu":
        return jax.lax.optimization_barrier(tree)
    leaves, tdef = jax.tree_util.tree_flatten(tree)
    out = jax.lax.cond(live, lambda xs: list(xs), lambda xs: [jnp.zeros_like(x) for x in xs], leaves)
    return jax.tree_util.tree_unflatten(tdef, out)


def mesh_shardings(ndev: int):
    """(batch-sharded, replicated) NamedShardings over a 'data' mesh of the first ``ndev`` local devices."""
    mesh = Mesh(np.array(jax.local_devices()[:ndev]), ("data",))
    return NamedSharding(mesh, PartitionSpec("data")), NamedSharding(mesh, PartitionSpec())


def data_parallel_jit(fwd, ndev: int, n_data: int):
    """``(jit(fwd), data sharding, replicated sharding)`` for ``fwd(params, *batch)``: ``n_data`` batch
    arguments split over ``ndev`` devices, params replicated; one device: plain jit and no shardings."""
    if ndev == 1:
        return jax.jit(fwd), None, None
    data, repl = mesh_shardings(ndev)
    return jax.jit(fwd, in_shardings=(repl,) + (data,) * n_data, out_shardings=data), data, repl

