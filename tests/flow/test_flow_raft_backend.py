"""RAFTFlow: both directions of every edge in padded fixed-size batches equal per-pair ``model.apply`` calls."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from monst3r_jax.flow import FlowBackend, RAFTFlow
from monst3r_jax.flow.raft_backend import directed_tasks


class _FakeFlow(nn.Module):
    """Stand-in with the flow-net contract: (B, H, W, 3) x2 in [0, 255], iters -> (B, H, W, 2); asymmetric in
    the two images (so a swapped direction is caught) and dependent on iters."""

    @nn.compact
    def __call__(self, image1, image2, iters: int = 20):
        x = jnp.concatenate([image1, image2 * 0.5], -1) / 127.5 - 1.0
        h = nn.Conv(4, (3, 3))(x)
        f = nn.Conv(2, (3, 3))(jnp.tanh(h))
        for _ in range(iters):
            f = f + 0.1 * jnp.tanh(f + h[..., :2])
        return f


def _setup(h=37, w=45, n=4):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(n, h, w, 3), dtype=np.uint8)
    model = _FakeFlow()
    variables = model.init(jax.random.key(0), jnp.zeros((1, h, w, 3)), jnp.zeros((1, h, w, 3)), iters=1)
    return images, model, variables


def test_directed_tasks_dedupes_symmetric_edges():
    edges = np.array([[0, 1], [1, 2], [1, 0], [2, 1], [0, 1]])
    tasks, slot = directed_tasks(edges)
    directed = np.concatenate([edges, edges[:, ::-1]])
    assert len(tasks) == 4  # (0,1), (1,0), (1,2), (2,1)
    np.testing.assert_array_equal(tasks[slot], directed)


@pytest.mark.parametrize("float16", [False, True])
def test_backend_equals_per_pair_apply(float16):
    # 37x45 (not a multiple of 8), 5 distinct directed pairs in batches of 2: the last batch is padded
    images, model, variables = _setup()
    edges = np.array([[0, 1], [2, 3], [1, 3], [1, 0]])
    backend = RAFTFlow(model, variables, iters=3, batch_size=2, float16=float16, progress=False)
    assert isinstance(backend, FlowBackend)
    fij, fji = backend(images, edges)
    dtype = np.float16 if float16 else np.float32
    assert fij.shape == fji.shape == (4, 2, 37, 45) and fij.dtype == fji.dtype == dtype
    for e, (i, j) in enumerate(edges):
        for a, b, got in ((i, j, fij[e]), (j, i, fji[e])):
            ref = model.apply(variables, images[a:a + 1].astype(np.float32), images[b:b + 1].astype(np.float32),
                              iters=3)
            ref = np.moveaxis(np.asarray(ref[0]), -1, 0)
            assert np.abs(ref).max() > 0.1
            if float16:
                ref = ref.astype(np.float16)
            # batch 2 vs batch 1 convolutions may reassociate float32 sums: ~1e-7 relative; 1e-5 absolute on
            # values of order 1 (float16: one half-ulp of rounding either side at most, 2 ulp = 2e-3 near 1)
            tol = 2e-3 if float16 else 1e-5
            np.testing.assert_allclose(got.astype(np.float32), ref.astype(np.float32), atol=tol, rtol=tol)
    np.testing.assert_array_equal(fji[3], fij[0])  # edge (1, 0) is the reverse of edge (0, 1)


def test_backend_rejects_bad_input():
    images, model, variables = _setup(n=2)
    backend = RAFTFlow(model, variables, iters=1, progress=False)
    with pytest.raises(ValueError, match="uint8"):
        backend(images.astype(np.float32), np.array([[0, 1]]))
    with pytest.raises(ValueError, match="edge indices"):
        backend(images, np.array([[0, 2]]))
    with pytest.raises(ValueError, match="iters"):
        RAFTFlow(model, variables, iters=0)


def test_backend_sharded_over_two_devices(tmp_path):
    # the 'data' mesh path: two forced host devices, batch 3 rounded up to 4, compared with one per-pair call
    import os
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(
        "import sys, jax, numpy as np\n"
        f"sys.path.insert(0, {os.path.dirname(__file__)!r})\n"
        "from test_flow_raft_backend import _setup\n"
        "from monst3r_jax.flow import RAFTFlow\n"
        "assert jax.local_device_count() == 2\n"
        "images, model, variables = _setup()\n"
        "fij, fji = RAFTFlow(model, variables, iters=3, batch_size=3, progress=False)(images, np.array([[0, 1], "
        "[2, 3], [1, 3]]))\n"
        "ref = model.apply(variables, images[3:4].astype(np.float32), images[1:2].astype(np.float32), iters=3)\n"
        "print(float(np.abs(fji[2] - np.moveaxis(np.asarray(ref[0]), -1, 0)).max()))\n")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": root + os.pathsep + os.path.join(root, "tests")}
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert float(r.stdout.split()[-1]) <= 1e-5  # same tolerance as the single-device test


def test_backend_equals_per_pair_on_tiny_sea_raft(shared):
    # the fixture network at 129x131 (padded inside to 136x136), 3 distinct directed pairs in batches of 2
    from monst3r_jax.flow import load_flow_model

    model, variables = load_flow_model(shared("fixtures", "flow", "sea_raft_tiny", "checkpoint.pth"))
    rng = np.random.default_rng(3)
    base = rng.integers(0, 256, size=(150, 160, 3)).astype(np.float32)
    import scipy.ndimage as ndi

    base = ndi.gaussian_filter(base, (3, 3, 0))
    base = (255 * (base - base.min()) / (base.max() - base.min())).astype(np.uint8)
    images = np.stack([base[k:k + 129, 2 * k:2 * k + 131] for k in range(3)])
    edges = np.array([[0, 1], [1, 2]])
    fij, fji = RAFTFlow(model, variables, iters=4, batch_size=2, progress=False)(images, edges)
    one = jax.jit(lambda v, a, b: model.apply(v, a, b, iters=4))
    for e, (i, j) in enumerate(edges):
        for a, b, got in ((i, j, fij[e]), (j, i, fji[e])):
            ref = np.moveaxis(np.asarray(one(variables, images[a:a + 1].astype(np.float32),
                                             images[b:b + 1].astype(np.float32))[0]), -1, 0)
            # batch 2 vs batch 1 reassociates float32 sums; the fixture README's float32 floor at 4 iterations is
            # ~1e-6 of max|flow| and its bound for a faithful port 1e-4 of max|flow|: use that bound
            assert np.abs(got - ref).max() <= 1e-4 * np.abs(ref).max() and np.abs(ref).max() > 1.0


def test_one_compile_per_image_and_batch_size():
    # clips of different lengths (and edge counts) with the same frame size share one program
    from monst3r_jax.flow.raft_backend import _executable

    images, model, variables = _setup(n=5)
    _executable.cache_clear()
    backend = RAFTFlow(model, variables, iters=2, batch_size=2, progress=False)
    backend(images, np.array([[0, 1], [2, 4], [3, 4]]))
    backend(images[:3], np.array([[0, 2]]))
    assert _executable.cache_info().currsize == 1 and _executable.cache_info().hits == 1
