"""Where the window-wise alignment gets its pairs: one window's subset at a time (`PairsSource.window`).

``window(start, end)`` returns the pairs with both frames in [start, end), re-indexed to 0..end-start-1, in the
file's edge order (exactly ``window.sub_pairs``), and their edge ids. Two sources:

* `InMemoryPairs` wraps a loaded `PairsData` (``sub_pairs`` of it);
* `FilePairs` reads a saved-pairs file (`pairs_io`, uncompressed members as ``np.savez`` and
  `pairs_writer.PairsWriter` write them) row by row at the members' byte offsets: only the edge list, the
  member offsets and one window's rows are ever in memory. The rows land in 64-byte aligned buffers, so
  `objective.make_align_data` shares them with XLA instead of copying. ``reads`` counts the rows read per key
  (the tests check that a window reads only its own pairs).
"""

from __future__ import annotations

import collections
import os
import zipfile

import numpy as np

from monst3r_jax.align.pairs_io import PairsData, stored_npy_header
from monst3r_jax.utils import aligned_empty

_EDGE_KEYS = ("pts1", "conf1", "pts2", "conf2", "flow_ij", "flow_ji")
_FRAME_KEYS = ("images", "dynamic_masks")


def window_edges(edges: np.ndarray, start: int, end: int) -> np.ndarray:
    """Ids (E_w,) of the edges with both frames in [start, end), in edge order."""
    ed = np.asarray(edges)
    return np.flatnonzero((ed[:, 0] >= start) & (ed[:, 0] < end) & (ed[:, 1] >= start) & (ed[:, 1] < end))


class PairsSource:
    """The pairs of a clip, read one window at a time. Subclasses set ``edges`` (E, 2) int32, ``hw``,
    ``n_frames``, ``meta`` and implement ``_rows(key, ids)`` and ``_frames(key, start, end)``."""

    edges: np.ndarray
    hw: tuple[int, int]
    n_frames: int
    meta: str = ""
    where: str = "pairs"

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    def has(self, key: str) -> bool:
        raise NotImplementedError

    def window(self, start: int, end: int) -> tuple[PairsData, np.ndarray]:
        """Pairs with both frames in [start, end) (re-indexed) and their edge ids (E_w,)."""
        if not 0 <= start < end <= self.n_frames:
            raise ValueError(f"{self.where}: window [{start}, {end}) outside the {self.n_frames} frames")
        keep = window_edges(self.edges, start, end)
        if keep.size == 0:
            raise ValueError(f"window [{start}, {end}) has no pair with both frames inside it")
        kw = {k: self._rows(k, keep) if self.has(k) else None for k in _EDGE_KEYS}
        kw.update({k: self._frames(k, start, end) if self.has(k) else None for k in _FRAME_KEYS})
        sub = PairsData(edges=(self.edges[keep] - start).astype(np.int32), meta=self.meta, **kw)
        return sub.validate(where=f"{self.where} window [{start}, {end})"), keep

    def _rows(self, key: str, ids: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _frames(self, key: str, start: int, end: int) -> np.ndarray:
        raise NotImplementedError


class InMemoryPairs(PairsSource):
    """A loaded `PairsData` seen through the source interface."""

    def __init__(self, pairs: PairsData):
        self.pairs = pairs
        self.edges, self.hw, self.n_frames, self.meta = pairs.edges, pairs.hw, pairs.n_frames, pairs.meta
        self.where = "PairsData"

    def has(self, key: str) -> bool:
        return getattr(self.pairs, key) is not None

    def _rows(self, key, ids):
        return getattr(self.pairs, key)[ids]

    def _frames(self, key, start, end):
        return getattr(self.pairs, key)[start:end]


class _Member:
    """One stored npy member: byte offset of its data, shape, dtype."""

    def __init__(self, offset: int, shape: tuple, dtype: np.dtype):
        self.offset, self.shape, self.dtype = offset, shape, dtype
        self.row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize


def _members(path: str, raw) -> dict[str, _Member]:
    """The npy members of an uncompressed npz: their data offsets from the local headers and npy headers."""
    out = {}
    with zipfile.ZipFile(path) as z:
        for info in z.infolist():
            key = info.filename.removesuffix(".npy")
            if info.compress_type != zipfile.ZIP_STORED:
                raise ValueError(f"{path}: member {key!r} is compressed; FilePairs reads uncompressed saved-pairs "
                                 "files (np.savez, PairsWriter)")
            start, shape, fortran, dtype = stored_npy_header(raw, info, f"{path}: member {key!r}")
            if fortran or dtype.hasobject:
                raise ValueError(f"{path}: member {key!r} is Fortran-ordered or holds objects")
            m = _Member(raw.tell(), tuple(shape), dtype)
            if m.offset - start + m.row_bytes * (shape[0] if shape else 1) > info.file_size:
                raise ValueError(f"{path}: member {key!r} holds {info.file_size} bytes, its header says {shape} "
                                 f"{dtype}")
            out[key] = m
    return out


class FilePairs(PairsSource):
    """A saved-pairs file read one window at a time (module docstring). ``reads``: rows read per key."""

    def __init__(self, path):
        self.path = os.fspath(path)
        self.where = self.path
        try:
            self._fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            raise FileNotFoundError(f"saved-pairs file not found: {self.path}") from None
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        try:
            with open(self._fd, "rb", buffering=0, closefd=False) as raw:
                self._m = _members(self.path, raw)
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as ex:
            msg = str(ex) if str(ex).startswith(self.path) else f"{self.path}: not a readable saved-pairs file ({ex})"
            raise ValueError(msg) from None
        missing = [k for k in ("edges", "pts1", "conf1", "pts2", "conf2", "images") if k not in self._m]
        if missing:
            raise ValueError(f"{self.path}: missing key(s) {missing} (has {sorted(self._m)})")
        self.reads: collections.Counter = collections.Counter()
        self.edges = self._all("edges").astype(np.int32)
        im = self._m["images"]
        if len(im.shape) != 4 or im.shape[-1] != 3:
            raise ValueError(f"{self.path}: 'images' has shape {im.shape}, expected (?, ?, ?, 3)")
        self.n_frames, self.hw = int(im.shape[0]), (int(im.shape[1]), int(im.shape[2]))
        self.meta = str(self._all("meta")) if "meta" in self._m else ""
        e = self.edges
        if e.ndim != 2 or e.shape[1] != 2 or len(e) == 0 or e.min() < 0 or e.max() >= self.n_frames:
            raise ValueError(f"{self.path}: 'edges' has shape {e.shape} or frame indices outside "
                             f"0..{self.n_frames - 1}")
        for k in _EDGE_KEYS:
            if k in self._m and self._m[k].shape[0] != len(e):
                raise ValueError(f"{self.path}: '{k}' has {self._m[k].shape[0]} rows for {len(e)} edges")

    def has(self, key: str) -> bool:
        return key in self._m

    def _all(self, key: str) -> np.ndarray:
        m = self._m[key]
        n = m.shape[0] if m.shape else 1
        out = np.empty(m.shape, m.dtype)
        self._read_into(out.reshape(-1).view(np.uint8), m.offset, m.row_bytes * n if m.shape else m.dtype.itemsize)
        return out

    def _read_into(self, view: np.ndarray, offset: int, nbytes: int) -> None:
        got = 0
        mv = memoryview(view)
        while got < nbytes:
            k = os.preadv(self._fd, [mv[got:nbytes]], offset + got)
            if not k:
                raise ValueError(f"{self.path}: truncated (read {got} of {nbytes} bytes at offset {offset})")
            got += k

    def _rows(self, key, ids):
        """Rows ``ids`` (sorted) of an edge member, runs of consecutive ids read in one call each."""
        m = self._m[key]
        out = aligned_empty((len(ids),) + m.shape[1:], m.dtype)
        flat = out.reshape(-1).view(np.uint8)
        breaks = np.flatnonzero(np.diff(ids) != 1) + 1
        for a, b in zip(np.r_[0, breaks], np.r_[breaks, len(ids)], strict=True):
            self._read_into(flat[a * m.row_bytes:b * m.row_bytes], m.offset + int(ids[a]) * m.row_bytes,
                            (b - a) * m.row_bytes)
        self.reads[key] += len(ids)
        return out

    def _frames(self, key, start, end):
        m = self._m[key]
        out = aligned_empty((end - start,) + m.shape[1:], m.dtype)
        self._read_into(out.reshape(-1).view(np.uint8), m.offset + start * m.row_bytes, (end - start) * m.row_bytes)
        self.reads[key] += end - start
        return out

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> FilePairs:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        if getattr(self, "_fd", None) is not None:
            self.close()
