"""Shared by the SAM2 video tests: the tiny fixture model loaded by `load_sam2`, and its io.npz arrays."""

import numpy as np


def tiny_model(tiny_dir):
    from monst3r_jax.sam2.load import load_sam2

    model, variables = load_sam2(tiny_dir / "checkpoint.pt", "tiny")
    return model, variables, dict(np.load(tiny_dir / "io.npz"))
