"""Health checks of a result: what a user should be told even when the run "worked".

    warnings = check_reconstruction(rec, weights="path/to/weights", synthetic_input=False)

Each check returns plain sentences (no exceptions): the commands print them, put them into the summary,
the output folder's marker file and the report's warnings panel. Checks: a non-finite objective or
parameters (a diverged solve), a solve stopped by non-finite values, PnP failing on most frames
(feed-forward poses fall back to identity), an implausible focal length, and the bundled synthetic-only
small model run on real footage. `NetworkOutputCheck` refuses non-finite network outputs per pair.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import re

import numpy as np

# focal lengths outside [FOCAL_LO, FOCAL_HI] x the image diagonal (in pixels): a 3x-diagonal focal is a
# ~19 deg diagonal field of view (a long telephoto), 0.2x is ~136 deg (beyond most fisheye-free lenses)
FOCAL_LO, FOCAL_HI = 0.2, 3.0
PNP_MIN_SUCCESS = 0.5  # warn when PnP succeeded on fewer than this fraction of the frames

BUNDLED_SMALL_MODEL = pathlib.Path(__file__).resolve().parent / "assets" / "small_model"

__all__ = ["check_reconstruction", "check_arrays", "is_synthetic_only_model", "NonFiniteOutputError",
           "NetworkOutputCheck", "FOCAL_LO", "FOCAL_HI"]


def _as_float(v) -> float | None:
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def check_arrays(c2w=None, intrinsics=None, depths=None, objective=None, hw=None) -> list[str]:
    """Warnings for the solver outputs: non-finite values and an implausible focal.

    c2w (N, 4, 4), intrinsics (N, 3, 3), depths (N, H, W), objective: the final objective (a number or
    its printed text); hw: (H, W) for the focal check (default: from depths)."""
    out = []
    obj = _as_float(objective)
    if objective is not None and (obj is None or not math.isfinite(obj)):
        out.append(f"the final objective is {objective}: the solve diverged; the poses and depths are not "
                   "usable (try --solver adam or other weights)")
    for name, arr in (("camera poses", c2w), ("intrinsics", intrinsics), ("depth maps", depths)):
        if arr is None:
            continue
        bad = ~np.isfinite(np.asarray(arr, np.float64))
        if bad.any():
            frames = np.flatnonzero(bad.reshape(len(bad), -1).any(1))
            out.append(f"{name} contain non-finite values ({bad.mean():.1%} of the entries; frames "
                       f"{_frames(frames)})")
    if hw is None and depths is not None:
        hw = np.shape(depths)[1:3]
    if intrinsics is not None and hw is not None:
        f = np.asarray(intrinsics, np.float64)[:, [0, 1], [0, 1]].reshape(-1)
        f = f[np.isfinite(f)]
        diag = float(np.hypot(*hw))
        if len(f) and (f.max() > FOCAL_HI * diag or f.min() < FOCAL_LO * diag):
            out.append(f"implausible focal length: {f.min():.0f}-{f.max():.0f} px for a {hw[0]}x{hw[1]} image "
                       f"(diagonal {diag:.0f} px; expected {FOCAL_LO}x-{FOCAL_HI}x the diagonal)")
    return out


def _frames(idx: np.ndarray, k: int = 6) -> str:
    s = ", ".join(str(int(i)) for i in idx[:k])
    return s + (" ..." if len(idx) > k else "")


def _stop_warning(meta: dict) -> list[str]:
    if str(meta.get("solver stop", "")) != "non_finite":  # solution.Stop.NON_FINITE
        return []
    return ["the solver met non-finite values and stopped at its last finite iterate (stop: non_finite): the "
            "result may be far from converged (try --solver adam or other weights)"]


def _pnp_warning(meta: dict) -> list[str]:
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(meta.get("pnp success", "")))
    if not m:
        return []
    ok, n = int(m[1]), int(m[2])
    if n and ok < PNP_MIN_SUCCESS * n:
        return [f"PnP succeeded on only {ok} of {n} frames: the others keep an identity pose (feed-forward "
                "mode); use --mode optimize"]
    return []


def is_synthetic_only_model(weights) -> bool:
    """True for the bundled small model (or a copy of it): trained on procedural synthetic clips only."""
    if weights is None:
        return False
    p = pathlib.Path(os.fspath(weights))
    if not p.is_dir():
        return False
    if p.resolve() == BUNDLED_SMALL_MODEL:
        return True
    info = p / "training.json"
    try:
        trained_on = json.loads(info.read_text()).get("trained_on", "") if info.is_file() else ""
    except (OSError, ValueError):
        return False
    return "synthetic" in str(trained_on).lower()


def check_reconstruction(rec, weights=None, synthetic_input: bool = False) -> list[str]:
    """All warnings for a `Reconstruction` (its arrays and ``rec.meta``: 'final objective', 'pnp success').

    weights: the checkpoint the network stage used; synthetic_input: the frames are a procedural synthetic
    clip (the demo), for which the bundled small model is the right one."""
    meta = getattr(rec, "meta", {}) or {}
    out = check_arrays(rec.c2w, rec.intrinsics, rec.depths, meta.get("final objective"))
    out += _stop_warning(meta) + _pnp_warning(meta)
    if not synthetic_input and is_synthetic_only_model(weights):
        out.append("these weights were trained on procedural synthetic clips only: on real footage expect "
                   "wrong depths, focal and poses (use converted MonST3R weights, see `monst3r-jax convert`)")
    return out


class NonFiniteOutputError(ValueError):
    """The network returned NaN / Inf for some pairs (broken weights, or an overflow on this input)."""


class NetworkOutputCheck:
    """Per-pair NaN / Inf check of the network stage's outputs, batch by batch.

    ``check(rows, outputs) -> ok`` ((B,) bool: the rows whose pts1 / conf1 / pts2 / conf2 are all finite)
    records the others; ``raise_if_any()`` then raises one `NonFiniteOutputError` line naming the pairs (i, j).
    An error and not a warning: every later stage (MST focal and PnP, the objective's sums, the saved-pairs
    file) needs finite points, so a run past this point would only end in a NaN solve or a refused file.
    """

    def __init__(self, edges):
        self.edges = np.asarray(edges).reshape(-1, 2)
        self.bad: dict[int, tuple[str, float]] = {}  # row -> (keys with non-finite values, fraction of values)

    def check(self, rows, outputs: dict) -> np.ndarray:
        rows = np.asarray(rows, np.int64).reshape(-1)
        ok = np.ones(len(rows), bool)
        nonfinite = {k: ~np.isfinite(np.asarray(v)).reshape(len(rows), -1) for k, v in outputs.items()}
        for b, r in enumerate(rows):
            keys = [k for k, m in nonfinite.items() if m[b].any()]
            if keys:
                ok[b] = False
                frac = sum(float(nonfinite[k][b].sum()) for k in keys) / sum(m[b].size for m in nonfinite.values())
                self.bad[int(r)] = ("/".join(keys), frac)
        return ok

    def raise_if_any(self) -> None:
        if not self.bad:
            return
        rows = sorted(self.bad)
        shown = "; ".join(f"({self.edges[r, 0]}, {self.edges[r, 1]}) {self.bad[r][0]} {self.bad[r][1]:.1%}"
                          for r in rows[:6]) + (" ..." if len(rows) > 6 else "")
        raise NonFiniteOutputError(f"the network returned non-finite values (NaN/Inf) for {len(rows)} of "
                                   f"{len(self.edges)} pairs (i, j): {shown}; the weights are broken or overflow "
                                   "on this input (nothing was aligned)")
