"""FlowBackend for a learned flow network (SEA-RAFT / RAFT v1 in Flax), PIPELINE §5.5.

``RAFTFlow(model, variables)(images, edges)`` computes both directions of every edge the way the official
``get_flow`` does (``flow_ij = net(img_i * 255, img_j * 255, iters=20)``, full-resolution output, channel 0 = dx):

* each distinct directed pair once (with symmetrised edges, edge e + E/2 is the reverse of e, so half of the
  official calls repeat), in fixed-size batches of ``batch_size`` pairs, the last one padded by repeating its
  leading pairs: one compile per (image size, batch size);
* each batch's frames go to the device as uint8 (4x less traffic than float32) and are cast to float32
  (0..255, exact) inside the jitted program, so the program's shapes are (batch, H, W) only: one compile per
  image size and batch size, whatever the clip length;
* the next batch is dispatched before the previous result is copied out, so the host copy overlaps the compute
  and the Python thread only waits (the GIL is released while XLA runs); at most two batches are alive, so
  memory is bounded by the batch size, not by the clip;
* with several local devices the batch axis is sharded over a 'data' mesh (frames and weights replicated),
  as ``monst3r_jax.inference`` does for the network stage.

The model contract: ``model.apply(variables, image1, image2, iters=iters)`` with ``(B, H, W, 3)`` float32 RGB
in [0, 255] returns ``(B, H, W, 2)`` float32 (channel 0 = dx), any H and W.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from monst3r_jax.flow.base import check_flow_inputs
from monst3r_jax.jit import data_parallel_jit
from monst3r_jax.utils import aligned_empty, release_memory

__all__ = ["RAFTFlow", "directed_tasks"]


def directed_tasks(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """edges (E, 2) -> (tasks (T, 2) distinct directed pairs (src, dst), slot (2E,) task of each output row).

    Output row r < E is flow_ij of edge r, row E + r is flow_ji of edge r (= the pair (j_r, i_r))."""
    directed = np.concatenate([edges, edges[:, ::-1]])
    tasks, slot = np.unique(directed, axis=0, return_inverse=True)
    return tasks.astype(np.int32), slot.reshape(-1)


@functools.lru_cache(maxsize=16)
def _program(model: Any, iters: int, float16: bool, ndev: int):
    """jit of (variables, img1 (B, H, W, 3) uint8, img2) -> (B, 2, H, W) flows."""

    def fwd(variables, img1, img2):
        flow = model.apply(variables, img1.astype(jnp.float32), img2.astype(jnp.float32), iters=iters)
        flow = jnp.moveaxis(flow.astype(jnp.float32), -1, 1)
        return flow.astype(jnp.float16) if float16 else flow

    return data_parallel_jit(fwd, ndev, 2)


@functools.lru_cache(maxsize=16)
def _executable(model: Any, iters: int, float16: bool, ndev: int, bs: int, H: int, W: int, tree: Any, leaves: tuple):
    """The compiled program for ``bs`` pairs of (H, W) frames (``tree`` / ``leaves``: the variables' structure
    and (shape, dtype)s). Compiled ahead of the first batch so that the compiler's freed working memory is
    handed back to the OS before the batches run (`utils.release_memory`): XLA:CPU frees ~150 MB after
    compiling SEA-RAFT, which glibc keeps otherwise, under the run's own peak (`python benchmarks/flow.py`)."""
    fn, data_sh, repl_sh = _program(model, iters, float16, ndev)
    variables = jax.tree.unflatten(tree, [jax.ShapeDtypeStruct(s, d, sharding=repl_sh) for s, d in leaves])
    img = jax.ShapeDtypeStruct((bs, H, W, 3), jnp.uint8, sharding=data_sh)
    exe = fn.lower(variables, img, img).compile()
    release_memory()
    return exe


class RAFTFlow:
    """FlowBackend running a Flax flow network on both directions of every edge (see the module docstring).

    batch_size: pairs per jitted call (rounded up to a multiple of the local device count); the official code
    uses chunks of 12. float16: round the flows to float16 and return float16 arrays (half the memory, like
    ``DISFlow``); the default keeps the network's float32 as the official pipeline does.
    """

    def __init__(self, model: Any, variables: Any, iters: int = 20, batch_size: int = 12, float16: bool = False,
                 progress: bool = True, name: str = "raft"):
        if int(iters) < 1:
            raise ValueError(f"RAFTFlow: iters must be >= 1, got {iters}")
        if int(batch_size) < 1:
            raise ValueError(f"RAFTFlow: batch_size must be >= 1, got {batch_size}")
        self.model, self.variables = model, variables
        self.iters, self.batch_size, self.float16 = int(iters), int(batch_size), bool(float16)
        self.progress, self.name = progress, name

    def __repr__(self) -> str:
        return f"RAFTFlow({self.name}, iters={self.iters}, batch_size={self.batch_size})"

    def __call__(self, images, edges) -> tuple[np.ndarray, np.ndarray]:
        """images (N, H, W, 3) uint8, edges (E, 2) -> (flow_ij, flow_ji), each (E, 2, H, W) float32 (float16)."""
        images, edges = check_flow_inputs(images, edges)
        _, H, W, _ = images.shape
        E = len(edges)
        dtype = np.float16 if self.float16 else np.float32
        out = aligned_empty((2 * E, 2, H, W), dtype)  # shared with XLA without a copy (utils.aligned_empty)
        if E == 0:
            return out[:0], out[:0]
        tasks, slot = directed_tasks(edges)
        ndev = jax.local_device_count()
        bs = max(ndev, math.ceil(min(self.batch_size, len(tasks)) / ndev) * ndev)
        _, data_sh, repl_sh = _program(self.model, self.iters, self.float16, ndev)
        put_repl = (lambda x: jax.device_put(x, repl_sh)) if repl_sh is not None else jnp.asarray
        put_data = (lambda x: jax.device_put(x, data_sh)) if data_sh is not None else jnp.asarray
        variables = put_repl(self.variables) if repl_sh is not None else self.variables
        leaves, tree = jax.tree.flatten(variables)
        fn = _executable(self.model, self.iters, self.float16, ndev, bs, H, W, tree,
                         tuple((tuple(np.shape(a)), np.dtype(a.dtype)) for a in leaves))
        rows_of = np.argsort(slot, kind="stable")  # output rows grouped by task
        bounds = np.searchsorted(slot[rows_of], np.arange(len(tasks) + 1))

        def store(t0: int, n_real: int, res) -> None:
            res = np.asarray(res)  # waits for the device (GIL released meanwhile)
            rows = rows_of[bounds[t0]:bounds[t0 + n_real]]
            out[rows] = res[slot[rows] - t0]

        pending = None
        starts = range(0, len(tasks), bs)
        for t0 in tqdm(starts, desc=f"{self.name} flow", unit="batch", disable=not self.progress, leave=False):
            idx = np.arange(t0, min(t0 + bs, len(tasks)))
            n_real = len(idx)
            idx = np.resize(idx, bs)  # the last batch padded by repeating its leading pairs
            res = fn(variables, put_data(images[tasks[idx, 0]]), put_data(images[tasks[idx, 1]]))
            if pending is not None:
                store(*pending)
            pending = (t0, n_real, res)
        store(*pending)
        return out[:E], out[E:]
