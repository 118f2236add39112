"""Incremental saved-pairs writer: the network's outputs go to disk batch by batch, never all in memory.

``PairsWriter(path, edges, images)`` takes the pairs in any order and any batch size
(``writer.write(rows, pts1=..., conf1=..., pts2=..., conf2=...)``, rows = indices into ``edges``) and on
``close()`` produces exactly the file ``pairs_io.save_pairs`` would write for the same data (same keys,
dtypes and layout; ``load_pairs`` reads it). Each key's rows land, by offset, in a scratch ``.npy`` beside
the destination (plain file writes, so the page cache and not the process holds them); ``close`` streams
the scratch files into the npz in 16 MB chunks and renames it into place. Any failure, or leaving a
``with PairsWriter(...)`` block by an exception, removes the scratch and temporary files: the destination
is either the complete file or untouched. Memory: one batch plus a 16 MB copy buffer.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from monst3r_jax.atomic import atomic_path

_CHUNK = 16 << 20
_PAIR_KEYS = ("pts1", "conf1", "pts2", "conf2")


def _check_edges_images(where: str, edges, images) -> tuple[np.ndarray, np.ndarray]:
    """The edges/images checks of ``PairsData.validate``, without the per-pair arrays."""
    im, e = np.asarray(images), np.asarray(edges)
    if im.ndim != 4 or im.shape[-1] != 3 or im.dtype != np.uint8:
        raise ValueError(f"{where}: 'images' has shape {im.shape} {im.dtype}, expected (?, ?, ?, 3) uint8")
    if e.ndim != 2 or e.shape[1] != 2 or not np.issubdtype(e.dtype, np.integer) or len(e) == 0:
        raise ValueError(f"{where}: 'edges' has shape {e.shape} {e.dtype}, expected a non-empty (?, 2) int array")
    n = len(im)
    if e.min() < 0 or e.max() >= n:
        raise ValueError(f"{where}: 'edges' has frame indices in [{e.min()}, {e.max()}], outside 0..{n - 1}")
    missing = sorted(set(range(n)) - set(e.ravel().tolist()))
    if missing:
        raise ValueError(f"{where}: 'edges' never uses frames {missing[:8]} (the edges must cover 0..{n - 1})")
    return e.astype(np.int32), im


class PairsWriter:
    """Write a saved-pairs file pair by pair (module docstring).

    edges: (E, 2) int; images: (N, H, W, 3) uint8; meta: JSON text stored as in ``save_pairs``;
    dynamic_masks: optional (N, H, W) bool, stored as the file's ``dynamic_masks``.
    ``write`` validates each batch as ``load_pairs`` would (shape, finite, confidences > 0); ``close``
    refuses to finish while any row is unwritten."""

    def __init__(self, path, edges, images, meta: str = "", dynamic_masks=None):
        self.path = Path(os.fspath(path))
        self._where = f"PairsWriter({self.path})"
        self.edges, self.images = _check_edges_images(self._where, edges, images)
        self.meta = str(meta)
        e, (h, w) = len(self.edges), self.images.shape[1:3]
        self.dynamic_masks = None
        if dynamic_masks is not None:
            self.dynamic_masks = np.asarray(dynamic_masks, bool)
            if self.dynamic_masks.shape != (len(self.images), h, w):
                raise ValueError(f"{self._where}: 'dynamic_masks' has shape {self.dynamic_masks.shape}, expected "
                                 f"{(len(self.images), h, w)}")
        self._shapes = {"pts1": (e, h, w, 3), "conf1": (e, h, w), "pts2": (e, h, w, 3), "conf2": (e, h, w)}
        self._written = np.zeros(e, bool)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._dir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.parts.", dir=self.path.parent))
        self._files, self._offsets = {}, {}
        try:
            for k, shape in self._shapes.items():
                f = open(self._dir / f"{k}.npy", "wb")  # noqa: SIM115 - kept open until close()
                self._files[k] = f
                header = {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float32)), "fortran_order": False,
                          "shape": shape}
                np.lib.format.write_array_header_1_0(f, header)
                self._offsets[k] = f.tell()
                f.truncate(self._offsets[k] + int(np.prod(shape)) * 4)
        except BaseException:
            self.abort()
            raise

    @property
    def n_written(self) -> int:
        return int(self._written.sum())

    def write(self, rows, **arrays) -> None:
        """Store pairs ``rows`` ((B,) int indices into ``edges``): pts1/pts2 (B, H, W, 3), conf1/conf2 (B, H, W)."""
        if self._dir is None:
            raise ValueError(f"{self._where}: write after close/abort")
        rows = np.asarray(rows, np.int64).reshape(-1)
        if sorted(arrays) != sorted(_PAIR_KEYS):
            raise ValueError(f"{self._where}: write needs exactly {list(_PAIR_KEYS)}, got {sorted(arrays)}")
        if len(rows) == 0:
            return
        e = len(self.edges)
        if rows.min() < 0 or rows.max() >= e or len(np.unique(rows)) != len(rows):
            raise ValueError(f"{self._where}: rows must be distinct indices in [0, {e}), got {rows.tolist()[:8]}")
        batch = {}
        for k in _PAIR_KEYS:
            a = np.ascontiguousarray(arrays[k], np.float32)
            want = (len(rows),) + self._shapes[k][1:]
            if a.shape != want:
                raise ValueError(f"{self._where}: '{k}' batch has shape {a.shape}, expected {want}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{self._where}: '{k}' has non-finite values")
            if k.startswith("conf") and a.min() <= 0:
                raise ValueError(f"{self._where}: '{k}' has values <= 0 (min {a.min()}); raw confidences must be > 0")
            batch[k] = a
        for k, a in batch.items():
            f, row_bytes = self._files[k], a[0].nbytes
            for r, block in zip(rows, a, strict=True):
                f.seek(self._offsets[k] + int(r) * row_bytes)
                f.write(block.data)
        self._written[rows] = True

    def close(self) -> None:
        """Check every row was written, then build the npz (keys in ``save_pairs``' order) and rename it in."""
        if self._dir is None:
            raise ValueError(f"{self._where}: already closed")
        try:
            if not self._written.all():
                miss = np.flatnonzero(~self._written)
                raise ValueError(f"{self._where}: {len(miss)} of {len(self.edges)} pairs never written "
                                 f"(first rows {miss[:8].tolist()})")
            for f in self._files.values():
                f.close()
            with atomic_path(self.path, suffix=".npz") as tmp, \
                    zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
                self._member(z, "edges", self.edges)
                for k in _PAIR_KEYS:
                    with open(self._dir / f"{k}.npy", "rb") as src, z.open(f"{k}.npy", "w", force_zip64=True) as dst:
                        shutil.copyfileobj(src, dst, _CHUNK)
                self._member(z, "images", self.images)
                if self.dynamic_masks is not None:
                    self._member(z, "dynamic_masks", self.dynamic_masks)
                if self.meta:
                    self._member(z, "meta", np.asarray(self.meta))
        finally:
            self.abort()

    @staticmethod
    def _member(z: zipfile.ZipFile, key: str, a: np.ndarray) -> None:
        with z.open(f"{key}.npy", "w", force_zip64=True) as dst:
            np.lib.format.write_array(dst, np.asanyarray(a), allow_pickle=False)

    def abort(self) -> None:
        """Drop everything written so far (the destination is left as it was). Safe to call twice."""
        for f in self._files.values():
            with contextlib.suppress(OSError):
                f.close()
        self._files = {}
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __enter__(self) -> PairsWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
