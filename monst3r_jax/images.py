"""Loading frames the way the official demo does: folder of images or a video, resize + crop.

Official behaviour (PIPELINE.md §1): images are sorted by basename, EXIF-transposed and converted
to RGB; videos are read with OpenCV, optionally subsampled to ``fps`` and cut to ``num_frames``.
Each frame is resized so its long side is ``size`` (512) or its short side is about 224, then
centre-cropped to multiples of 16. LANCZOS is used when shrinking, BICUBIC otherwise.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib

import numpy as np
import PIL.Image
import PIL.ImageOps

IMAGE_EXTS = (".jpg", ".jpeg", ".png")
VIDEO_EXTS = (".mp4", ".avi", ".mov")
MIN_SIDE = 16


class InputError(ValueError):
    """Bad user input (path, file, image size): the message names the problem."""


@dataclasses.dataclass
class Frames:
    images: np.ndarray  # (N, H, W, 3) uint8 RGB after resize/crop
    names: list[str]  # per-frame instance names (path, or '{video}_frame_{k}')
    original_sizes: list[tuple[int, int]]  # (width, height) before resizing

    @property
    def true_shape(self) -> np.ndarray:  # (N, 2) int32 (height, width)
        n, h, w, _ = self.images.shape
        return np.tile(np.array([[h, w]], np.int32), (n, 1))

    def normalized(self) -> np.ndarray:
        """(N, H, W, 3) float32 in [-1, 1], the network's input convention."""
        return (self.images.astype(np.float32) / 255.0 - 0.5) / 0.5


def _resize_long_side(img: PIL.Image.Image, long_edge: int, resample=None) -> PIL.Image.Image:
    s = max(img.size)
    interp = resample if resample is not None else PIL.Image.LANCZOS if s > long_edge else PIL.Image.BICUBIC
    new = tuple(int(round(x * long_edge / s)) for x in img.size)
    return img.resize(new, interp)


def crop_image(img: PIL.Image.Image, size: int = 512, square_ok: bool = False, resample=None) -> PIL.Image.Image:
    """Official `crop_img(..., crop=True)`: resize then centre-crop to multiples of 16 (``resample``: a PIL
    filter instead of LANCZOS / BICUBIC, e.g. NEAREST for masks)."""
    w1, h1 = img.size
    if min(w1, h1) < MIN_SIDE:
        raise InputError(f"image of {w1}x{h1} px is smaller than {MIN_SIDE} px on a side")
    if size == 224:
        img = _resize_long_side(img, round(size * max(w1 / h1, h1 / w1)), resample)
    else:
        img = _resize_long_side(img, size, resample)
    w, h = img.size
    cx, cy = w // 2, h // 2
    if size == 224:
        half = min(cx, cy)
        box = (cx - half, cy - half, cx + half, cy + half)
    else:
        halfw, halfh = ((2 * cx) // 16) * 8, ((2 * cy) // 16) * 8
        if w == h and not square_ok:
            halfh = 3 * halfw // 4  # official gives 3*halfw/4 (float); identical for multiples of 8
        box = (cx - halfw, cy - halfh, cx + halfw, cy + halfh)
    if box[2] - box[0] < MIN_SIDE or box[3] - box[1] < MIN_SIDE:
        raise InputError(f"image of {w1}x{h1} px is too small for size {size} (crop {box})")
    return img.crop(box)


def _to_rgb(img: PIL.Image.Image, path) -> PIL.Image.Image:
    """Any bit depth / channel layout -> 8-bit RGB. Grayscale, palette and CMYK convert as PIL does; the
    alpha channel of RGBA / LA is dropped (the network sees the colour as stored); 16-bit grayscale ("I;16*",
    or "I" as PIL opens a 16-bit PNG) is scaled by 255/65535, where PIL's own convert would clip every
    value above 255 to white. Float images are refused."""
    if img.mode.startswith("I;16") or img.mode == "I":
        a = np.asarray(img, dtype=np.float64)
        if a.min() < 0 or a.max() > 65535:
            raise InputError(f"image {path}: {img.mode} values {a.min():.0f}..{a.max():.0f} are not 16-bit")
        gray = np.round(a * (255.0 / 65535.0)).astype(np.uint8)
        return PIL.Image.fromarray(gray, "L").convert("RGB")
    if img.mode == "F":
        raise InputError(f"image {path}: floating-point images are not supported; save it as 8/16-bit PNG or JPEG")
    return img.convert("RGB")


def _open_image(path: pathlib.Path) -> PIL.Image.Image:
    try:
        img = PIL.Image.open(path)
        img = PIL.ImageOps.exif_transpose(img)
        return _to_rgb(img, path)
    except (OSError, SyntaxError, ValueError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"cannot read image {path}: {e}") from None


def _read_video(path: pathlib.Path, fps: float, num_frames: int) -> tuple[list[PIL.Image.Image], list[str]]:
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"cannot open video {path} (unreadable or corrupt)")
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    video_fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    interval = max(1, round(video_fps / fps)) if fps > 0 and video_fps > 0 else 1
    frames, names = [], []
    for k in range(0, max(total, 0), interval):
        if len(frames) >= num_frames:
            break
        cap.set(cv2.CAP_PROP_POS_FRAMES, k)
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(PIL.Image.fromarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
        names.append(f"{path}_frame_{k}")
    cap.release()
    if not frames:
        raise InputError(f"no frame could be decoded from video {path}")
    return frames, names


def load_frames(source: str | os.PathLike | list, size: int = 512, fps: float = 0.0, num_frames: int = 200,
                square_ok: bool = False) -> Frames:
    """Load a folder of images, a video file, or a list of image paths; resize and crop.

    A single frame is duplicated (as the official loader does) so that a pair can be formed.
    All frames must come out with one shape (the batched optimiser needs it).
    """
    if isinstance(source, (list, tuple)):
        paths = [pathlib.Path(p) for p in source]
        pil, names = [_open_image(p) for p in paths], [str(p) for p in paths]
    else:
        src = pathlib.Path(source)
        if not src.exists():
            raise InputError(f"input path does not exist: {src}")
        if src.is_dir():
            files = sorted((p for p in src.iterdir() if p.suffix.lower() in IMAGE_EXTS), key=lambda p: p.name)
            if not files:
                raise InputError(f"folder {src} contains no images ({', '.join(IMAGE_EXTS)})")
            files = files[:num_frames]
            pil, names = [_open_image(p) for p in files], [str(p) for p in files]
        elif src.suffix.lower() in VIDEO_EXTS:
            pil, names = _read_video(src, fps, num_frames)
        elif src.suffix.lower() in IMAGE_EXTS:
            pil, names = [_open_image(src)], [str(src)]
        else:
            raise InputError(f"unsupported input {src}: expected a folder, an image or a video ({VIDEO_EXTS})")
    sizes = [im.size for im in pil]
    cropped = [np.asarray(crop_image(im, size, square_ok)) for im in pil]
    shapes = {c.shape for c in cropped}
    if len(shapes) > 1:
        detail = ", ".join(f"{n}: {c.shape[1]}x{c.shape[0]}" for n, c in list(zip(names, cropped))[:4])
        raise InputError(f"frames have different sizes after resizing ({detail} ...); use frames of one size")
    if len(cropped) == 1:
        cropped, names, sizes = cropped * 2, names * 2, sizes * 2
    return Frames(images=np.stack(cropped), names=names, original_sizes=sizes)
