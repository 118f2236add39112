"""Batched pairwise inference: the network on a list of image pairs (dust3r.inference semantics).

Fixed-size batches (the last one padded), one jit compile per image shape, batch size and
true_shape combination, results gathered on the host. With several local devices the batch
axis is sharded over a 'data' mesh axis (params replicated).

Default (``encode_once=True``): the encoder runs once per distinct frame and the decoder + heads
run per pair on gathered encoder tokens; in a video graph (each frame in many pairs) this
removes most of the encoder work. ``encode_once=False`` is the per-pair joint forward: when every
pair's reverse is also in the list (what ``make_pairs(symmetrize=True)`` gives) the pairs are
regrouped as [(i,j), (j,i), ...] and the symmetrized shortcut encodes each image of a batch once
(half the encoder cost). Results are returned in the caller's pair order either way.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from monst3r_jax.jit import data_parallel_jit, mesh_shardings


@functools.lru_cache(maxsize=32)
def _compiled(model: Any, bs: int, h: int, w: int, symmetrized: bool, ndev: int,
              ts1: tuple[int, int] | None = None, ts2: tuple[int, int] | None = None):
    # true_shape is a closure constant (every row the same): the model then knows the
    # orientation on the host and runs each head once (no per-row select)
    s1 = np.tile(np.array([ts1 or (h, w)], np.int32), (bs, 1))
    s2 = np.tile(np.array([ts2 or (h, w)], np.int32), (bs, 1))

    def fwd(params, img1, img2):
        pred1, pred2 = model.apply({"params": params}, img1, img2, s1, s2, symmetrized=symmetrized)
        return pred1["pts3d"], pred1["conf"], pred2["pts3d_in_other_view"], pred2["conf"]

    return data_parallel_jit(fwd, ndev, 2)


@functools.lru_cache(maxsize=32)
def _compiled_encode(model: Any, bs: int, h: int, w: int, ts: tuple[int, int], ndev: int):
    s = np.tile(np.array([ts], np.int32), (bs, 1))

    def enc(params, img):
        return model.apply({"params": params}, img, s, method="encode")

    return data_parallel_jit(enc, ndev, 1)


@functools.lru_cache(maxsize=32)
def _compiled_decode(model: Any, bs: int, h: int, w: int, ts1: tuple[int, int], ts2: tuple[int, int], ndev: int):
    s1 = np.tile(np.array([ts1], np.int32), (bs, 1))
    s2 = np.tile(np.array([ts2], np.int32), (bs, 1))

    def dec(params, f1, q1, f2, q2):
        pred1, pred2 = model.apply({"params": params}, f1, q1, f2, q2, s1, s2, (h, w), method="decode")
        return pred1["pts3d"], pred1["conf"], pred2["pts3d_in_other_view"], pred2["conf"]

    return data_parallel_jit(dec, ndev, 4)


def _symmetric_order(pairs: np.ndarray) -> np.ndarray | None:
    """Order [(i,j), (j,i), ...] of pair indices when every pair's reverse is present (and i != j)."""
    index = {}
    for e, (i, j) in enumerate(map(tuple, pairs)):
        index.setdefault((i, j), []).append(e)
    order, used = [], np.zeros(len(pairs), bool)
    for e, (i, j) in enumerate(map(tuple, pairs)):
        if used[e]:
            continue
        rev = [r for r in index.get((j, i), []) if not used[r] and r != e]
        if i == j or not rev:
            return None
        used[e] = used[rev[0]] = True
        order += [e, rev[0]]
    return np.asarray(order, np.int64)


def _batch_size(batch_size: int, n: int, unit: int) -> int:
    """Fixed batch: a multiple of `unit` (device count, x2 when symmetrized), at most what `n` rows need."""
    return max(unit, math.ceil(min(batch_size, n) / unit) * unit)


def _batches(seq: np.ndarray, bs: int):
    """Fixed-size index batches of `seq`; the last padded by repeating its leading entries
    (whole symmetric pairs when seq is in [(i,j), (j,i), ...] order and bs is even). Yields (idx, n_real)."""
    for s in range(0, len(seq), bs):
        idx = seq[s:s + bs]
        n_real = len(idx)
        if n_real < bs:
            idx = np.concatenate([idx, np.resize(idx, bs - n_real)])
        yield idx, n_real


def _true_shapes(true_shape, n: int, h: int, w: int, model: Any) -> np.ndarray:
    """(N, 2) int32 per-frame true shape; each row (H, W) or, for portraits stored transposed, (W, H)."""
    if true_shape is None:
        return np.tile(np.array([[h, w]], np.int32), (n, 1))
    ts = np.asarray(true_shape)
    if ts.shape != (n, 2) or not np.issubdtype(ts.dtype, np.integer):
        raise ValueError(f"true_shape: expected an (N={n}, 2) int array, got shape {ts.shape} ({ts.dtype})")
    ok = ((ts == (h, w)) | (ts == (w, h))).all(1)
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        raise ValueError(f"true_shape[{k}] = {ts[k].tolist()}: must be the image tensor's (H, W) = ({h}, {w}) "
                         f"or its transpose ({w}, {h})")
    cfg = getattr(model, "config", None)
    if cfg is not None and not cfg.landscape_only and (ts != (h, w)).any():
        # the heads would then return portrait-layout maps: not stackable with the landscape ones
        raise ValueError(f"true_shape: portrait rows ({w}, {h}) need a landscape_only=True model "
                         f"(this one has landscape_only=False)")
    return ts.astype(np.int32)


_NAMES = ("pts1", "conf1", "pts2", "conf2")
_F16_MAX = np.finfo(np.float16).max


def _outputs(e: int, h: int, w: int, pts_dtype, sink) -> dict[str, np.ndarray] | None:
    """Preallocated (E, H, W, 3) points / (E, H, W) float32 confidences each batch is written into
    (None with a sink)."""
    pts_dtype = np.dtype(pts_dtype)
    if pts_dtype not in (np.float16, np.float32):
        raise ValueError(f"pts_dtype: expected float16 or float32, got {pts_dtype}")
    if sink is not None:
        return None
    return {name: np.empty((e, h, w, 3), pts_dtype) if name.startswith("pts") else np.empty((e, h, w), np.float32)
            for name in _NAMES}


def pairwise_inference(model: Any, params: Any, images: np.ndarray, pairs: np.ndarray, batch_size: int = 16,
                       progress: bool = True, symmetrize: bool | None = None, encode_once: bool = True,
                       true_shape: np.ndarray | None = None, pts_dtype=np.float32,
                       sink: Callable[[np.ndarray, dict[str, np.ndarray]], None] | None = None
                       ) -> dict[str, np.ndarray] | None:
    """Run `model` on every pair.

    images: (N, H, W, 3) float32 in [-1, 1]; pairs: (E, 2) int (view1 index, view2 index).
    true_shape: optional (N, 2) int per-frame (height, width); default every frame (H, W). Rows
    (W, H) mark portrait frames stored transposed (ManyAR models with landscape_only=True).
    Returns numpy {'pts1': (E, H, W, 3), 'conf1': (E, H, W), 'pts2': (E, H, W, 3), 'conf2': (E, H, W)};
    pts2 is view2's points in view1's camera.
    pts_dtype: the returned points' dtype; np.float16 takes the host memory from 32 to 20 bytes per pixel
    and pair (rounded once, clipped to float16's range). Confidences stay float32: rounding them moved
    room_orbit's LM ATE by 0.7 %, rounding the points left it unchanged (benchmarks/pairs_float16.py).
    sink: when given, nothing is gathered: each batch's real rows go to ``sink(rows, outputs)`` (rows:
    (B,) int64 indices into `pairs`, each once over the call; outputs: the four keys above, (B, ...)
    float32) and the call returns None. Host memory is then one batch, whatever the number of pairs
    (``monst3r_jax.align.pairs_writer.PairsWriter.write`` streams them to a saved-pairs file).

    encode_once=True (default): the encoder runs once per distinct frame (fixed-size batches of
    `batch_size` frames per true_shape group), its tokens are kept on the device, and the
    decoder + heads run over the pairs in fixed-size batches of gathered token rows, one compile
    per (true_shape1, true_shape2) combination. Memory for the kept tokens: N x T x enc_dim x 4
    bytes (T = (H/16)(W/16)); ViT-L at 512x288: 576 x 1024 x 4 = 2.4 MB per frame, 150 MB for
    65 frames. In a swinstride-5 video graph a frame is in ~20 directed pairs, so the encoder
    (most of the FLOPs) runs ~10x less often than on the symmetrized per-pair path.
    encode_once=False: the per-pair joint forward; `symmetrize=None` then uses the symmetrized
    shortcut (each image of a [(i,j), (j,i)] pair encoded once) when every pair's reverse is
    present. Both paths give the same outputs up to float32 reassociation; `symmetrize=True`
    raises on either path when a reverse is missing.
    """
    images = np.asarray(images, np.float32)
    pairs = np.asarray(pairs)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images: expected (N, H, W, 3), got {images.shape}")
    if pairs.ndim != 2 or pairs.shape[1] != 2 or len(pairs) == 0:
        raise ValueError(f"pairs: expected a non-empty (E, 2) int array, got shape {pairs.shape}")
    if not np.issubdtype(pairs.dtype, np.integer) or pairs.min() < 0 or pairs.max() >= len(images):
        raise ValueError(f"pairs: indices must be integers in [0, {len(images)}), got range "
                         f"[{pairs.min()}, {pairs.max()}] ({pairs.dtype})")
    n, h, w, _ = images.shape
    ts_all = _true_shapes(true_shape, n, h, w, model)
    ndev = jax.local_device_count()
    order = _symmetric_order(pairs) if symmetrize in (None, True) else None
    if symmetrize and order is None:
        raise ValueError("symmetrize=True needs every pair's reverse (j, i) in `pairs`")
    out = _outputs(len(pairs), h, w, pts_dtype, sink)
    # pairs grouped by (true_shape1, true_shape2): every batch then has concrete, uniform shapes
    keys = [(tuple(ts_all[i]), tuple(ts_all[j])) for i, j in pairs]
    groups: dict[tuple, list[int]] = {}
    for e, k in enumerate(keys):
        groups.setdefault(k, []).append(e)
    repl_sh = mesh_shardings(ndev)[1] if ndev > 1 else None
    if repl_sh is not None:
        params = jax.device_put(params, repl_sh)

    def put(x, sh):
        return jax.device_put(x, sh) if sh is not None else jnp.asarray(x)

    def store(idx, n_real, res):
        vals = {name: np.asarray(r)[:n_real] for name, r in zip(_NAMES, res, strict=True)}
        if sink is not None:
            sink(idx[:n_real], vals)
            return
        for name, v in vals.items():
            out[name][idx[:n_real]] = np.clip(v, -_F16_MAX, _F16_MAX) if out[name].dtype == np.float16 else v

    if not encode_once:
        jobs = []
        for (k1, k2), es in groups.items():
            es = np.asarray(es, np.int64)
            sub = _symmetric_order(pairs[es]) if order is not None and k1 == k2 else None
            sym = sub is not None
            seq = es[sub] if sym else es
            bs = _batch_size(batch_size, len(seq), ndev * (2 if sym else 1))
            jobs += [(k1, k2, sym, bs, idx, m) for idx, m in _batches(seq, bs)]
        for k1, k2, sym, bs, idx, m in tqdm(jobs, disable=not progress, desc="pairwise inference", unit="batch"):
            fn, data_sh, _ = _compiled(model, bs, h, w, sym, ndev, k1, k2)
            store(idx, m, fn(params, put(images[pairs[idx, 0]], data_sh), put(images[pairs[idx, 1]], data_sh)))
        return out

    # ---- encode once per frame ----
    used = np.unique(pairs)
    frame_groups: dict[tuple, list[int]] = {}
    for f in used:
        frame_groups.setdefault(tuple(ts_all[f]), []).append(int(f))
    enc_jobs = []
    for k, fr in frame_groups.items():
        bs = _batch_size(batch_size, len(fr), ndev)
        enc_jobs += [(k, bs, idx, m) for idx, m in _batches(np.asarray(fr, np.int64), bs)]
    dec_jobs = []
    for (k1, k2), es in groups.items():
        bs = _batch_size(batch_size, len(es), ndev)
        dec_jobs += [(k1, k2, bs, idx, m) for idx, m in _batches(np.asarray(es, np.int64), bs)]
    bar = tqdm(total=len(enc_jobs) + len(dec_jobs), disable=not progress, desc="pairwise inference (encode once)",
               unit="batch")
    enc_parts, enc_rows = [], []
    for k, bs, idx, m in enc_jobs:
        fn, data_sh, _ = _compiled_encode(model, bs, h, w, k, ndev)
        f, q = fn(params, put(images[idx], data_sh))
        enc_parts.append((f[:m], q[:m]))
        enc_rows.append(idx[:m])
        bar.update()
    # tokens of every used frame, (N_used, T, enc_dim) float32 + (N_used, T, 2) int32, kept on device
    # (several devices: gathered onto the first, re-sharded per decoder batch)
    dev0 = jax.local_devices()[0] if ndev > 1 else None
    feats = jnp.concatenate([jax.device_put(f, dev0) for f, _ in enc_parts])
    poss = jnp.concatenate([jax.device_put(q, dev0) for _, q in enc_parts])
    row_of = np.full(n, -1, np.int64)
    row_of[np.concatenate(enc_rows)] = np.arange(len(feats))
    del enc_parts  # the per-batch slices: keep one copy of the tokens
    for k1, k2, bs, idx, m in dec_jobs:
        fn, data_sh, _ = _compiled_decode(model, bs, h, w, k1, k2, ndev)
        r1, r2 = (jnp.asarray(row_of[pairs[idx, c]]) for c in (0, 1))
        args = [put(jnp.take(a, r, axis=0), data_sh) for r in (r1,) for a in (feats, poss)]
        args += [put(jnp.take(a, r, axis=0), data_sh) for r in (r2,) for a in (feats, poss)]
        store(idx, m, fn(params, *args))
        bar.update()
    bar.close()
    return out
