"""SAM2's video predictor as MonST3R drives it, as pure functions over frames.

One object, mask prompts only, forward propagation from frame 0, fp32. For one pass with prompted frames P:

* every prompted frame is a conditioning frame (`prompt_frame`): its output is the prompt itself as +-10
  logits (no memory attention), its object pointer comes from one SAM-decoder pass on the un-fused image
  feature with the downsampled mask as prompt, and its memory is encoded from the binarised round trip of
  those logits (low-res -> image size, > 0);
* every other frame t is tracked (`track_step`) against the memory bank: all conditioning frames (temporal
  row num_maskmem-1), the tracked frames among t-1 ... t-6 (row d-1), and the object pointers of the
  conditioning frames t' <= t and of the tracked frames among t-1 ... t-15, split into mem_dim tokens and not
  rotated by RoPE. No object (score <= 0): logits -1024 and the pointer `no_obj_ptr`.

The bank is carried state (`CondBank` + a `Ring` of the last tracked memories and pointers); which slots a
frame may attend to is a `FramePlan` of small arrays, so one compiled step serves every frame of both passes.
SAM2's small-hole filling (`fill_hole_area=8`) needs the CUDA extension `sam2._C`; without it (CPU, and the
fixtures) SAM2 leaves the masks unchanged, and so does this port: no hole filling.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.sam2.feature_store import FeatureStore
from monst3r_jax.sam2.image_encoder import IMAGENET_MEAN, IMAGENET_STD
from monst3r_jax.sam2.resize import resize_bicubic, resize_bilinear

__all__ = ["CondBank", "FramePlan", "Ring", "bank_sizes", "frame_features", "frame_plan", "new_ring",
           "preprocess_frame", "prompt_frame", "run_passes", "stack_cond", "track_step", "two_pass_outputs"]


class CondBank(NamedTuple):
    """Conditioning frames of one pass (padded to a fixed K): mem (K, hw, Cm), ptr (K, C), frame (K,) int32,
    valid (K,) bool."""

    mem: jnp.ndarray
    ptr: jnp.ndarray
    frame: jnp.ndarray
    valid: jnp.ndarray


class Ring(NamedTuple):
    """Tracked frames' memories at slot t mod R (R = num_maskmem - 1): mem (R, hw, Cm); pointers at slot
    t mod Q (Q = min(N, max_obj_ptrs) - 1): ptr (Q, C)."""

    mem: jnp.ndarray
    ptr: jnp.ndarray


class FramePlan(NamedTuple):
    """What tracked frame t attends to. mem_slot/mem_row/mem_valid (S,): ring slots, their temporal rows and
    validity; cond_ptr_valid/cond_ptr_pos (K,) and ring_ptr_valid/ring_ptr_pos (Q,): pointer validity and
    normalised signed distances; t: the frame index (int32 scalar)."""

    t: jnp.ndarray
    mem_slot: jnp.ndarray
    mem_row: jnp.ndarray
    mem_valid: jnp.ndarray
    cond_ptr_valid: jnp.ndarray
    cond_ptr_pos: jnp.ndarray
    ring_ptr_valid: jnp.ndarray
    ring_ptr_pos: jnp.ndarray


def preprocess_frame(image, image_size: int):
    """(H, W, 3) float in [0, 1] -> (1, S, S, 3): torch bicubic (no clamp) to S x S, ImageNet-normalised."""
    x = resize_bicubic(jnp.asarray(image, jnp.float32)[None], (image_size, image_size))
    return (x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)


@functools.partial(jax.jit, static_argnums=0)
def frame_features(model, variables, image):
    """One frame (H, W, 3) in [0, 1] -> {"pix_feat" (1, h, w, C), "pos" (h, w, C), "high_res" (s0, s1)}."""
    x = preprocess_frame(image, model.cfg.image_size)
    return model.apply(variables, x, method="forward_image")


@functools.partial(jax.jit, static_argnums=0)
def prompt_frame(model, variables, feats, mask):
    """A conditioning frame from its (H, W) bool mask prompt -> dict low (S/4, S/4), video (H, W) logits,
    ptr (C,), score (1,), mem (hw, Cm), mem_pos (hw, Cm). The prompt is resized to S x S (bilinear +
    antialias) and re-binarised >= 0.5, as add_new_mask does."""
    s = model.cfg.image_size
    m = resize_bilinear(jnp.asarray(mask, jnp.float32)[None], (s, s), antialias=True)
    m = (m >= 0.5).astype(jnp.float32)
    low, ptr, score = model.apply(variables, feats["pix_feat"], feats["high_res"], m, method="cond_frame")
    mem, pos = model.apply(variables, feats["pix_feat"], low, score, True, method="encode_memory")
    video = resize_bilinear(low, mask.shape, axes=(1, 2))
    cm = mem.shape[-1]
    return {"low": low[0], "video": video[0], "ptr": ptr[0], "score": score[0], "mem": mem.reshape(-1, cm),
            "mem_pos": pos.reshape(-1, cm)}


def bank_sizes(cfg, num_frames: int, passes) -> tuple[int, int, int, int]:
    """(K, S, R, Q): conditioning slots, tracked-memory slots attended per frame, ring sizes, for the
    prompted-frame patterns `passes` (sequences of N bools) so that one compiled step serves all."""
    if num_frames < 2:
        raise ValueError(f"SAM2 propagation needs at least 2 frames, got {num_frames}")
    r = cfg.num_maskmem - 1
    q = min(num_frames, cfg.max_obj_ptrs_in_encoder) - 1
    k = max(1, max(int(np.sum(p)) for p in passes))
    s = 1
    for p in passes:
        for t in range(num_frames):
            if not p[t]:
                s = max(s, sum(1 for d in range(1, r + 1) if t - d >= 0 and not p[t - d]))
    return k, s, r, q


def stack_cond(outs: list[dict], frames: list[int], k: int) -> CondBank:
    """The prompt_frame outputs of one pass -> a CondBank padded to k slots."""
    if not outs:
        raise ValueError("SAM2 propagation: a pass has no prompted frame")
    pad = k - len(outs)
    mem = jnp.stack([o["mem"] for o in outs])
    ptr = jnp.stack([o["ptr"] for o in outs])
    return CondBank(jnp.pad(mem, ((0, pad), (0, 0), (0, 0))), jnp.pad(ptr, ((0, pad), (0, 0))),
                    jnp.asarray(list(frames) + [-1] * pad, jnp.int32),
                    jnp.asarray([True] * len(outs) + [False] * pad))


def new_ring(cfg, r: int, q: int, hw: int) -> Ring:
    return Ring(jnp.zeros((r, hw, cfg.mem_dim), jnp.float32), jnp.zeros((q, cfg.hidden_dim), jnp.float32))


def frame_plan(t: int, prompted, cond_frames, sizes) -> FramePlan:
    """The FramePlan of tracked frame t in a pass with prompted flags `prompted` (N,) and conditioning frames
    `cond_frames` (in CondBank slot order); sizes = bank_sizes(...)."""
    k, s, r, q = sizes
    slots, rows = [], []
    for d in range(1, r + 1):
        if t - d >= 0 and not prompted[t - d]:
            slots.append((t - d) % r)
            rows.append(d - 1)
    n = len(slots)
    pad = s - n
    cond = np.zeros(k, bool)
    cpos = np.zeros(k, np.float32)
    for i, f in enumerate(cond_frames):
        cond[i] = f <= t
        cpos[i] = (t - f) / q
    rv = np.zeros(q, bool)
    rpos = np.zeros(q, np.float32)
    for slot in range(q):
        d = (t - slot - 1) % q + 1
        rv[slot] = t - d >= 0 and not prompted[t - d]
        rpos[slot] = d / q
    return FramePlan(np.int32(t), np.asarray(slots + [0] * pad, np.int32), np.asarray(rows + [0] * pad, np.int32),
                     np.asarray([True] * n + [False] * pad), cond, cpos, rv, rpos)


@functools.partial(jax.jit, static_argnums=(0, 1))
def track_step(model, video_hw, variables, feats, mem_pos, cond: CondBank, ring: Ring, plan: FramePlan):
    """Track one frame against the bank. feats: frame_features of frame t; mem_pos (hw, Cm) the memory
    sine encoding. Returns (ring with frame t's memory and pointer written, dict low (S/4, S/4), video
    video_hw logits, ptr (C,), score (1,))."""
    cfg = model.cfg
    c, cm = cfg.hidden_dim, cfg.mem_dim
    tpos = model.apply(variables, method="memory_tpos")  # (num_maskmem, Cm)
    k, hw = cond.mem.shape[0], cond.mem.shape[1]
    s = plan.mem_slot.shape[0]
    spatial = jnp.concatenate([cond.mem, ring.mem[plan.mem_slot]], axis=0)  # (K+S, hw, Cm)
    spatial_pos = jnp.concatenate([jnp.broadcast_to(mem_pos + tpos[-1], (k, hw, cm)),
                                   mem_pos[None] + tpos[plan.mem_row][:, None]], axis=0)
    split = c // cm
    ptrs = jnp.concatenate([cond.ptr, ring.ptr], axis=0)  # (K+Q, C)
    rel = jnp.concatenate([plan.cond_ptr_pos, plan.ring_ptr_pos])
    ptr_pos = jnp.repeat(model.apply(variables, rel, method="ptr_pos"), split, axis=0)
    ptr_valid = jnp.concatenate([plan.cond_ptr_valid & cond.valid, plan.ring_ptr_valid])
    n_ptr = ptrs.shape[0] * split
    memory = jnp.concatenate([spatial.reshape(-1, cm), ptrs.reshape(n_ptr, cm)], axis=0)[None]
    memory_pos = jnp.concatenate([spatial_pos.reshape(-1, cm), ptr_pos], axis=0)[None]
    key_mask = jnp.concatenate([jnp.repeat(cond.valid, hw), jnp.repeat(plan.mem_valid, hw),
                                jnp.repeat(ptr_valid, split)])
    assert memory.shape[1] == (k + s) * hw + n_ptr
    low, ptr, score = model.apply(variables, feats["pix_feat"], feats["pos"], feats["high_res"], memory, memory_pos,
                                  n_ptr, key_mask, method="track_frame")
    mem, _ = model.apply(variables, feats["pix_feat"], low, score, False, method="encode_memory")
    r, q = ring.mem.shape[0], ring.ptr.shape[0]
    ring = Ring(ring.mem.at[plan.t % r].set(mem.reshape(hw, cm)), ring.ptr.at[plan.t % q].set(ptr[0]))
    video = resize_bilinear(low, video_hw, axes=(1, 2))
    return ring, {"low": low[0], "video": video[0], "ptr": ptr[0], "score": score[0]}


def _check(images, masks):
    images = np.asarray(images)
    masks = np.asarray(masks)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"refine_dynamic_masks: images must be (N, H, W, 3), got {images.shape}")
    if masks.shape != images.shape[:3]:
        raise ValueError(f"refine_dynamic_masks: masks {masks.shape} must be (N, H, W) = {images.shape[:3]}")
    if masks.dtype != bool:
        raise ValueError(f"refine_dynamic_masks: masks must be bool, got {masks.dtype}")
    if not np.all(np.isfinite(images)):
        raise ValueError("refine_dynamic_masks: images contain non-finite values")
    if images.shape[0] < 2:
        raise ValueError(f"refine_dynamic_masks: needs at least 2 frames, got {images.shape[0]}")
    return images.astype(np.float32, copy=False), masks


def run_passes(model, variables, images, masks, emit, feature_store: str = "auto", feature_dir=None) -> None:
    """MonST3R's two passes: pass 0 prompted on the odd frames, pass 1 on the even frames, each propagated
    forward from frame 0 (so frame 0 of pass 0 is tracked against the later prompted frames). Each frame is
    encoded once: a sweep in frame order encodes it and builds its conditioning memory for the pass it
    prompts; then, every pass's bank complete, a second sweep tracks it in the other pass, its features
    taken back from a `FeatureStore` (policy `feature_store`, temporary files under `feature_dir`).
    images (N, H, W, 3) float32 in [0, 1], masks (N, H, W) bool. Calls ``emit(p, t, out, tracked)`` with
    the dict of `prompt_frame` (tracked False) or `track_step` (tracked True) of frame t in pass p."""
    images, masks = _check(images, masks)
    variables = jax.tree.map(jnp.asarray, variables)  # on the device once, not per call
    n, hgt, wid = masks.shape
    prompted = [np.arange(n) % 2 == 1, np.arange(n) % 2 == 0]
    sizes = bank_sizes(model.cfg, n, prompted)
    conds, cframes, mem_pos = ([], []), ([], []), None
    with FeatureStore(n, feature_store, feature_dir) as store:
        for t in range(n):
            feats = frame_features(model, variables, images[t])
            p = 0 if t % 2 else 1  # the pass this frame prompts
            o = prompt_frame(model, variables, feats, masks[t])
            store.put(t, feats)
            del feats
            mem_pos = o["mem_pos"]
            conds[p].append({"mem": o["mem"], "ptr": o["ptr"]})
            cframes[p].append(t)
            emit(p, t, o, False)
        banks = [stack_cond(conds[p], cframes[p], sizes[0]) for p in (0, 1)]
        del conds
        rings = [new_ring(model.cfg, sizes[2], sizes[3], mem_pos.shape[0]) for _ in (0, 1)]
        for t in range(n):
            p = t % 2  # pass 0 tracks the even frames
            plan = frame_plan(t, prompted[p], cframes[p], sizes)
            rings[p], o = track_step(model, (hgt, wid), variables, store.get(t), mem_pos, banks[p], rings[p], plan)
            emit(p, t, o, True)


def two_pass_outputs(model, variables, images, masks, keep_all: bool = True, feature_store: str = "auto",
                     feature_dir=None) -> list[dict]:
    """`run_passes` collected: one dict per pass with "prompted" (N,) bool and per-frame "video" (N, H, W)
    logits; with keep_all also "low" (N, S/4, S/4), "ptr" (N, C) and "score" (N, 1) (prompted frames: their
    conditioning outputs). Without keep_all only the frames a pass tracks are filled (the rest of "video" is
    0)."""
    n = np.asarray(masks).shape[0]
    keys = ("video", "low", "ptr", "score") if keep_all else ("video",)
    out = [{"prompted": np.arange(n) % 2 == (1 - p), **{k: [None] * n for k in keys}} for p in (0, 1)]

    def emit(p, t, o, tracked):
        if tracked or keep_all:
            for k in keys:
                out[p][k][t] = np.asarray(o[k])

    run_passes(model, variables, images, masks, emit, feature_store, feature_dir)
    for p in (0, 1):
        for k in keys:
            ref = next(v for v in out[p][k] if v is not None)
            out[p][k] = np.stack([np.zeros_like(ref) if v is None else v for v in out[p][k]])
    return out
