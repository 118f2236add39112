"""monst3r_jax.health: each check fires on its bad case and stays silent on a plausible result; the warnings
reach the output folder's marker file and the report's warnings panel."""

import json

import numpy as np
import pytest

from monst3r_jax.health import BUNDLED_SMALL_MODEL, check_arrays, check_reconstruction
from monst3r_jax.outputs import MARKER, Reconstruction, write_output_folder


def _rec(n=4, h=32, w=48, f=50.0, meta=None):
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = np.arange(n) * 0.1
    k = np.tile(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]]), (n, 1, 1))
    conf = np.full((n, h, w), 3.0)
    return Reconstruction(images=np.zeros((n, h, w, 3), np.uint8), c2w=c2w, intrinsics=k,
                          depths=np.ones((n, h, w), np.float32), conf=conf, init_conf=conf.copy(),
                          dynamic_masks=np.zeros((n, h, w), bool), meta=dict(meta or {"final objective": "0.0123"}))


def test_plausible_result_has_no_warning():
    assert check_reconstruction(_rec()) == []


@pytest.mark.parametrize("objective", ["nan", "inf", float("nan"), "-inf"])
def test_non_finite_objective(objective):
    (w,) = check_reconstruction(_rec(meta={"final objective": objective}))
    assert "the final objective is" in w and "diverged" in w


def test_non_finite_parameters_name_the_frames():
    rec = _rec()
    rec.c2w[2, 0, 3] = np.nan
    rec.depths[3, 0, 0] = np.inf
    ws = check_reconstruction(rec)
    assert any(w.startswith("camera poses contain non-finite values") and "frames 2" in w for w in ws), ws
    assert any(w.startswith("depth maps contain non-finite values") and "frames 3" in w for w in ws), ws


@pytest.mark.parametrize("stop,warned", [("non_finite", True), ("converged", False), ("max_iters", False)])
def test_non_finite_stop(stop, warned):
    ws = check_reconstruction(_rec(meta={"final objective": "0.5", "solver stop": stop}))
    assert any("stop: non_finite" in w for w in ws) == warned and len(ws) == int(warned)


@pytest.mark.parametrize("text,warned", [("0/6", True), ("2/6", True), ("3/6", False), ("6/6", False)])
def test_pnp_failing_on_most_frames(text, warned):
    ws = check_reconstruction(_rec(meta={"pnp success": text}))
    assert any("PnP succeeded on only" in w and "identity pose" in w for w in ws) == warned


@pytest.mark.parametrize("factor,warned", [(3.5, True), (2.5, False), (0.5, False), (0.15, True)])
def test_implausible_focal(factor, warned):
    diag = np.hypot(32, 48)  # 57.7 px
    ws = check_arrays(intrinsics=_rec(f=factor * diag).intrinsics, hw=(32, 48))
    assert bool(ws) == warned and all("implausible focal length" in w for w in ws)


def test_synthetic_small_model_on_real_footage(tmp_path):
    assert any("synthetic clips only" in w for w in check_reconstruction(_rec(), weights=BUNDLED_SMALL_MODEL))
    assert check_reconstruction(_rec(), weights=BUNDLED_SMALL_MODEL, synthetic_input=True) == []
    copy = tmp_path / "copy"  # a copy of it is recognised by its training.json
    copy.mkdir()
    (copy / "training.json").write_text(json.dumps({"trained_on": "procedural synthetic 64x96 clips"}))
    assert check_reconstruction(_rec(), weights=copy)
    assert check_reconstruction(_rec(), weights=tmp_path / "model.pth") == []


def test_warnings_reach_the_marker_and_the_report(tmp_path):
    rec = _rec(meta={"final objective": "nan", "pnp success": "0/4"})
    rec.meta["warnings"] = check_reconstruction(rec)
    out = write_output_folder(tmp_path / "o", rec, glb=False, colmap=False)
    marker = json.loads((out / MARKER).read_text())
    assert marker["monst3r_jax_output"] == 1 and len(marker["warnings"]) == 2
    page = (out / "report.html").read_text()
    assert "Warnings (2)" in page and "PnP succeeded on only 0 of 4 frames" in page
    clean = write_output_folder(tmp_path / "c", _rec(), glb=False, colmap=False)
    assert "Health checks: no warnings." in (clean / "report.html").read_text()
