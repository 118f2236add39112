"""Frame loading: the official resize/crop sizes (PIPELINE.md §1 table) and input errors."""

import numpy as np
import PIL.Image
import pytest
from conftest import shared_path

from monst3r_jax.images import InputError, crop_image, load_frames

# (original W, H) -> (W, H) after crop at 512, from the official table
CASES_512 = [((854, 480), (512, 288)), ((1024, 436), (512, 208)), ((640, 480), (512, 384)),
             ((1242, 375), (512, 144)), ((300, 200), (512, 336)), ((480, 854), (288, 512)),
             ((512, 512), (512, 384))]


@pytest.mark.parametrize("orig,expected", CASES_512)
def test_crop_sizes_512(orig, expected):
    img = PIL.Image.new("RGB", orig)
    assert crop_image(img, 512).size == expected


@pytest.mark.parametrize("orig", [(854, 480), (480, 854), (1024, 436), (640, 480)])
def test_crop_sizes_224(orig):
    assert crop_image(PIL.Image.new("RGB", orig), 224).size == (224, 224)


def test_crop_is_centred():
    # a gradient image: after a pure crop (no resize, size = long side) the centre column survives
    w, h = 512, 300
    arr = np.tile(np.arange(w, dtype=np.uint8)[None, :, None] % 251, (h, 1, 3))
    out = np.asarray(crop_image(PIL.Image.fromarray(arr), 512))
    assert out.shape == (288, 512, 3)  # halfh = (300//16)*8 = 144 ... -> rows 6..294
    np.testing.assert_array_equal(out, arr[6:294])


def test_video_and_folder(tmp_path):
    video = shared_path("data", "lady-running.mp4")
    fr = load_frames(video, size=224, num_frames=3)
    assert fr.images.shape == (3, 224, 224, 3) and fr.images.dtype == np.uint8
    assert fr.names[1].endswith("_frame_1")
    folder = shared_path("data", "lady-running")
    fr2 = load_frames(folder, size=512, num_frames=2)
    assert fr2.images.shape == (2, 288, 512, 3)
    x = fr2.normalized()
    assert x.min() >= -1.0 and x.max() <= 1.0


def test_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_frames(tmp_path / "nope")
    with pytest.raises(InputError, match="no images"):
        load_frames(tmp_path)
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video")
    with pytest.raises(InputError, match="video"):
        load_frames(bad)
    PIL.Image.new("RGB", (10, 10)).save(tmp_path / "small.png")
    with pytest.raises(InputError, match="smaller than 16"):
        load_frames(tmp_path / "small.png")
    d = tmp_path / "mixed"
    d.mkdir()
    PIL.Image.new("RGB", (640, 480)).save(d / "a.png")
    PIL.Image.new("RGB", (854, 480)).save(d / "b.png")
    with pytest.raises(InputError, match="different sizes"):
        load_frames(d)


def test_single_frame_duplicated_and_modes_converted(tmp_path):
    PIL.Image.new("L", (64, 48), color=128).save(tmp_path / "g.png")
    fr = load_frames(tmp_path / "g.png", size=512)
    assert fr.images.shape[0] == 2 and fr.images.shape[-1] == 3
    assert (fr.images == 128).all()
    PIL.Image.new("RGBA", (64, 48), color=(10, 20, 30, 0)).save(tmp_path / "a.png")
    fr = load_frames(tmp_path / "a.png", size=512)
    assert tuple(fr.images[0, 0, 0]) == (10, 20, 30)


def test_bit_depths_and_channel_layouts(tmp_path):
    """16-bit grayscale is scaled by 255/65535 (PIL's convert clips it white); 16-bit RGB, grayscale, RGBA
    and palette images come out 8-bit RGB; float images are refused."""
    from monst3r_jax.images import _open_image

    ramp = np.linspace(0, 65535, 64 * 96).reshape(64, 96).astype(np.uint16)
    PIL.Image.fromarray(ramp).save(tmp_path / "g16.png")
    got = np.asarray(_open_image(tmp_path / "g16.png"))
    assert got.shape == (64, 96, 3) and got.dtype == np.uint8
    np.testing.assert_array_equal(got[..., 0], np.round(ramp / 257.0).astype(np.uint8))
    import cv2

    rgb16 = np.stack([ramp, ramp // 2, ramp // 4], -1)
    cv2.imwrite(str(tmp_path / "c16.png"), rgb16[..., ::-1])
    assert np.abs(np.asarray(_open_image(tmp_path / "c16.png")).astype(int) - (rgb16 >> 8)).max() <= 1
    base = np.random.default_rng(0).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    PIL.Image.fromarray(base[..., 0]).save(tmp_path / "l.png")
    PIL.Image.fromarray(np.dstack([base, np.full((64, 96), 7, np.uint8)])).save(tmp_path / "rgba.png")
    np.testing.assert_array_equal(np.asarray(_open_image(tmp_path / "l.png")), np.dstack([base[..., 0]] * 3))
    np.testing.assert_array_equal(np.asarray(_open_image(tmp_path / "rgba.png")), base)  # alpha dropped
    PIL.Image.fromarray(np.zeros((32, 32), np.float32)).save(tmp_path / "f.tiff")
    with pytest.raises(InputError, match="floating-point images are not supported"):
        _open_image(tmp_path / "f.tiff")
