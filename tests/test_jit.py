"""monst3r_jax.jit: per-function XLA:CPU options give the same numbers; the persistent cache is written."""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.jit import compiler_options, tuned_jit


def test_tuned_jit_matches_plain_jit_and_uses_the_options():
    def f(x, w):
        return jnp.tanh(x @ w).sum(0) * jnp.exp(-x[0])

    x = jax.random.normal(jax.random.PRNGKey(0), (64, 96))
    w = jax.random.normal(jax.random.PRNGKey(1), (96, 96))
    g = tuned_jit(f, extra_cpu_options={"xla_backend_optimization_level": 1})
    xd, wd = np.asarray(x, np.float64), np.asarray(w, np.float64)
    ref = np.tanh(xd @ wd).sum(0) * np.exp(-xd[0])  # float64 reference; both float32 GEMM paths within 1e-5
    for out in (g(x, w), jax.jit(f)(x, w)):
        np.testing.assert_allclose(np.asarray(out, np.float64), ref, rtol=0, atol=1e-5 * np.abs(ref).max())
    assert compiler_options() is not None  # CPU backend in the tests
    assert g.lower(x, w).compile() is not None


def test_enable_compilation_cache_writes_entries(tmp_path):
    code = ("import jax, jax.numpy as jnp; from monst3r_jax.jit import enable_compilation_cache;"
            "import sys; d = enable_compilation_cache(sys.argv[1]); jax.config.update("
            "'jax_persistent_cache_min_compile_time_secs', 0.0);"
            "print(d); print(float(jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((8, 8))).sum()))")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("MONST3R_JAX_CACHE", None)
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "xla")], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    assert out[0] == str(tmp_path / "xla")
    np.testing.assert_allclose(float(out[1]), 64 * 8 * np.sin(1.0), rtol=1e-6)
    assert any((tmp_path / "xla").iterdir())  # a compiled program was stored
    env["MONST3R_JAX_CACHE"] = "off"
    off = subprocess.run([sys.executable, "-c", "from monst3r_jax.jit import enable_compilation_cache as e;"
                          "print(e())"], env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert off == "None"


def test_materialize_passes_values_through_and_survives_compilation():
    from monst3r_jax.jit import materialize

    x = jax.random.normal(jax.random.PRNGKey(2), (6, 5, 32))
    idx = jnp.arange(6)

    def f(x, idx):
        def body(c, k):
            w = jnp.where(x[k] > 0.3, 1.0 / jnp.maximum(jnp.abs(x[k]), 1.0), 0.0)  # (5, 32) fused chain
            (w,) = materialize((w,), k >= 0)
            return c + jnp.sum(w[None] * x[k][:, None], (1, 2)), None  # broadcasting consumer

        return jax.lax.scan(body, jnp.zeros(5), idx)[0]

    xd = np.asarray(x, np.float64)
    w = np.where(xd > 0.3, 1.0 / np.maximum(np.abs(xd), 1.0), 0.0)
    ref = np.einsum("kip,kjp->j", w, xd)  # float64 reference of the same sums
    out = jax.jit(f)(x, idx)
    np.testing.assert_allclose(np.asarray(out, np.float64), ref, rtol=1e-5, atol=1e-5)
    # the point of materialize: the conditional (its buffer boundary) is still in the optimised program
    assert "conditional(" in jax.jit(f).lower(x, idx).compile().as_text()


def test_release_programs_drops_compiled_programs_and_recompiles_the_same():
    from monst3r_jax.jit import release_programs
    from monst3r_jax.utils import tune_malloc

    f = jax.jit(lambda x: jnp.sin(x) * 2.0)
    x = jnp.arange(5.0)
    a = np.asarray(f(x))
    assert f._cache_size() == 1
    release_programs()
    assert f._cache_size() == 0  # dropped (jax.clear_caches), so its executable can be freed
    np.testing.assert_array_equal(np.asarray(f(x)), a)  # compiled again, same program
    assert f._cache_size() == 1
    # glibc (the CI machine): mallopt accepts the fixed mmap threshold
    assert tune_malloc() is True
