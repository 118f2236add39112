"""Benchmark frame loading: the demo crop vs the eval scripts' --no_crop resize (PIPELINE §1)."""

import numpy as np
import PIL.Image
import pytest

from monst3r_jax.eval.runner import load_eval_frames


def _kitti_like(path):
    """1242x375 grey frame whose top 20 rows are red: the 512 crop removes the top rows, no-crop keeps them."""
    a = np.full((375, 1242, 3), 128, np.uint8)
    a[:20] = (255, 0, 0)
    PIL.Image.fromarray(a).save(path)


def test_no_crop_resizes_instead_of_cropping(tmp_path):
    p = tmp_path / "0000000005.png"
    _kitti_like(p)
    crop = load_eval_frames([p], size=512, crop=True)
    full = load_eval_frames([p], size=512, crop=False)
    # long side 512 -> 512x155; halfh = ((2*77)//16)*8 = 72, so both give 512x144 (PIPELINE §1: KITTI 512x144)
    assert crop.images.shape == full.images.shape == (2, 144, 512, 3)  # single frame duplicated
    assert full.original_sizes[0] == (1242, 375)
    # the red band is 20*155/375 ~ 8.3 rows after the resize: crop drops the top 5 rows, no-crop squeezes 155->144
    red = lambda im: int(np.sum((im[:, 256, 0] > 200) & (im[:, 256, 1] < 60)))  # noqa: E731
    assert red(full.images[0]) == pytest.approx(8.3 * 144 / 155, abs=1.0)
    assert red(crop.images[0]) == pytest.approx(8.3 - 5.5, abs=1.0)
    assert tuple(full.images[0, 0, 256]) == (255, 0, 0)


def test_no_crop_224_is_square_and_bad_image_is_named(tmp_path):
    p = tmp_path / "a.png"
    _kitti_like(p)
    assert load_eval_frames([p, p], size=224, crop=False).images.shape == (2, 224, 224, 3)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="cannot read image .*bad.png"):
        load_eval_frames([bad], size=512, crop=False)
