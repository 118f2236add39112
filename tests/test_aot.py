"""monst3r_jax.aot: stored executables load in a new process without tracing, give the jitted values, and are
skipped where they cannot be keyed or loaded safely."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

# A function with a static argument, a pytree argument and a LAPACK Cholesky (a custom call that a fresh
# process must register before it can run a loaded program). TRACES counts Python traces of its body.
_SCRIPT = r"""
import json, sys, warnings
from typing import NamedTuple
import jax, jax.numpy as jnp, numpy as np
from jax._src import compiler
import monst3r_jax.aot as aot
from monst3r_jax.jit import enable_compilation_cache, tuned_jit
warnings.simplefilter("always")
CAUGHT = warnings.catch_warnings(record=True)
WARNED = CAUGHT.__enter__()
enable_compilation_cache(sys.argv[1])
TRACES = []
FLAGS = []  # JAX's global cache setting whenever XLA compiles: never switched off by the store
_compile = compiler.backend_compile_and_load
def spy(*a, **k):
    FLAGS.append(jax.config.jax_enable_compilation_cache)
    return _compile(*a, **k)
compiler.backend_compile_and_load = spy
RELEASED = []  # malloc_trim calls by the store (after each compile and each load)
_release = aot.release_memory
aot.release_memory = lambda: (RELEASED.append(1), _release())
if sys.argv[3] == "foreign":  # files written on a machine with other CPU features
    aot.machine_fingerprint = lambda platform, kind: "f" * 24
if sys.argv[3] == "oldjax":  # a JAX release whose internals were not checked
    aot.SUPPORTED_JAX = ((0, 1),)
if sys.argv[3] == "nostore":  # plain jit: the program goes to JAX's persistent cache only
    aot.PersistentFunction._find = lambda self, args, kwargs: None

class Pair(NamedTuple):
    a: jax.Array
    b: jax.Array

@tuned_jit(static_argnames=("k",), persist=True)
def f(p, y, k=2, shift=None):
    TRACES.append(1)
    m = p.a @ p.a.T + k * jnp.eye(p.a.shape[0])
    if shift is not None:  # an omitted default stays a Python value (as with jax.jit)
        m = m + shift
    return {"chol": jnp.linalg.cholesky(m), "s": jnp.sin(p.b) * y}

@tuned_jit(persist=True)
def cb(x):
    TRACES.append(1)
    return jax.pure_callback(lambda v: np.asarray(v) * 2, jax.ShapeDtypeStruct(x.shape, x.dtype), x)

def make(c):  # a closure: the same name for different programs
    @tuned_jit(persist=True)
    def g(x):
        return x * c
    return g

a = jnp.asarray(np.arange(12, dtype=np.float32).reshape(3, 4) / 10)
out = f(Pair(a, jnp.arange(3.0)), 0.5, k=int(sys.argv[2]))
extra = {}
if sys.argv[3] == "vmap":  # traced arguments: the plain jit path
    extra["vmap"] = np.asarray(jax.vmap(lambda y: f(Pair(a, jnp.arange(3.0)), y)["s"])(jnp.ones(2))).tolist()
if sys.argv[3] == "callback":
    extra["cb"] = np.asarray(cb(jnp.arange(3.0))).tolist()
if sys.argv[3] == "broken":  # the store fails (e.g. another JAX version's API): the plain jit result
    def fail(lowered):
        raise RuntimeError("no serialisation here")
    aot._fresh_compile = fail
    extra["broken"] = np.asarray(f(Pair(a, jnp.arange(3.0)), 0.5, k=5)["chol"]).tolist()
if sys.argv[3] == "nested":
    extra["nested"] = [float(make(c)(jnp.float32(1.0))) for c in (2.0, 3.0)]
if sys.argv[3] == "oldjax":
    f(Pair(a, jnp.arange(3.0)), 0.5, k=7)
ours = [str(w.message) for w in WARNED if "monst3r_jax.aot" in str(w.message)]
print(json.dumps({"traces": len(TRACES), "chol": np.asarray(out["chol"]).tolist(),
                  "s": np.asarray(out["s"]).tolist(), "warnings": ours, "flags": FLAGS,
                  "released": len(RELEASED), **extra}))
"""


def _run(cache, k=2, mode="plain"):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", _SCRIPT, str(cache), str(k), mode], env=env, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _reference(k):
    a = np.arange(12, dtype=np.float64).reshape(3, 4) / 10
    return np.linalg.cholesky(a @ a.T + k * np.eye(3)), np.sin(np.arange(3.0)) * 0.5


def _files(cache):
    d = cache / "monst3r_exec"
    return sorted(p.name for p in d.iterdir()) if d.exists() else []


def test_a_stored_executable_loads_in_a_new_process_without_tracing(tmp_path):
    cache = tmp_path / "xla"
    first = _run(cache)
    assert first["traces"] == 1 and len(_files(cache)) == 1
    assert first["warnings"] == [] and first["flags"] and all(first["flags"])
    assert first["released"] >= 1  # the compiler's freed memory handed back after the compile
    second = _run(cache)  # a new process: loaded from the file, the Python function is never traced
    assert second["traces"] == 0 and second["released"] == 1
    chol, s = _reference(2)
    for out in (first, second):  # float32 program vs float64 numpy
        np.testing.assert_allclose(out["chol"], chol, rtol=0, atol=1e-5)
        np.testing.assert_allclose(out["s"], s, rtol=0, atol=1e-6)
    assert second["chol"] == first["chol"] and second["s"] == first["s"]  # the same executable: same bits
    other = _run(cache, k=3)  # another static value is another program (traced, stored beside the first)
    assert other["traces"] == 1 and len(_files(cache)) == 2
    np.testing.assert_allclose(other["chol"], _reference(3)[0], rtol=0, atol=1e-5)
    # a file of the same call from another package version (another salt) goes when the new one is written
    folder = cache / "monst3r_exec"
    k2 = min(folder.iterdir(), key=lambda p: p.stat().st_mtime)  # the first run's (k=2) file
    stale = folder / (k2.name.rsplit("-", 1)[0] + "-" + "0" * 24 + ".jexec")
    stale.write_bytes(b"from another version")
    k2.unlink()
    assert _run(cache)["traces"] == 1
    assert not stale.exists() and len(_files(cache)) == 2


def test_a_program_in_jax_cache_is_still_compiled_afresh_for_the_store(tmp_path):
    """An executable loaded from JAX's cache serialises without its machine code on XLA:CPU, so the store's
    compile must skip that cache (for its own thread only): the file it writes then loads in a new process."""
    cache = tmp_path / "xla"
    assert _run(cache, mode="nostore")["traces"] == 1 and _files(cache) == []
    assert any(cache.iterdir())  # JAX's cache holds the program now
    second = _run(cache)
    assert second["traces"] == 1 and len(_files(cache)) == 1 and all(second["flags"])
    third = _run(cache)
    assert third["traces"] == 0  # loaded from the file, not recompiled after a failed load
    assert third["chol"] == second["chol"]


def test_a_damaged_file_is_compiled_again_and_replaced(tmp_path):
    cache = tmp_path / "xla"
    _run(cache)
    (path,) = (cache / "monst3r_exec").iterdir()
    path.write_bytes(path.read_bytes()[:100])  # truncated
    out = _run(cache)
    assert out["traces"] == 1
    np.testing.assert_allclose(out["chol"], _reference(2)[0], rtol=0, atol=1e-5)
    assert _run(cache)["traces"] == 0  # the file was rewritten and loads again


def test_traced_arguments_callbacks_and_closures_take_the_plain_jit_path(tmp_path):
    cache = tmp_path / "xla"
    out = _run(cache, mode="vmap")
    np.testing.assert_allclose(out["vmap"], [np.sin(np.arange(3.0))] * 2, rtol=0, atol=1e-6)
    out = _run(cache, mode="callback")
    assert out["cb"] == [0.0, 2.0, 4.0]
    out = _run(cache, mode="broken")
    np.testing.assert_allclose(out["broken"], _reference(5)[0], rtol=0, atol=1e-5)
    assert len(out["warnings"]) == 1 and "no serialisation here" in out["warnings"][0]
    for _ in range(2):  # twice: a stored closure would give the first constant to both
        assert _run(cache, mode="nested")["nested"] == [2.0, 3.0]
    # only f's program is stored: the vmapped call is traced under jax.vmap, a program with a Python
    # callback (a pointer into one process) is never written, nor is a closure's, nor one whose storing failed
    assert [n.split("-")[0] for n in _files(cache)] == ["f"]


def test_nothing_is_stored_without_a_persistent_cache(tmp_path):
    out = _run("off")  # enable_compilation_cache("off"): JAX's cache and this one stay off
    assert out["traces"] == 1
    np.testing.assert_allclose(out["chol"], _reference(2)[0], rtol=0, atol=1e-5)
    assert not list(tmp_path.iterdir())


def test_release_programs_forgets_the_loaded_executables():
    from monst3r_jax import aot
    from monst3r_jax.jit import release_programs

    aot._LOADED["probe"] = object()
    release_programs()
    assert "probe" not in aot._LOADED


def test_a_file_written_under_another_cpu_fingerprint_is_never_loaded(tmp_path):
    cache = tmp_path / "xla"
    assert _run(cache, mode="foreign")["traces"] == 1  # the other machine's file
    (foreign,) = _files(cache)
    out = _run(cache)  # this machine: its own program, compiled here and stored beside the other's
    assert out["traces"] == 1 and len(_files(cache)) == 2 and foreign in _files(cache)
    np.testing.assert_allclose(out["chol"], _reference(2)[0], rtol=0, atol=1e-5)
    assert _run(cache)["traces"] == 0
    # a foreign file under this machine's name (copied or renamed) is refused by the fingerprint inside it
    folder = cache / "monst3r_exec"
    (own,) = [n for n in _files(cache) if n != foreign]
    (folder / foreign).replace(folder / own)
    assert _run(cache)["traces"] == 1
    assert _run(cache)["traces"] == 0  # rewritten with this machine's fingerprint


def test_machine_fingerprint_reads_the_cpu_flags():
    from monst3r_jax import aot

    flags = aot._cpu_flags()
    if flags is None:  # not Linux: the store is off on the CPU
        assert aot.machine_fingerprint("cpu", "cpu") is None
        return
    fp = aot.machine_fingerprint("cpu", "cpu")
    assert len(fp) == 24 and fp != aot.machine_fingerprint("gpu", "NVIDIA H100")
    assert aot.machine_fingerprint("gpu", "NVIDIA H100") != aot.machine_fingerprint("gpu", "NVIDIA H200")


def test_the_supported_jax_versions_are_pinned_and_others_fall_back_with_one_warning(tmp_path):
    import jax

    from monst3r_jax import aot

    # the internals this store uses were checked on these releases; a new one must be checked and added
    assert aot.SUPPORTED_JAX == ((0, 10),)
    assert tuple(int(v) for v in jax.__version__.split(".")[:2]) in aot.SUPPORTED_JAX
    out = _run(tmp_path / "xla", mode="oldjax")  # two calls, plain jit, one warning
    assert out["traces"] == 2 and len(out["warnings"]) == 1 and "not one of the checked versions" in out["warnings"][0]
    np.testing.assert_allclose(out["chol"], _reference(2)[0], rtol=0, atol=1e-5)
    assert _files(tmp_path / "xla") == []
