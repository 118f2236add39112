"""Data-parallel pairwise_inference over 2 (virtual CPU) devices == single-device model.apply."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import shared_path

SCRIPT = textwrap.dedent("""
    import sys
    sys.path[:0] = [{tests!r}, {here!r}]
    import jax, numpy as np
    assert jax.local_device_count() == 2, jax.devices()
    from model_testlib import config_from_meta, io, params
    from monst3r_jax.inference import pairwise_inference
    from monst3r_jax.model.croco import AsymmetricCroCo3DStereo
    model = AsymmetricCroCo3DStereo(config_from_meta("tiny_dpt"))
    imgs = io("tiny_dpt")["sym2/view1/img"][:3].transpose(0, 2, 3, 1)
    pairs = np.array([(0, 1), (2, 0), (1, 2)])
    # batch_size 3 -> rounded up to 4 (multiple of the device count), one padded entry
    ts = np.array([[64, 96]] * 3, np.int32)
    p1, p2 = jax.jit(lambda p, a, b: model.apply({{"params": p}}, a, b, ts, ts))(
        params("tiny_dpt"), imgs[pairs[:, 0]], imgs[pairs[:, 1]])
    ref = dict(pts1=p1["pts3d"], conf1=p1["conf"], pts2=p2["pts3d_in_other_view"], conf2=p2["conf"])
    for once in (True, False):  # encode once: 3 frames -> encoder batch 4 (padded), decoder batch 4
        out = pairwise_inference(model, params("tiny_dpt"), imgs, pairs, batch_size=3, progress=False,
                                 encode_once=once)
        for k, r in ref.items():
            r = np.asarray(r)
            err = np.abs(out[k] - r).max() / np.abs(r).max()
            assert err < 5e-6, (once, k, err)
    print("OK")
""")


@pytest.mark.slow
def test_pairwise_inference_two_devices():
    shared_path("fixtures", "model", "tiny_dpt", "io.npz")  # skip when the fixtures are absent
    here = Path(__file__).resolve().parent
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip())
    code = SCRIPT.format(tests=str(here.parent), here=str(here))
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout[-2000:] + r.stderr[-4000:]
