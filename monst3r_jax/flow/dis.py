"""OpenCV DIS optical flow backend (bench README §4 'Flow': the substitute the official bench run used).

flow_ij[e] = DIS_medium(gray(img_i), gray(img_j)), gray = cv2.cvtColor(rgb, COLOR_RGB2GRAY); output
(2, H, W) float32 with channel 0 = dx. ``float16=True`` (default) rounds to float16 like the bench and returns
float16 arrays (the same values at half the memory; consumers compute in float32).
DIS is deterministic; each worker thread builds its own DIS instance (cv2 objects are not thread-safe).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
from tqdm.auto import tqdm

from monst3r_jax.flow.base import check_flow_inputs
from monst3r_jax.utils import aligned_empty

__all__ = ["DISFlow", "dis_flow_pair"]

_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)


def dis_flow_pair(gray1: np.ndarray, gray2: np.ndarray, preset: str = "medium", dis=None) -> np.ndarray:
    """One DIS flow between grey uint8 frames (H, W) -> (2, H, W) float32 (no rounding)."""
    if dis is None:
        dis = cv2.DISOpticalFlow_create(_PRESETS[preset])
    return np.moveaxis(dis.calc(gray1, gray2, None), -1, 0).astype(np.float32)


class DISFlow:
    """FlowBackend computing DIS flows for both directions of every edge in a thread pool."""

    def __init__(self, preset: str = "medium", float16: bool = True, num_workers: int = 2, progress: bool = True):
        if preset not in _PRESETS:
            raise ValueError(f"DISFlow: preset must be one of {sorted(_PRESETS)}, got {preset!r}")
        self.preset, self.float16, self.num_workers, self.progress = preset, float16, max(1, num_workers), progress
        self._local = threading.local()

    def _dis(self):
        if getattr(self._local, "dis", None) is None:
            self._local.dis = cv2.DISOpticalFlow_create(_PRESETS[self.preset])
        return self._local.dis

    def __call__(self, images, edges):
        images, edges = check_flow_inputs(images, edges)
        N, H, W = images.shape[:3]
        used = np.unique(edges)
        gray = {int(n): _gray(images[n]) for n in used}
        E = len(edges)
        directed = np.concatenate([edges, edges[:, ::-1]])  # (2E, 2): flow_ij rows, then flow_ji rows
        # each directed flow once: with the symmetrised make_pairs layout edge e + E/2 is (j_e, i_e), so the
        # two outputs hold every flow twice and half the DIS calls would repeat
        tasks, slot = np.unique(directed, axis=0, return_inverse=True)
        slot = slot.reshape(-1)
        dtype = np.float16 if self.float16 else np.float32
        uniq = np.empty((len(tasks), 2, H, W), dtype)

        def work(k: int) -> None:
            a, b = tasks[k]
            uniq[k] = dis_flow_pair(gray[int(a)], gray[int(b)], dis=self._dis())  # rounds when float16

        with ThreadPoolExecutor(max_workers=self.num_workers) as ex:
            it = ex.map(work, range(len(tasks)))
            for _ in tqdm(it, total=len(tasks), desc="DIS flow", disable=not self.progress, leave=False):
                pass
        out = aligned_empty((2 * E, 2, H, W), dtype)  # shared with XLA without a copy (utils.aligned_empty)
        np.take(uniq, slot, axis=0, out=out)
        return out[:E], out[E:]
