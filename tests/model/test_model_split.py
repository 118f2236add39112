"""encode / decode entry points == the joint forward (same param tree, same numerics)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from model_testlib import case_inputs, config_from_meta, jitted, max_rel, output_errors, params

from monst3r_jax.model.croco import AsymmetricCroCo3DStereo

# the true_shape cases: native portrait, transposed portrait (ManyAR), mixed-orientation batch
# (~40 s each on the shared 2-core CPU: the extra variants run with the slow ones)
CASES = [("tiny_dpt", "sym2"), pytest.param("tiny_dpt", "portrait_native", marks=pytest.mark.slow),
         pytest.param("tiny_linear", "sym2", marks=pytest.mark.slow),
         ("tiny_dpt_manyar", "portrait"), ("tiny_dpt_manyar", "mixed")]


def _split_fns(model):
    enc = jax.jit(lambda p, x, s: model.apply({"params": p}, x, s, method="encode"))

    def dec(p, f1, q1, f2, q2, s1, s2, hw1, hw2):
        return model.apply({"params": p}, f1, q1, f2, q2, s1, s2, hw1, hw2, method="decode")

    return enc, jax.jit(dec, static_argnums=(7, 8))


@pytest.mark.parametrize("variant,case", CASES)
def test_encode_decode_equals_joint_forward(variant, case):
    cfg = config_from_meta(variant)
    model = AsymmetricCroCo3DStereo(cfg)
    p = params(variant)
    a, b, s1, s2 = case_inputs(variant, case)
    n = len(a)
    j1, j2, _ = jitted(cfg, False, True)(p, a, b, s1, s2)  # joint forward, true_shape traced
    enc, dec = _split_fns(model)
    # the joint forward encodes [img1; img2] as one batch when the shapes agree: same batch here,
    # so only the stage boundary differs and the results must agree to float32 round-off
    f, q = enc(p, np.concatenate([a, b]), np.concatenate([s1, s2]))
    o1, o2 = dec(p, f[:n], q[:n], f[n:], q[n:], s1, s2, a.shape[1:3], b.shape[1:3])
    for ours, ref in ((o1["pts3d"], j1["pts3d"]), (o1["conf"], j1["conf"]),
                      (o2["pts3d_in_other_view"], j2["pts3d_in_other_view"]), (o2["conf"], j2["conf"])):
        assert ours.shape == ref.shape
        assert max_rel(ours, ref, float(np.abs(np.asarray(ref)).max())) <= 1e-6
    # and the split forward reproduces the official outputs (the fixture tolerance)
    errs = output_errors(variant, case, o1, o2)
    assert max(errs.values()) <= 1e-5, errs


def test_encode_intermediates_and_errors():
    variant = "tiny_dpt_manyar"
    model = AsymmetricCroCo3DStereo(config_from_meta(variant))
    p = params(variant)
    a, _, s1, _ = case_inputs(variant, "mixed")  # rows: landscape, portrait (stored transposed)
    f, q, inter = model.apply({"params": p}, a, s1, return_intermediates=True, method="encode")
    assert f.shape == (2, 24, 64) and q.shape == (2, 24, 2) and np.array_equal(inter["enc_out"], f)
    # portrait row: positions of the 6 x 4 portrait grid (row-major), landscape row: 4 x 6
    assert np.asarray(q)[0, :, 0].max() == 3 and np.asarray(q)[1, :, 0].max() == 5
    assert len([k for k in inter if k.startswith("enc_block_")]) == 3
    with pytest.raises(ValueError, match=r"feat1: expected \(2, 24, 64\)"):
        model.apply({"params": p}, f[:, :20], q, f, q, s1, s1, (64, 96), method="decode")
    with pytest.raises(ValueError, match="ManyAR_PatchEmbed needs landscape tensors"):
        model.apply({"params": p}, f, q, f, q, s1, s1, (96, 64), method="decode")
    with pytest.raises(ValueError, match=r"true_shape: expected shape \(2, 2\)"):
        model.apply({"params": p}, a, s1[:1], method="encode")
