"""End to end: frames -> pairs -> network -> (flow, masks, global alignment) -> `Reconstruction`.

``reconstruct(frames_or_path, model, params, config)`` is the Python API behind
``monst3r-jax reconstruct``. Modes:

* ``optimize`` (default): the demo's swinstride-5-noncyclic graph, symmetrised; DIS flow (or SEA-RAFT / RAFT v1
  with ``flow`` and ``flow_weights``, as the official); self
  dynamic masks; MST init; global alignment (``solver`` 'lm' by default, 'adam' for the paper's loop).
  Two frames use the PairViewer instead, as the official demo does.
* ``feedforward``: pairs to the middle frame (oneref_mid), no optimisation. Unlike the official
  real-time mode, per-frame focal (Weiszfeld) and pose (batched PnP-RANSAC) are estimated so that
  the output folder has the same layout as the optimised mode.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings

import numpy as np

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.graph import make_pairs
from monst3r_jax.align.pairs_io import PairsData
from monst3r_jax.align.pairs_writer import PairsWriter
from monst3r_jax.flow.choice import check_flow_choice, describe_flow, make_flow_backend
from monst3r_jax.health import NetworkOutputCheck
from monst3r_jax.images import Frames, InputError, load_frames
from monst3r_jax.reconstruction import Reconstruction
from monst3r_jax.utils import peak_rss_mb


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    size: int = 512  # 512 or 224 (official resize/crop)
    fps: float = 0.0  # video subsampling (0: every frame)
    num_frames: int = 200
    mode: str = "optimize"  # 'optimize' | 'feedforward'
    scene_graph: str = "swinstride-5-noncyclic"
    batch_size: int = 16
    solver: str | None = None  # 'lm' | 'adam' (None: lm, or adam when parity)
    parity: bool = False
    align: AlignConfig = AlignConfig()
    lm_iters: int | None = None
    progress: bool = True
    flow: str = "dis"  # 'dis' | 'sea-raft' | 'raft' (monst3r_jax.flow.choice)
    flow_weights: str | None = None  # checkpoint of the learned flow ('sea-raft' / 'raft')

    def __post_init__(self):
        if self.mode not in ("optimize", "feedforward"):
            raise ValueError(f"mode must be 'optimize' or 'feedforward', got {self.mode!r}")
        check_flow_choice(self.flow, self.flow_weights)


def _graph(cfg: PipelineConfig, n: int) -> str:
    """Cap the window as the official eval does (W <= ceil((N-1)/2)) so short clips keep a valid graph."""
    name = cfg.scene_graph
    parts = name.split("-")
    if len(parts) >= 2 and parts[1].isdigit():
        w = min(int(parts[1]), max(1, math.ceil((n - 1) / 2)))
        parts[1] = str(w)
        name = "-".join(parts)
    return name


def _as_frames(frames_or_path, cfg: PipelineConfig) -> Frames:
    if isinstance(frames_or_path, Frames):
        return frames_or_path
    if isinstance(frames_or_path, np.ndarray):
        arr = frames_or_path
        if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
            raise InputError(f"frames array must be (N, H, W, 3) uint8, got {arr.shape} {arr.dtype}")
        if arr.shape[1] % 16 or arr.shape[2] % 16:
            raise InputError(f"frame size {arr.shape[2]}x{arr.shape[1]} is not a multiple of 16")
        if len(arr) < 2:
            raise InputError("need at least 2 frames")
        return Frames(images=arr, names=[f"frame_{i}" for i in range(len(arr))],
                      original_sizes=[(arr.shape[2], arr.shape[1])] * len(arr))
    return load_frames(frames_or_path, size=cfg.size, fps=cfg.fps, num_frames=cfg.num_frames)


def predict_pairs(frames: Frames, model, params, edges: np.ndarray, batch_size: int = 16,
                  progress: bool = True) -> PairsData:
    """Network on every edge -> `PairsData` (the saved-pairs layout); `health.NonFiniteOutputError` (one line
    naming the pairs) when any pair's outputs hold NaN / Inf."""
    from monst3r_jax.inference import pairwise_inference

    out = pairwise_inference(model, params, frames.normalized(), edges, batch_size=batch_size, progress=progress)
    check = NetworkOutputCheck(edges)
    check.check(np.arange(len(edges)), out)
    check.raise_if_any()
    return PairsData(edges=np.asarray(edges, np.int32), pts1=out["pts1"], conf1=out["conf1"], pts2=out["pts2"],
                     conf2=out["conf2"], images=frames.images)


def predict_pairs_to_file(path, frames: Frames, model, params, edges: np.ndarray, batch_size: int = 16,
                          progress: bool = True, meta: str = "") -> None:
    """Network on every edge, streamed into the saved-pairs file ``path`` (`PairsWriter`): the host holds
    one batch of outputs, not the clip's; ``load_pairs(path)`` equals `predict_pairs`' result. Non-finite
    outputs: `health.NonFiniteOutputError` after the stage, and no file."""
    from monst3r_jax.inference import pairwise_inference

    check = NetworkOutputCheck(edges)

    def sink(rows, out):  # the finite rows are written; the others are named after the whole stage
        ok = check.check(rows, out)
        writer.write(rows[ok], **{k: v[ok] for k, v in out.items()})

    with PairsWriter(path, edges, frames.images, meta=meta) as writer:
        pairwise_inference(model, params, frames.normalized(), edges, batch_size=batch_size, progress=progress,
                           sink=sink)
        check.raise_if_any()  # inside the block: the writer then removes its partial file


def _pair_viewer_reconstruction(pairs: PairsData) -> Reconstruction:
    from monst3r_jax.align.mst import image_confidence
    from monst3r_jax.geometry.pair_viewer import pair_viewer

    e01 = [int(np.flatnonzero((pairs.edges == (a, b)).all(1))[0]) for a, b in ((0, 1), (1, 0))]
    pv = pair_viewer(*(a[e01] for a in (pairs.pts1, pairs.conf1, pairs.pts2, pairs.conf2)))
    conf = image_confidence(pairs)
    n, (h, w) = 2, pairs.hw
    return Reconstruction(images=pairs.images, c2w=np.asarray(pv.c2w, np.float64),
                          intrinsics=np.asarray(pv.K, np.float64), depths=np.asarray(pv.depth, np.float32),
                          conf=conf, init_conf=conf.copy(), dynamic_masks=np.zeros((n, h, w), bool))


def _feedforward_reconstruction(pairs: PairsData, ref: int) -> Reconstruction:
    """oneref pairs (ref, j): frame j's points in the ref camera -> per-frame focal + PnP pose + depth."""
    import jax
    import jax.numpy as jnp

    from monst3r_jax.geometry.focal import estimate_focal_knowing_depth
    from monst3r_jax.geometry.pnp import jitted_fast_pnp

    n, (h, w) = pairs.n_frames, pairs.hw
    order = np.argsort(pairs.edges[:, 1])
    pts = pairs.pts2[order]  # (N, H, W, 3): frame j in the ref camera
    conf = pairs.conf2[order]
    pp = jnp.tile(jnp.array([[w / 2, h / 2]], jnp.float32), (n, 1))
    # focal of frame j from its own view-1 prediction is unavailable (only (ref, j) pairs): use the ref's
    ref_pts = pairs.pts1[order][ref]
    f_ref = float(estimate_focal_knowing_depth(jnp.asarray(ref_pts[None]), pp[:1])[0])
    keys = jax.random.split(jax.random.key(0), n)
    pnp = jitted_fast_pnp(batched=True)
    _, c2w, ok = pnp(jnp.asarray(pts), jnp.asarray(conf > 3.0), keys, jnp.float32(f_ref))
    c2w = np.asarray(c2w, np.float64)
    c2w[ref] = np.eye(4)
    w2c = np.linalg.inv(c2w)
    cam = np.einsum("nij,nhwj->nhwi", w2c[:, :3, :3], pts) + w2c[:, None, None, :3, 3]
    k = np.tile(np.array([[f_ref, 0, w / 2], [0, f_ref, h / 2], [0, 0, 1.0]]), (n, 1, 1))
    return Reconstruction(images=pairs.images, c2w=c2w, intrinsics=k, depths=cam[..., 2].astype(np.float32),
                          conf=conf, init_conf=conf.copy(), dynamic_masks=np.zeros((n, h, w), bool),
                          pts3d=pts.astype(np.float32), meta={"pnp success": f"{int(np.sum(ok))}/{n}"})


def output_masks(res, parity: bool) -> np.ndarray:
    """The masks the output folder gets: in parity mode the SAM2-only masks when SAM2 ran (the official
    ``save_dynamic_masks`` writes ``sam2_dynamic_masks``), otherwise the alignment's dynamic masks."""
    sam2 = getattr(res, "sam2_masks", None)
    return sam2 if parity and sam2 is not None else res.dynamic_masks


def _flow_meta(pairs: PairsData, cfg: PipelineConfig) -> str:

    if pairs.n_frames == 2 or cfg.align.flow_loss_weight <= 0:
        return "none (no flow term)"
    if pairs.flow_ij is not None:
        return "from the pairs"
    return describe_flow(cfg.flow, cfg.flow_weights)


def reconstruct_from_pairs(pairs: PairsData, cfg: PipelineConfig = PipelineConfig(),
                           mask_refiner=None, flow_backend=None, dynamic_masks=None, known_focal=None,
                           known_c2w=None) -> Reconstruction:
    """``mask_refiner``: see ``align.api.global_align`` (SAM2 refinement of the self masks; None: off).
    ``dynamic_masks``: (N, H, W) bool user / ground-truth masks replacing the computed ones; ``known_focal``
    (pixels at the pairs' size) / ``known_c2w`` (N, 4, 4): known values held fixed (``global_align``).
    ``flow_backend``: a loaded backend for ``cfg.flow`` (default: built here from ``cfg.flow`` /
    ``cfg.flow_weights``; None = DIS)."""
    from monst3r_jax.align.api import global_align

    if pairs.n_frames == 2:
        if dynamic_masks is not None or known_focal is not None or known_c2w is not None:
            warnings.warn("two frames: the pair's own reconstruction is used; the given masks / focal / poses "
                          "are not applied", RuntimeWarning, stacklevel=2)
        return _pair_viewer_reconstruction(pairs)
    flow = _flow_meta(pairs, cfg)
    if flow_backend is None and pairs.flow_ij is None and cfg.align.flow_loss_weight > 0:
        flow_backend = make_flow_backend(cfg.flow, cfg.flow_weights, progress=cfg.progress)
    res = global_align(pairs, cfg.align, solver=cfg.solver, parity=cfg.parity, lm_iters=cfg.lm_iters,
                       progress=cfg.progress, mask_refiner=mask_refiner, flow_backend=flow_backend,
                       dynamic_masks=dynamic_masks, known_focal=known_focal, known_c2w=known_c2w)
    return res.to_reconstruction(pairs.images, {"flow": flow}, dynamic_masks=output_masks(res, cfg.parity))


def reconstruct(frames_or_path, model, params, config: PipelineConfig = PipelineConfig(),
                save_pairs=None, mask_refiner=None, dynamic_masks=None, known_focal=None,
                known_c2w=None) -> Reconstruction:
    """Video file / image folder / (N,H,W,3) uint8 frames -> `Reconstruction` (see module docstring).
    ``mask_refiner``: SAM2 refinement of the dynamic masks (``monst3r_jax.sam2.refiner``; None: off).
    ``dynamic_masks``: (N, H, W) bool masks at the working resolution replacing the computed ones
    (``io.mask_files.read_mask_folder`` reads a folder of them); ``known_focal`` (pixels at the working size)
    and ``known_c2w`` (N, 4, 4): known intrinsics / poses held fixed (``align.api.global_align``)."""
    times: dict[str, float] = {}
    t = time.perf_counter()
    frames = _as_frames(frames_or_path, config)
    times["load"] = time.perf_counter() - t
    n = len(frames.images)
    flow_backend = None
    if config.mode == "feedforward":
        edges = make_pairs(n, "oneref_mid", symmetrize=False)
    else:
        edges = make_pairs(n, _graph(config, n), symmetrize=True)
        if n > 2 and config.align.flow_loss_weight > 0 and config.flow != "dis":

            # loaded before the network stage: a wrong flow checkpoint fails in seconds, not after it
            t = time.perf_counter()
            flow_backend = make_flow_backend(config.flow, config.flow_weights, progress=config.progress)
            times["flow model"] = time.perf_counter() - t
    t = time.perf_counter()
    if save_pairs is None:
        pairs = predict_pairs(frames, model, params, edges, config.batch_size, config.progress)
    else:  # streamed: the network stage holds one batch; the file then loads bit-identical pairs
        from monst3r_jax.align.pairs_io import load_pairs

        predict_pairs_to_file(save_pairs, frames, model, params, edges, config.batch_size, config.progress)
        pairs = load_pairs(save_pairs)
    times["network"] = time.perf_counter() - t
    t = time.perf_counter()
    if config.mode == "feedforward":
        rec = _feedforward_reconstruction(pairs, ref=n // 2)
    else:
        rec = reconstruct_from_pairs(pairs, config, mask_refiner, flow_backend=flow_backend,
                                     dynamic_masks=dynamic_masks, known_focal=known_focal, known_c2w=known_c2w)
    times["geometry"] = time.perf_counter() - t
    rec.meta = {"frames": n, "pairs": len(edges), "mode": config.mode,
                **{f"time {k} (s)": f"{v:.2f}" for k, v in times.items()}, **rec.meta,
                "peak RSS (MB)": f"{peak_rss_mb():.0f}"}
    return rec


def single_frame_depth(frames, model, params, batch_size: int = 16, progress: bool = False) -> np.ndarray:
    """Per-image depth with the official single-frame protocol (``depth_eval.eval_mono_depth``, NYU-v2).

    frames: `Frames` or (N, H, W, 3) uint8, already resized as the eval loads them (512, ``--no_crop``).
    Returns (N, H, W) float32: the z of the network's view-1 points of each image paired with itself.

    The official code duplicates the image, symmetrises the 2-image pair list and averages pred1's z over
    the pairs (copy, image) and (image, copy). Both pairs feed the same pixels to both views, so both give
    the same pred1 and the mean equals the single pair (i, i); no global alignment follows.
    """
    from monst3r_jax.inference import pairwise_inference

    if isinstance(frames, Frames):
        images = frames.normalized()
    else:
        arr = np.asarray(frames)
        if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
            raise InputError(f"frames array must be (N, H, W, 3) uint8, got {arr.shape} {arr.dtype}")
        h, w = arr.shape[1:3]
        images = Frames(images=arr, names=[f"frame_{i}" for i in range(len(arr))],
                        original_sizes=[(w, h)] * len(arr)).normalized()
    n = len(images)
    if n == 0:
        raise InputError("single_frame_depth: no frames")
    pairs = np.stack([np.arange(n), np.arange(n)], 1)
    out = pairwise_inference(model, params, images, pairs, batch_size=batch_size, progress=progress)
    check = NetworkOutputCheck(pairs)
    check.check(np.arange(n), out)
    check.raise_if_any()
    return np.ascontiguousarray(out["pts1"][..., 2], np.float32)
