"""User / ground-truth dynamic masks from a folder (the official ``--use_gt_mask``): one file per frame.

Files: ``.png`` (any non-zero pixel = dynamic) or ``.npy`` (2-D, non-zero = dynamic), taken in name order; their
count must equal the frames. A mask already at the working resolution (H, W) is used as is; one at a frame's
original size goes through the frames' own resize + centre crop (``images.crop_image``) with nearest
sampling; any other size is resized (nearest) straight to (H, W).
"""

from __future__ import annotations

import pathlib

import numpy as np
import PIL.Image

from monst3r_jax.images import crop_image

MASK_EXTS = (".png", ".npy")
OFFICIAL_ZERO_FRACTION = 0.8  # the official loader empties a frame's mask when this much of it is dynamic


def _read_one(path: pathlib.Path, flag: str) -> np.ndarray:
    """(h, w) bool."""
    try:
        if path.suffix.lower() == ".npy":
            arr = np.load(path, allow_pickle=False)
        else:
            with PIL.Image.open(path) as im:
                arr = np.asarray(im)
    except Exception as e:  # noqa: BLE001 - any unreadable file is one line naming it
        raise ValueError(f"{flag}: cannot read {path}: {e}") from None
    if arr.ndim == 3 and arr.shape[-1] in (3, 4) and path.suffix.lower() == ".png":  # RGB(A): any channel set
        arr = arr.any(-1)
    if arr.ndim != 2:
        raise ValueError(f"{flag}: {path} must be a 2-D mask, got shape {arr.shape}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError(f"{flag}: {path} contains non-finite values")
    return arr != 0


def _to_working(m: np.ndarray, hw: tuple[int, int], original, size: int | None) -> np.ndarray:
    h, w = hw
    if m.shape == (h, w):
        return m
    im = PIL.Image.fromarray(m.astype(np.uint8) * 255)
    if original is not None and size is not None and (m.shape[1], m.shape[0]) == tuple(original):
        im = crop_image(im, size, square_ok=False, resample=PIL.Image.NEAREST)
        if im.size == (w, h):
            return np.asarray(im) > 127
    return np.asarray(im.resize((w, h), PIL.Image.NEAREST)) > 127


def mask_files(folder, n_frames: int, flag: str = "--masks", take_first: bool = False) -> list[pathlib.Path]:
    """The folder's .png / .npy files in name order, one per frame (``take_first``: more files are allowed and
    the first ``n_frames`` are used, as for an evaluation on the first frames of a sequence)."""
    d = pathlib.Path(folder)
    if not d.is_dir():
        raise ValueError(f"{flag} {folder}: no such folder")
    files = sorted((p for p in d.iterdir() if p.suffix.lower() in MASK_EXTS), key=lambda p: p.name)
    if len(files) != n_frames and not (take_first and len(files) > n_frames):
        raise ValueError(f"{flag} {folder}: {len(files)} mask files ({', '.join(MASK_EXTS)}) for {n_frames} frames")
    return files[:n_frames]


def zero_mostly_dynamic(masks: np.ndarray, fraction: float = OFFICIAL_ZERO_FRACTION) -> np.ndarray:
    """(N, H, W) bool masks with every frame whose dynamic fraction is >= ``fraction`` emptied: the official
    ``--use_gt_mask`` loading rule (PIPELINE §2), which evaluations follow to reproduce its numbers."""
    masks = np.asarray(masks, bool)
    mostly = masks.reshape(len(masks), -1).mean(axis=1) >= fraction
    return np.where(mostly[:, None, None], False, masks)


def read_mask_files(files, hw: tuple[int, int], original_sizes=None, size: int | None = None,
                    flag: str = "--masks", official: bool = False) -> np.ndarray:
    """(N, H, W) bool dynamic masks (True = dynamic) of ``files`` (one per frame) at the working resolution
    ``hw``; ``original_sizes`` / ``size``: as `read_mask_folder`; ``official``: `zero_mostly_dynamic` after
    reading."""
    files = [pathlib.Path(p) for p in files]
    out = np.empty((len(files), *hw), bool)
    for i, p in enumerate(files):
        orig = original_sizes[i] if original_sizes is not None else None
        out[i] = _to_working(_read_one(p, flag), hw, orig, size)
    if official:
        out = zero_mostly_dynamic(out)
    if out.all():  # the flow term would average over no pixel
        where = files[0].parent if files else "(no files)"
        raise ValueError(f"{flag} {where}: every pixel of every mask is dynamic (nothing static is left)")
    return out


def read_mask_folder(folder, n_frames: int, hw: tuple[int, int], original_sizes=None, size: int | None = None,
                     flag: str = "--masks", take_first: bool = False, official: bool = False) -> np.ndarray:
    """(N, H, W) bool dynamic masks (True = dynamic) at the working resolution ``hw``.

    ``original_sizes``: the frames' (width, height) before resizing, with ``size`` (512 / 224) the frames'
    resize rule; a mask of that size is cropped exactly as its frame was. Raises ValueError (one line, naming
    ``flag``) on a missing folder, a wrong count (``take_first``: see `mask_files`) or an unreadable file.
    ``official``: frames >= 80 % dynamic are emptied (`zero_mostly_dynamic`).
    """
    files = mask_files(folder, n_frames, flag, take_first)
    return read_mask_files(files, hw, original_sizes, size, flag, official)
