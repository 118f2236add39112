"""Shared by the SAM2 video tests: the tiny fixture model loaded by `load_sam2` (once per process: the load
traces the model's init), its io.npz arrays, and a jitted `model.apply` (one XLA program instead of eager
op-by-op dispatch, ~5x less CPU for the memory encoder)."""

import functools

import numpy as np


@functools.cache
def tiny_model(tiny_dir):
    from monst3r_jax.sam2.load import load_sam2

    model, variables = load_sam2(tiny_dir / "checkpoint.pt", "tiny")
    with np.load(tiny_dir / "io.npz") as z:
        io = {k: z[k] for k in z.files}
    for a in io.values():
        a.flags.writeable = False  # shared by every test module: none may change it
    return model, variables, io


def jit_apply(model, variables, method, *args):
    """``model.apply(variables, *args, method=method)`` as one jitted program; static values go in ``method``."""
    import jax

    return jax.jit(lambda v, *a: model.apply(v, *a, method=method))(variables, *args)
