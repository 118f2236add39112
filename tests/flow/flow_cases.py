"""Shared helpers for the flow-network fixture tests (../shared/fixtures/flow, README §3 tolerances)."""

from __future__ import annotations

import json

import jax
import numpy as np
from conftest import shared_path

# computed from the inputs by one pass, no recurrence: README §3 bound 1e-5 * max|ref|
SINGLE_PASS = {"pad_image1", "pad_image2", "cnet_out", "net_init", "context", "fmap1", "fmap2", "coords2_it1",
               "corr_lookup_it1", "net_it1", "delta_flow_it1", "corr_pyr_0", "corr_pyr_1", "corr_pyr_2",
               "corr_pyr_3"}
# the final flow and everything after one or more refinement iterations: 1e-4 * max|ref| (README §3: 25-100x the
# measured float32 noise floor of the official code, which grows with the number of iterations)
TOL_FINAL, TOL_SINGLE = 1e-4, 1e-5
INPUT_KEYS = {"image1", "image2", "iters", "true_shift"}


def load_variant(variant: str):
    folder = shared_path("fixtures", "flow", variant)
    meta = json.loads((folder / "meta.json").read_text())
    return np.load(folder / "io.npz"), {c["name"]: c for c in meta["cases"]}


def nhwc(a: np.ndarray) -> np.ndarray:
    return np.moveaxis(a, 1, -1)


def to_ref_layout(name: str, ours: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Our NHWC arrays -> the fixture's NCHW / stacked / (N*h*w, 1, h2, w2) layouts."""
    ours = np.asarray(ours)
    if name.startswith("corr_pyr_"):
        return ours.reshape(ref.shape)
    if ours.ndim == 5:  # (steps, B, h, w, C) -> (steps, B, C, h, w)
        return np.moveaxis(ours, -1, 2)
    if ours.ndim == 4:
        return np.moveaxis(ours, -1, 1)
    return ours


def run(model, variables, image1, image2, iters: int, intermediates: bool):
    fn = jax.jit(lambda v, a, b: model.apply(v, a, b, iters=iters, return_intermediates=intermediates))
    return jax.tree.map(np.asarray, fn(variables, image1, image2))


def check(name: str, ours: np.ndarray, ref: np.ndarray, single_pass: bool | None = None) -> float:
    """Assert the README tolerance (single-pass or final, by name unless given); returns max|d| / max|ref|."""
    got = to_ref_layout(name, ours, ref)
    assert got.shape == ref.shape, (name, got.shape, ref.shape)
    tol = TOL_SINGLE if (name in SINGLE_PASS if single_pass is None else single_pass) else TOL_FINAL
    scale = float(np.abs(ref).max())
    d = float(np.abs(got - ref).max())
    assert d <= tol * max(scale, 1e-6), f"{name}: max|d| {d:.3g} > {tol:g} * max|ref| {scale:.3g}"
    return d / max(scale, 1e-6)
