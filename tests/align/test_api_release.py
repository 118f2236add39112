"""align.api._release: compiled programs are dropped between stages only when a persistent cache can reload them."""

import jax

import monst3r_jax.align.api as api
from monst3r_jax.align.config import AlignConfig


def test_release_only_with_a_reloading_persistent_cache(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(api, "_release_programs", lambda: calls.append("programs"))
    monkeypatch.setattr(api, "release_memory", lambda: calls.append("heap"))
    old = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", None)  # the tests' setting (MONST3R_JAX_CACHE=off)
        api._release(AlignConfig())
        assert calls == ["heap"]  # releasing would force full recompiles
        jax.config.update("jax_compilation_cache_dir", str(tmp_path))  # what the CLI sets up
        api._release(AlignConfig())
        assert calls == ["heap", "programs"]
        api._release(AlignConfig(release_programs=False))
        assert calls == ["heap", "programs", "heap"]
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
