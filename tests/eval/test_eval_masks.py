"""`monst3r-jax eval --masks gt|DIR` (the official --use_gt_mask): the ground-truth (or the user's) dynamic masks
are the ones the alignment gets and the output folder keeps; benchmarks without ground-truth masks refuse `gt`
in one line before any work."""

import json

import numpy as np
import PIL.Image
import pytest
from conftest import shared_path

import monst3r_jax.align.api as api
from monst3r_jax.cli import main
from monst3r_jax.eval import benchmarks as B
from monst3r_jax.eval.runner import load_synthetic_masks

SCENE, N = "room_orbit", 3


def test_synthetic_gt_and_folder_masks_reach_the_alignment(tmp_path, monkeypatch):
    scenes = shared_path("bench", "scenes")
    shared_path("bench", "tools", "export_pairs.py")
    seen = []
    real = api.global_align

    def spy(pairs, *a, **kw):
        seen.append(kw.get("dynamic_masks"))
        return real(pairs, *a, **kw)

    monkeypatch.setattr(api, "global_align", spy)
    out = tmp_path / "out"
    argv = ["eval", "--benchmark", "synthetic", "--data", str(scenes), "--output", str(out), "--seq", SCENE,
            "--frames", str(N), "--solver", "adam", "--niter", "2"]
    gt = load_synthetic_masks(scenes / SCENE)[:N]
    assert gt.any() and not gt.all()
    assert main(argv + ["--masks", "gt"]) == 0
    np.testing.assert_array_equal(seen[-1], gt)
    written = np.stack([np.asarray(PIL.Image.open(out / SCENE / f"dynamic_mask_{i}.png")) > 0 for i in range(N)])
    np.testing.assert_array_equal(written, gt)  # given masks are used as they are (not re-estimated)
    assert json.loads((out / SCENE / "metrics.json").read_text())["settings"]["masks"] == "gt"

    # DIR: one file per frame of the scene (more files than --frames: the first ones), other masks than the GT
    user = tmp_path / "masks" / SCENE
    user.mkdir(parents=True)
    box = np.zeros(gt.shape[1:], bool)
    box[20:60, 30:90] = True
    for i in range(N + 2):
        PIL.Image.fromarray((np.roll(box, 7 * i, axis=1) * 255).astype(np.uint8)).save(user / f"m_{i:03d}.png")
    assert main(argv + ["--masks", str(user.parent)]) == 0  # other settings: the scene is aligned again
    want = np.stack([np.roll(box, 7 * i, axis=1) for i in range(N)])
    np.testing.assert_array_equal(seen[-1], want)
    assert len(seen) == 2


@pytest.mark.parametrize("bench, masks, expect", [
    ("tum_pose", "gt", "--masks gt: the tum_pose benchmark has no ground-truth dynamic masks"),
    ("davis", "gt", "--masks gt: the davis benchmark has no ground-truth dynamic masks"),
    ("nyu_depth", "gt", "--masks: nyu_depth is single-frame depth"),
    ("sintel_pose", "NOSUCH", "no such folder"),
])
def test_masks_refused_before_any_work(tmp_path, capsys, bench, masks, expect):
    masks = str(tmp_path / masks) if masks == "NOSUCH" else masks
    out = tmp_path / "out"
    argv = ["eval", "--benchmark", bench, "--data", str(tmp_path), "--output", str(out), "--masks", masks]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert expect in err and "\n" not in err
    assert not out.exists()


def test_sintel_gt_mask_files(tmp_path):
    """training/dynamic_label_perfect/<seq>/<frame>.png beside training/final/<seq>/<frame>.png; one missing
    mask is a one-line error naming it."""
    imgs = [tmp_path / "training" / "final" / "alley_2" / f"frame_{i:04d}.png" for i in (1, 2)]
    masks = [tmp_path / "training" / "dynamic_label_perfect" / "alley_2" / p.name for p in imgs]
    seq = B.Sequence("sintel", "alley_2", imgs)
    masks[0].parent.mkdir(parents=True)
    masks[0].write_bytes(b"")
    with pytest.raises(FileNotFoundError, match=r"1 of 2 ground-truth dynamic masks missing \(first .*frame_0002"):
        B.sintel_gt_mask_files(seq)
    masks[1].write_bytes(b"")
    assert B.sintel_gt_mask_files(seq) == masks
