"""align.stages.release: compiled programs are dropped between stages only when a persistent cache can reload them."""

import jax

import monst3r_jax.align.stages as stages
from monst3r_jax.align.config import AlignConfig


def test_release_only_with_a_reloading_persistent_cache(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(stages, "_release_programs", lambda: calls.append("programs"))
    monkeypatch.setattr(stages, "release_memory", lambda: calls.append("heap"))
    old = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", None)  # the tests' setting (MONST3R_JAX_CACHE=off)
        stages.release(AlignConfig())
        assert calls == ["heap"]  # releasing would force full recompiles
        jax.config.update("jax_compilation_cache_dir", str(tmp_path))  # what the CLI sets up
        stages.release(AlignConfig())
        assert calls == ["heap", "programs"]
        stages.release(AlignConfig(release_programs=False))
        assert calls == ["heap", "programs", "heap"]
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
