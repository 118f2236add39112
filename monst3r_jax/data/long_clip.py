"""A long procedural clip written straight to a saved-pairs file: frames rendered and pairs simulated in order,
never all in memory.

The scene is the ``room_orbit`` layout (`data.synthetic`) with a camera orbiting the room at a steady rate
(``FRAMES_PER_UNIT`` frames per unit of scene time, the frame-to-frame motion of a 24-frame bench clip, so a
long clip circles the room several times instead of crawling) and movers oscillating in place (their drift
removed, so they stay in the room however long the clip). The pairs are the bench error model
(`simulate.simulate_bench_predictions`, per directed pair from (seed, i, j)) on the graph's edges,
simulated in batches in order of their later frame and written as they come (`write_long_clip`): memory is
one batch of pairs plus the images and masks (3 + 1 bytes a pixel a frame, kept for the file's frame arrays);
the ground truth goes to ``gt.npz`` (poses, intrinsics) and ``gt_depth.npy`` (N, H, W) float32, written
frame by frame and read back per pair through the page cache.

    write_long_clip("clip.npz", "gt/", n_frames=1000, H=64, W=96)
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from monst3r_jax.align.graph import make_pairs
from monst3r_jax.align.pairs_writer import PairsWriter
from monst3r_jax.data import camera_paths as paths
from monst3r_jax.data.synthetic import SceneSpec, render_frame, scene_spec
from monst3r_jax.simulate import bench_decode_view, bench_pair_params

FRAMES_PER_UNIT = 24  # scene time advances 1/24 a frame: a 24-frame bench clip's motion per frame


@dataclasses.dataclass(frozen=True)
class LongClip:
    """What renders frame k: spec, c2w (N, 4, 4), K (3, 3), times (N,)."""
    spec: SceneSpec
    c2w: np.ndarray
    K: np.ndarray
    times: np.ndarray

    @property
    def n_static(self) -> int:
        return len(self.spec.static)

    def frame(self, k: int, H: int, W: int):
        """rgb (H, W, 3) uint8, depth (H, W) float32 (float16 values, as the bench stores it), dynamic (H, W)."""
        rgb, d, pid = render_frame(self.spec.primitives(self.times[k]), self.c2w[k], self.K, H, W, ss=1)
        return rgb, d.astype(np.float16).astype(np.float32), pid >= self.n_static


def long_clip(n_frames: int, H: int, W: int, seed: int = 0, n_movers: int = 2) -> LongClip:
    """The clip's scene and cameras (module docstring); deterministic in its arguments."""
    if n_frames < 2 or H < 8 or W < 8:
        raise ValueError(f"long_clip: bad clip size n_frames={n_frames}, H={H}, W={W}")
    rng = np.random.default_rng(seed)
    spec = scene_spec("room_orbit", rng, n_movers)
    movers = tuple(dataclasses.replace(m, vel=np.zeros(3), amp=np.maximum(m.amp, [0.5, 0.0, 0.5]))
                   for m in spec.movers)
    spec = SceneSpec(static=spec.static, movers=movers)
    f = 0.8 * W
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    times = np.arange(n_frames) / FRAMES_PER_UNIT
    th0, speed = rng.uniform(0, 2 * np.pi), rng.choice([-1, 1]) * 1.1  # radians per unit time
    radius, height = rng.uniform(2.6, 3.0), rng.uniform(-0.4, 0.0)
    c2w = []
    for t in times:
        th = th0 + speed * t
        r = radius + 0.15 * np.sin(0.7 * t)
        eye = np.array([r * np.sin(th), height + 0.1 * np.sin(0.5 * t), r * np.cos(th)])
        c2w.append(paths.look_at(eye, np.array([0.0, 0.6, 0.0])))
    return LongClip(spec=spec, c2w=np.stack(c2w), K=K, times=times)


def _render_all(clip: LongClip, H: int, W: int, gt_depth: Path):
    """Images and masks of every frame (kept: they go into the pairs file), depth written frame by frame."""
    n = len(clip.times)
    rgb, dyn = np.zeros((n, H, W, 3), np.uint8), np.zeros((n, H, W), bool)
    with open(gt_depth, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (n, H, W)})
        for k in range(n):
            rgb[k], d, dyn[k] = clip.frame(k, H, W)
            f.write(d.tobytes())
    return rgb, dyn


def write_long_clip(path, gt_dir, n_frames: int, H: int = 64, W: int = 96, seed: int = 0,
                    scene_graph: str = "swinstride-5-noncyclic", batch: int = 64) -> dict:
    """Write the clip's pairs to ``path`` (`pairs_writer.PairsWriter`, with the true dynamic masks) and its
    ground truth to ``gt_dir`` (module docstring). Returns a small summary (frames, edges, seconds)."""
    t0 = time.perf_counter()
    clip = long_clip(n_frames, H, W, seed)
    gt = Path(gt_dir)
    gt.mkdir(parents=True, exist_ok=True)
    rgb, dyn = _render_all(clip, H, W, gt / "gt_depth.npy")
    depth = np.load(gt / "gt_depth.npy", mmap_mode="r")  # pages read back per pair, left to the page cache
    np.savez(gt / "gt.npz", c2w=clip.c2w, K=clip.K, times=clip.times)
    edges = make_pairs(n_frames, scene_graph)
    meta = json.dumps(dict(source="data.long_clip", seed=seed, scene_graph=scene_graph, n_frames=n_frames))
    f = float(clip.K[0, 0])
    order = np.argsort(edges.max(1), kind="stable")
    with PairsWriter(path, edges, rgb, meta=meta, dynamic_masks=dyn) as wr:
        for a in range(0, len(order), batch):
            rows = order[a:a + batch]
            out = {k: [] for k in ("pts1", "conf1", "pts2", "conf2")}
            for i, j in edges[rows].tolist():
                p = bench_pair_params(seed, i, j, np.asarray(depth[i], np.float64), clip.c2w[i], clip.c2w[j])
                for v, fr in ((0, i), (1, j)):
                    pts, conf = bench_decode_view(np.asarray(depth[fr]), dyn[fr], f, p, v)
                    out[f"pts{v + 1}"].append(pts)
                    out[f"conf{v + 1}"].append(conf)
            wr.write(rows, **{k: np.stack(v) for k, v in out.items()})
    return dict(n_frames=n_frames, n_edges=len(edges), hw=(H, W), seconds=time.perf_counter() - t0,
                bytes=os.path.getsize(path))
