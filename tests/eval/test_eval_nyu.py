"""`monst3r-jax eval --benchmark nyu_depth` end to end: a tiny fake NYU-v2 val tree (the official layout,
val/nyu_images/<name>.png + val/nyu_depths/<name>.npy, written here), each image run through the tiny fixture
network at the official 512 with --no_crop.

Checked: the written depth is the official eval_depth construction (the image duplicated, the symmetric
pair list [(copy, image), (image, copy)] through the joint per-pair forward, pred1 z averaged), recomputed
here independently of `single_frame_depth`'s (i, i) encode-once path; the metrics are per-image median
scaling with no cap on the prediction resized to the GT size with cv2 INTER_CUBIC, recomputed in float64
here; the table is the valid-pixel weighted mean; a second run skips every image.
"""

import json

import cv2
import numpy as np
import PIL.Image
import pytest
from conftest import shared_path

from monst3r_jax.cli import main

NAMES = ("00001", "00002")
W, H = 70, 50  # -> 512x366 -> 512x352: resized (no crop) or cropped differ, unlike 640x480 (-> 512x384)


def _fake_nyu(root):
    val = root / "val"
    (val / "nyu_images").mkdir(parents=True)
    (val / "nyu_depths").mkdir(parents=True)
    yy, xx = np.mgrid[0:H, 0:W]
    for k, n in enumerate(NAMES):
        rgb = np.stack([127 + 100 * np.sin(xx / 6 + k + c) * np.cos(yy / 5 - c) for c in range(3)], -1)
        PIL.Image.fromarray(rgb.astype(np.uint8)).save(val / "nyu_images" / f"{n}.png")
        gt = (1.0 + 0.05 * xx + 0.02 * yy + k).astype(np.float32)
        gt[: 4 + 4 * k, :10] = 0  # invalid pixels (different counts, so the table weights matter)
        np.save(val / "nyu_depths" / f"{n}.npy", gt)
    return val


def _official_depth(image, model, params):
    """pred1 z averaged over the symmetric pair of the duplicated image, joint forward (not encode-once)."""
    from monst3r_jax.eval.runner import load_eval_frames
    from monst3r_jax.inference import pairwise_inference

    frames = load_eval_frames([image], size=512, crop=False)  # -> the image and its copy
    assert len(frames.images) == 2
    out = pairwise_inference(model, params, frames.normalized(), np.array([[1, 0], [0, 1]]), batch_size=1,
                             progress=False, encode_once=False)
    return out["pts1"][..., 2].astype(np.float64).mean(0)


def _median_metrics(pred, gt):
    """float64 reference: INTER_CUBIC resize, s = torch lower median ratio, Abs Rel, delta < 1.25."""
    p = cv2.resize(pred.astype(np.float32), (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_CUBIC)
    valid = gt > 0
    p, g = p[valid].astype(np.float64), gt[valid].astype(np.float64)
    k = (g.size - 1) // 2
    s = np.sort(g)[k] / np.sort(p)[k]
    pa = np.maximum(s * p, 1e-5)
    return {"abs_rel": np.mean(np.abs(s * p - g) / g), "delta_1_25": np.mean(np.maximum(pa / g, g / pa) < 1.25),
            "scale": s, "valid_pixels": int(valid.sum())}


@pytest.mark.slow
def test_eval_nyu_single_frame_end_to_end(tmp_path, capsys):
    from monst3r_jax.io.checkpoint import load_model

    weights = shared_path("fixtures", "model", "tiny_dpt", "checkpoint.pth")
    root, out = tmp_path / "nyu-v2", tmp_path / "out"
    val = _fake_nyu(root)
    argv = ["eval", "--benchmark", "nyu_depth", "--data", str(root), "--weights", str(weights),
            "--output", str(out)]
    assert main(argv) == 0
    model, params = load_model(weights)
    refs = {}
    for n in NAMES:
        pred = np.load(out / n / "frame_0000.npy")
        assert pred.shape == (352, 512) and pred.dtype == np.float32
        ref = _official_depth(val / "nyu_images" / f"{n}.png", model, params)
        # encode-once (i, i) vs the joint forward on the duplicated pair: float32 reassociation only
        np.testing.assert_allclose(pred, ref, rtol=1e-4, atol=1e-5 * np.abs(ref).max())
        m = json.loads((out / n / "metrics.json").read_text())
        assert m["settings"]["no_crop"] is True and m["settings"]["size"] == 512
        d = m["depth"]["median"]
        refs[n] = r = _median_metrics(pred, np.load(val / "nyu_depths" / f"{n}.npy"))
        assert d["valid_pixels"] == r["valid_pixels"]
        assert d["scale"] == pytest.approx(r["scale"], rel=1e-6) and d["shift"] == 0.0
        assert d["abs_rel"] == pytest.approx(r["abs_rel"], rel=1e-5)
        assert d["delta_1_25"] == pytest.approx(r["delta_1_25"], abs=1.0 / r["valid_pixels"])
    assert refs["00001"]["valid_pixels"] != refs["00002"]["valid_pixels"]
    # the table: valid-pixel weighted mean over images (depth_metric.ipynb); NYU writes no pose summary
    tj = json.loads((out / "table_nyu_depth_depth_median.json").read_text())
    w = np.array([refs[n]["valid_pixels"] for n in NAMES], float)
    want = np.dot(w, [refs[n]["abs_rel"] for n in NAMES]) / w.sum()
    assert tj["mean"]["abs_rel"] == pytest.approx(want, rel=1e-5)
    assert not (out / "_error_log.txt").exists()

    # resumable: the second run neither loads the model (the weights path is absent) nor predicts
    before = (out / NAMES[0] / "frame_0000.npy").stat().st_mtime_ns
    capsys.readouterr()
    assert main(argv[:5] + ["--weights", str(tmp_path / "absent.pth")] + argv[7:]) == 0
    assert capsys.readouterr().out.count("skipping") == len(NAMES)
    assert (out / NAMES[0] / "frame_0000.npy").stat().st_mtime_ns == before


def test_single_frame_depth_rejects_bad_frames():
    from monst3r_jax.images import InputError
    from monst3r_jax.pipeline import single_frame_depth

    with pytest.raises(InputError, match=r"\(N, H, W, 3\) uint8"):
        single_frame_depth(np.zeros((2, 32, 32, 3), np.float32), None, None)
