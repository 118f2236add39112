"""An on-disk cache of compiled executables for a few large jitted functions (`tuned_jit(..., persist=True)`).

Why: JAX's persistent compilation cache skips XLA's compile, but every new process still traces the Python
function and lowers it to StableHLO before it can look the program up. For the alignment's largest
programs that is most of their start-up cost on a warm machine: room_orbit (24 frames) traces and lowers
the self-mask PairViewer program in ~1.1 s and the LM step in ~1.1 s (`jax.monitoring`, BENCHMARKS.md),
in every process. Here the compiled executable itself is stored (``jax.experimental.serialize_executable``)
and loaded back without tracing or lowering.

Key: the function's module and name, its static arguments (``repr``), the tree structure and the abstract
values (shape, dtype, weak type) of its other arguments, plus a salt over everything else the program can
depend on: the source of every module of this package, the jax/jaxlib/numpy versions, the backend and device
kind, the compiler options, ``XLA_FLAGS`` and the JAX settings that change tracing (x64, matmul precision,
dtype promotion, PRNG). Any change gives a new file, which replaces the files of the same call from before
the change.

Active only while JAX's persistent cache is on (`jit.persistent_cache_enabled`; the CLI turns it on): the
files go to ``<cache dir>/monst3r_exec``. Otherwise, and for calls it cannot key safely (traced arguments
under ``jax.vmap``/``grad``, arrays on another device or sharded, static values without a stable ``repr``),
the call is the plain jitted function; so is every call of a nested function or lambda (it may close over
values no key sees): decorate module-level functions only. A program with a custom call other than LAPACK's
(e.g. a Python callback, a pointer into one process) is compiled the usual way and not stored. The files are pickles
holding machine code, trusted like JAX's own cache entries: they are written private to the user (mode 0600);
do not point the cache at a folder others can write to. Loaded executables are kept per process until `clear_loaded`
(called by `jit.release_programs`). A file that fails to load is replaced by a fresh compilation.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import os
import pathlib
import pickle
import re

import jax

from monst3r_jax.utils import release_memory

_FORMAT = 1
_LOADED: dict = {}  # (function id, key) -> jax.stages.Compiled
_CONFIG_KEYS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion",
                "jax_numpy_rank_promotion", "jax_default_prng_impl", "jax_threefry_partitionable")
_ADDRESS = re.compile(r" at 0x[0-9a-f]+")
_CUSTOM_CALL = re.compile(r'custom_call_target="([^"]+)"')  # in compiled HLO text
_LOWERED_CUSTOM_CALL = re.compile(r"custom_call @([\w.$]+)")  # in StableHLO text


def _storable(targets) -> bool:
    """Only LAPACK custom calls can be registered in a loading process (`_register_custom_calls`); any other
    (a Python callback: a pointer into one process) makes a program unloadable elsewhere."""
    return all(t.startswith("lapack_") for t in targets)


def _register_custom_calls() -> None:
    """Register the LAPACK kernels (Cholesky, triangular solves, ...) with XLA:CPU before a load.

    Lowering a linear-algebra op registers them; a process that loads an executable without lowering has not,
    and the program would call an unregistered target (a crash inside XLA). What ``jax.export`` does before
    it deserialises. Only LAPACK targets are allowed in stored programs (`PersistentFunction`)."""
    from jax._src.lax import linalg

    linalg.initialize_lapack()


def clear_loaded() -> None:
    """Forget the executables loaded in this process (their memory is freed once nothing else holds them)."""
    _LOADED.clear()


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    root = pathlib.Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _salt(options) -> str:
    import jaxlib
    import numpy as np

    dev = jax.devices()[0]
    parts = [str(_FORMAT), _source_digest(), jax.__version__, jaxlib.__version__, np.__version__, dev.platform,
             getattr(dev, "device_kind", ""), repr(sorted((options or {}).items())), os.environ.get("XLA_FLAGS", "")]
    parts += [f"{k}={getattr(jax.config, k, None)!r}" for k in _CONFIG_KEYS]
    return "\n".join(parts)


def _aval(x, device):
    """(shape, dtype, weak_type) of a leaf, or None when the leaf cannot be keyed (tracer, other device)."""
    if isinstance(x, jax.core.Tracer):
        return None
    if isinstance(x, jax.Array):
        if x.is_deleted() or len(x.devices()) != 1 or next(iter(x.devices())) != device:
            return None
        return (tuple(x.shape), str(x.dtype), bool(x.weak_type))
    try:
        a = jax.typeof(x)
    except TypeError:
        return None
    return (tuple(a.shape), str(a.dtype), bool(a.weak_type))


def _fresh_compile(lowered):
    """Compile without JAX's persistent cache: an executable that was itself loaded from that cache serialises
    without its machine code on XLA:CPU (loading it fails with "Function ... not found"), so a stored program
    must come from a real compilation. The cache is switched off for this one compilation (its on/off state is
    memoised, hence the resets) and on again after it."""
    from jax.experimental.compilation_cache import compilation_cache as cc

    was = jax.config.jax_enable_compilation_cache
    cc.reset_cache()
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        return lowered.compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", was)
        cc.reset_cache()


class PersistentFunction:
    """A jitted function whose compiled executables are stored on disk (see the module docstring).

    ``make_jit()`` returns the ``jax.jit`` object (built lazily, so importing does not start the backend);
    ``options()`` the compiler options it uses (part of the key)."""

    def __init__(self, fun, make_jit, static_argnames, options):
        self._fun, self._make_jit, self._options = fun, make_jit, options
        self._sig = inspect.signature(fun)
        kinds = {p.kind for p in self._sig.parameters.values()}
        # a nested function or lambda can close over values that are in no key: never stored
        self._keyable = (not kinds & {inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD}
                         and "<" not in fun.__qualname__)
        self._static = tuple(static_argnames)
        self._name = f"{fun.__module__}.{fun.__qualname__}"
        functools.update_wrapper(self, fun)

    def lower(self, *args, **kwargs):
        return self._make_jit().lower(*args, **kwargs)

    def __call__(self, *args, **kwargs):
        from monst3r_jax.jit import persistent_cache_enabled

        found = None
        if self._keyable and persistent_cache_enabled():
            try:
                found = self._find(args, kwargs)
            except Exception:  # the store itself failed (e.g. another JAX version's API): the plain jit path,
                found = None  # which also raises a genuine error of the function with its usual message
        if found is None:
            return self._make_jit()(*args, **kwargs)
        compiled, dynamic = found
        return compiled(**dynamic)

    def _find(self, args, kwargs):
        """(executable, dynamic arguments by name), or None when this call cannot be stored."""
        bound = self._sig.bind(*args, **kwargs)  # defaults not applied: as in jax.jit they stay Python values
        dynamic = dict(bound.arguments)
        statics = tuple((n, dynamic.pop(n)) for n in self._static if n in dynamic)
        leaves, tree = jax.tree_util.tree_flatten(dynamic)
        device = jax.devices()[0]
        avals = tuple(_aval(x, device) for x in leaves)
        if any(a is None for a in avals):
            return None
        try:
            key = (id(self), statics, tree, avals)
            compiled = _LOADED.get(key)
        except TypeError:  # an unhashable static value: jax.jit rejects it with its own message
            return None
        if compiled is None:
            compiled = self._load_or_compile(bound.arguments, statics, tree, avals)
            if compiled is None:
                return None
            _LOADED[key] = compiled
        return compiled, dynamic

    def _load_or_compile(self, arguments, statics, tree, avals):
        from jax.experimental.serialize_executable import deserialize_and_load, serialize

        from monst3r_jax.atomic import atomic_path

        static_repr = repr(statics)
        if _ADDRESS.search(static_repr):  # e.g. a function or object without a value repr: no stable key
            return None
        call = "\n".join([self._name, static_repr, str(tree), repr(avals)])
        h_call = hashlib.sha256(call.encode()).hexdigest()[:24]
        h_salt = hashlib.sha256(_salt(self._options()).encode()).hexdigest()[:24]
        folder = pathlib.Path(jax.config.jax_compilation_cache_dir) / "monst3r_exec"
        # one file per call signature: the salt part changes with the package source / jax version, and the
        # older files of the same call are removed when a new one is written (nothing could read them again)
        path = folder / f"{self._fun.__name__}-{h_call}-{h_salt}.jexec"
        if path.exists():
            try:
                with open(path, "rb") as fh:
                    fmt, in_tree, out_tree, payload = pickle.load(fh)
                if fmt == _FORMAT:
                    _register_custom_calls()
                    loaded = deserialize_and_load(payload, in_tree, out_tree)
                    # loading links the kernels on XLA's worker threads, whose malloc arenas keep the freed
                    # link-time memory: the 3-group LM step held 143 MB after loading, 64 MB after this
                    release_memory()
                    return loaded
            except Exception:  # truncated, from an incompatible build, ...: compile it again below
                pass
        lowered = self._make_jit().lower(**arguments)
        if not _storable(_LOWERED_CUSTOM_CALL.findall(lowered.as_text())):  # e.g. a host callback
            return lowered.compile()  # the usual path (JAX's cache), never stored
        compiled = _fresh_compile(lowered)
        if not _storable(_CUSTOM_CALL.findall(compiled.as_text())):  # one that XLA's own passes introduced
            return compiled
        try:
            payload, in_tree, out_tree = serialize(compiled)
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as fh:
                    pickle.dump((_FORMAT, in_tree, out_tree, payload), fh, protocol=pickle.HIGHEST_PROTOCOL)
            for old in folder.glob(f"{self._fun.__name__}-{h_call}-*.jexec"):
                if old != path:
                    old.unlink(missing_ok=True)
        except Exception:  # read-only or full folder, a backend that cannot serialise: run, just not stored
            pass
        return compiled
