"""`io.mask_files.read_mask_folder`: name order, the frames' crop geometry, nearest resize, one-line errors."""

from __future__ import annotations

import numpy as np
import PIL.Image
import pytest

from monst3r_jax.images import crop_image
from monst3r_jax.io.mask_files import read_mask_folder, zero_mostly_dynamic


def test_masks_follow_the_frames_crop_and_name_order(tmp_path):
    rng = np.random.default_rng(0)
    full = rng.random((3, 300, 400)) > 0.5  # original frame size 400x300 (w x h)
    for i, m in enumerate(full):
        PIL.Image.fromarray(m.astype(np.uint8) * 255).save(tmp_path / f"{2 - i:02d}.png")  # reversed names
    frame = crop_image(PIL.Image.new("RGB", (400, 300)), 512)
    hw = (frame.size[1], frame.size[0])
    got = read_mask_folder(tmp_path, 3, hw, [(400, 300)] * 3, 512)
    assert got.shape == (3, *hw) and got.dtype == bool
    for i in range(3):  # file 00 is full[2]: nearest sampling keeps the values exactly 0 / 1
        ref = crop_image(PIL.Image.fromarray(full[2 - i].astype(np.uint8) * 255), 512, resample=PIL.Image.NEAREST)
        np.testing.assert_array_equal(got[i], np.asarray(ref) > 127)


def test_npy_masks_at_working_size_and_other_sizes(tmp_path):
    m = np.zeros((4, 6), bool)
    m[1:3, 2:5] = True
    np.save(tmp_path / "a.npy", m.astype(np.float32))
    np.save(tmp_path / "b.npy", np.kron(m, np.ones((2, 2))).astype(np.uint8))  # twice the size: nearest back
    got = read_mask_folder(tmp_path, 2, (4, 6))
    np.testing.assert_array_equal(got[0], m)
    np.testing.assert_array_equal(got[1], m)


@pytest.mark.parametrize("case, msg", [
    ("count", "--masks {d}: 1 mask files (.png, .npy) for 2 frames"),
    ("nan", "contains non-finite values"),
    ("3d", "must be a 2-D mask"),
    ("missing", "no such folder"),
    ("all", "every pixel of every mask is dynamic"),
])
def test_bad_mask_folders_fail_in_one_line(tmp_path, case, msg):
    d = tmp_path / "m"
    d.mkdir()
    arr = {"count": np.zeros((4, 6)), "nan": np.full((4, 6), np.nan), "3d": np.zeros((2, 4, 6)),
           "missing": np.zeros((4, 6)), "all": np.ones((4, 6))}[case]
    np.save(d / "0.npy", arr)
    if case != "count":
        np.save(d / "1.npy", np.ones((4, 6)) if case == "all" else np.zeros((4, 6)))
    with pytest.raises(ValueError) as e:
        read_mask_folder(d if case != "missing" else tmp_path / "nope", 2, (4, 6))
    assert msg.format(d=d) in str(e.value) and "\n" not in str(e.value)


def test_official_rule_empties_frames_at_least_80_percent_dynamic(tmp_path):
    """Frame 0: 79 of 100 pixels dynamic (kept); frame 1: exactly 80 (emptied); frame 2: all (emptied). Without
    ``official`` the masks are as written."""
    masks = np.zeros((3, 10, 10), bool)
    masks[0].flat[:79] = True
    masks[1].flat[:80] = True
    masks[2] = True
    for i, m in enumerate(masks):
        np.save(tmp_path / f"{i:03d}.npy", m)
    out = read_mask_folder(tmp_path, 3, (10, 10), official=True)
    np.testing.assert_array_equal(out[0], masks[0])
    assert not out[1].any() and not out[2].any()
    np.testing.assert_array_equal(read_mask_folder(tmp_path, 3, (10, 10)), masks)
    np.testing.assert_array_equal(zero_mostly_dynamic(masks), out)
