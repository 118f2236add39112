"""Where the video predictor keeps each frame's image features between the prompt sweep and the tracking
sweep.

All prompted frames' memories must exist before either pass tracks a frame (the conditioning bank is read
whole by every tracked frame), so every frame is encoded before the first one is tracked; the features of a
frame (hiera-l: pix_feat 4 MB + high-res maps 12 MB) wait until the frame is tracked. Policies:

* ``"memory"``: held as device arrays (peak grows ~16 MB a frame at hiera-l);
* ``"disk"``: written to one file in a ``tempfile.TemporaryDirectory`` (removed on close, also after an
  exception) with plain positioned writes and read back one frame at a time, so they never sit in this
  process's resident set (a memory map's touched pages would count in its RSS); the image encoder is not rerun;
* ``"auto"``: ``"disk"`` when the clip's features exceed ``SPILL_BYTES``, else ``"memory"``.

The sine position encoding ``pos`` depends only on the grid size (every frame gets the same array), so one
copy is kept for all frames.
"""

from __future__ import annotations

import os
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["POLICIES", "SPILL_BYTES", "FeatureStore"]

POLICIES = ("auto", "memory", "disk")
# 256 MB = 16 hiera-l frames: spilling costs ~16 MB of file I/O a frame against ~80 s of encoder on CPU
# (python benchmarks/sam2.py encoder), so any clip of the demo's lengths (24, 65) goes to disk.
SPILL_BYTES = 256 * 2**20


class FeatureStore:
    """``put(t, feats)`` once per frame, ``get(t)`` once per frame (which releases it); use as a context
    manager. feats = {"pix_feat" (1, h, w, C), "pos" (h, w, C), "high_res" (s0, s1)} as ``frame_features``
    returns them."""

    def __init__(self, num_frames: int, policy: str = "auto", directory: str | os.PathLike | None = None):
        if policy not in POLICIES:
            raise ValueError(f"feature_store must be one of {POLICIES}, got {policy!r}")
        self.n, self.policy, self.directory = num_frames, policy, directory
        self.pos, self._held, self._tmp, self._file = None, {}, None, None
        self._layout = None  # [(shape, dtype, offset)] of pix_feat, s0, s1 inside one frame's record

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._held.clear()
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    @property
    def spilled(self) -> bool:
        return self._file is not None

    def put(self, t: int, feats: dict) -> None:
        leaves = [feats["pix_feat"], *feats["high_res"]]
        if self.pos is None:
            self.pos = feats["pos"]
            self._open(leaves)
        if self._file is None:
            self._held[t] = leaves
            return
        for leaf, (_, _, off) in zip(leaves, self._layout, strict=True):
            self._file.seek(t * self._record + off)
            self._file.write(np.ascontiguousarray(jax.device_get(leaf)).tobytes())

    def get(self, t: int) -> dict:
        if self._file is None:
            pix, s0, s1 = self._held.pop(t)
        else:
            self._file.flush()
            out = []
            for shape, dtype, off in self._layout:
                buf = np.empty(shape, dtype)
                self._file.seek(t * self._record + off)
                if self._file.readinto(memoryview(buf).cast("B")) != buf.nbytes:
                    raise OSError(f"feature store: short read of frame {t} from {self._file.name}")
                out.append(jnp.asarray(buf))
            pix, s0, s1 = out
        return {"pix_feat": pix, "pos": self.pos, "high_res": (s0, s1)}

    def _open(self, leaves) -> None:
        self._layout, off = [], 0
        for leaf in leaves:
            dtype = np.dtype(leaf.dtype)
            self._layout.append((tuple(leaf.shape), dtype, off))
            off += int(np.prod(leaf.shape)) * dtype.itemsize
        self._record = off
        if self.policy == "memory" or (self.policy == "auto" and self.n * off <= SPILL_BYTES):
            return
        self._tmp = tempfile.TemporaryDirectory(prefix="sam2-features-", dir=self.directory)
        self._file = open(os.path.join(self._tmp.name, "features.bin"), "w+b")  # noqa: SIM115 (closed in close())
