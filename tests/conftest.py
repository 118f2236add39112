"""Test configuration: CPU only, float32 defaults, and the shared fixture locator."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ["JAX_PLATFORMS"] = "cpu"
# the CLI turns on a persistent XLA cache in ~/.cache; tests stay hermetic (tests/test_jit.py checks the cache)
os.environ.setdefault("MONST3R_JAX_CACHE", "off")

import pathlib  # noqa: E402

import pytest  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("MONST3R_SHARED", REPO.parent / "shared"))


def shared_path(*parts: str) -> pathlib.Path:
    """Path inside ../shared; skips the test if missing, fails under CI=true."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        msg = f"shared fixture missing: {p}"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return p


@pytest.fixture
def shared():
    return shared_path


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module.

    Every live XLA:CPU executable holds ~3 memory mappings (its JIT code and data); the whole suite compiles
    enough programs to reach the kernel's vm.max_map_count (65530), after which XLA segfaulted inside the
    compiler, late in the run (tests/train). Released programs give their mappings back."""
    yield
    import jax

    jax.clear_caches()


@pytest.fixture
def clip3(tmp_path):
    """tmp_path/clip: three 64x96 grey PNG frames (000.png .. 002.png, values 0, 40, 80); returns tmp_path.

    Lives here, not in tests/commands/conftest.py: a second module named conftest would shadow this one for
    the tests that import shared_path from it."""
    import numpy as np
    import PIL.Image

    clip = tmp_path / "clip"
    clip.mkdir()
    for i in range(3):
        PIL.Image.fromarray(np.full((64, 96, 3), 40 * i, np.uint8)).save(clip / f"{i:03d}.png")
    return tmp_path
