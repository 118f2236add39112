"""Flow backend interface.

A backend maps a clip and a list of directed edges to both flow directions::

    flow_ij, flow_ji = backend(images, edges)
    # images (N, H, W, 3) uint8 RGB; edges (E, 2) int (i, j)
    # flow_ij[e] = flow from frame i_e to frame j_e, (E, 2, H, W) float32 (or float16), channel 0 = dx (along W)
    # flow_ji[e] = flow from frame j_e to frame i_e

Plugging in a learned flow model
--------------------------------
Anything callable with that signature works (the optimiser only sees the two arrays). To wrap a network
that predicts one pair at a time, e.g. RAFT / SEA-RAFT in JAX or torch, use :class:`CallableFlow`::

    def raft_pair(img1, img2):            # (H, W, 3) uint8 each -> (H, W, 2) float32 (dx, dy)
        x1 = torch.from_numpy(img1).permute(2, 0, 1)[None].float()   # the official code feeds 0..255
        x2 = torch.from_numpy(img2).permute(2, 0, 1)[None].float()
        with torch.no_grad():
            flow = model(x1, x2, iters=20, test_mode=True)[1]         # full-resolution output
        return flow[0].permute(1, 2, 0).numpy()

    backend = CallableFlow(raft_pair)     # or CallableFlow(batched_fn, batched=True) for (B,H,W,3) batches

Official details worth keeping for a RAFT port: replicate-pad to a multiple of 8 and crop back, 12 pairs per
chunk, 20 iterations; the output is (dx, dy). A JAX model jitted once per (H, W) can be passed the same way.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["FlowBackend", "CallableFlow", "check_flow_inputs", "round_float16"]


@runtime_checkable
class FlowBackend(Protocol):
    def __call__(self, images: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """images (N, H, W, 3) uint8, edges (E, 2) -> (flow_ij, flow_ji), each (E, 2, H, W) float32 or float16."""
        ...


def check_flow_inputs(images, edges) -> tuple[np.ndarray, np.ndarray]:
    """Validate and convert; raises ValueError naming the bad shape / dtype / index."""
    images = np.asarray(images)
    edges = np.asarray(edges)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"flow: images must be (N, H, W, 3) RGB, got shape {images.shape}")
    if images.dtype != np.uint8:
        raise ValueError(f"flow: images must be uint8 (0..255), got dtype {images.dtype}")
    if edges.ndim != 2 or edges.shape[1] != 2 or not np.issubdtype(edges.dtype, np.integer):
        raise ValueError(f"flow: edges must be an (E, 2) integer array, got {edges.shape} {edges.dtype}")
    if edges.size and (edges.min() < 0 or edges.max() >= images.shape[0]):
        raise ValueError(f"flow: edge indices must lie in [0, {images.shape[0]}), got {edges.min()}..{edges.max()}")
    return images, edges.astype(np.int64)


def round_float16(flow: np.ndarray) -> np.ndarray:
    """Round to the nearest float16 and back to float32 (how the bench stores flows exactly)."""
    return np.asarray(flow).astype(np.float16).astype(np.float32)


class CallableFlow:
    """Adapter: a per-pair (or batched) flow function -> :class:`FlowBackend`.

    fn(img1, img2) -> (H, W, 2) or (2, H, W); with ``batched=True`` fn(imgs1 (B,H,W,3), imgs2) -> (B, ...)
    called on chunks of ``chunk`` pairs. Both directions of every edge are evaluated.
    """

    def __init__(self, fn: Callable, batched: bool = False, chunk: int = 12, channels_last: bool = True):
        self.fn, self.batched, self.chunk, self.channels_last = fn, batched, chunk, channels_last

    def _to_chw(self, f, H: int, W: int) -> np.ndarray:
        f = np.asarray(f, np.float32)
        if self.channels_last:
            f = np.moveaxis(f, -1, -3)
        if f.shape[-3:] != (2, H, W):
            raise ValueError(f"flow function returned shape {f.shape}, expected (..., 2, {H}, {W}) after layout")
        return f

    def __call__(self, images, edges):
        images, edges = check_flow_inputs(images, edges)
        H, W = images.shape[1:3]
        src = np.concatenate([edges[:, 0], edges[:, 1]])
        dst = np.concatenate([edges[:, 1], edges[:, 0]])
        out = np.empty((len(src), 2, H, W), np.float32)
        if self.batched:
            for s in range(0, len(src), self.chunk):
                sl = slice(s, s + self.chunk)
                out[sl] = self._to_chw(self.fn(images[src[sl]], images[dst[sl]]), H, W)
        else:
            for k, (a, b) in enumerate(zip(src, dst, strict=True)):
                out[k] = self._to_chw(self.fn(images[a], images[b]), H, W)
        E = len(edges)
        return out[:E], out[E:]
