"""`reconstruct` on a real clip with the full-size architecture: wall time and peak RSS per stage.

Issue 5's benchmark: the 65-frame lady-running clip at 512 (288x512 after the official crop), the
full-size MonST3R network (ViT-L encoder, base decoder, DPT heads; random weights: the values do not
change the network's cost), the default pipeline (swinstride-5-noncyclic, symmetrised; DIS flow; self
masks; MST init; LM; mask update + re-solve; clean-up) and the output folder. The stages run in the
order `monst3r_jax.reconstruct` runs them; a sampler thread records the process RSS every 0.1 s so each
stage gets its own peak.

Random weights give meaningless geometry, so the alignment stages' times are indicative of the data sizes
(frames, pairs, pixels) but not of how many LM iterations real predictions take; the iteration count is
printed. Runs unchanged on a GPU (the network stage then uses it).

    python benchmarks/reconstruct_video.py [--frames 65] [--size 512] [--config ViTLarge_BaseDecoder_512_dpt]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import threading
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
DEFAULT_VIDEO = HERE.parent.parent / "shared" / "data" / "lady-running.mp4"


class RssSampler:
    """Samples the resident set size of this process (MB) in a daemon thread."""

    def __init__(self, period: float = 0.1):
        self.samples: list[tuple[float, float]] = []
        self._period = period
        self._stop = threading.Event()
        self._page_mb = os.sysconf("SC_PAGE_SIZE") / 2**20
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _rss(self) -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self._page_mb

    def _run(self):
        while not self._stop.is_set():
            self.samples.append((time.perf_counter(), self._rss()))
            time.sleep(self._period)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def peak(self, t0: float, t1: float) -> float:
        vals = [r for t, r in self.samples if t0 <= t <= t1]
        return max(vals) if vals else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--video", default=str(DEFAULT_VIDEO))
    ap.add_argument("--frames", type=int, default=65)
    ap.add_argument("--size", type=int, default=512, choices=(224, 512))
    ap.add_argument("--config", default="ViTLarge_BaseDecoder_512_dpt")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--solver", default="lm", choices=("lm", "adam"))
    ap.add_argument("--output", default=None, help="output folder (default: a temporary one, removed)")
    args = ap.parse_args(argv)
    if not pathlib.Path(args.video).is_file():
        ap.error(f"video not found: {args.video}")

    import jax
    import jax.numpy as jnp

    sys.path.insert(0, str(HERE))
    from forward import random_params

    from monst3r_jax.align.api import global_align
    from monst3r_jax.align.config import AlignConfig
    from monst3r_jax.align.graph import make_pairs
    from monst3r_jax.config import model_config
    from monst3r_jax.images import load_frames
    from monst3r_jax.model.croco import AsymmetricCroCo3DStereo
    from monst3r_jax.outputs import write_output_folder
    from monst3r_jax.pipeline import PipelineConfig, Reconstruction, _graph, predict_pairs

    stages: list[tuple[str, float, float]] = []  # (name, start, end)
    with RssSampler() as rss:
        t_start = time.perf_counter()
        cfg = model_config(args.config)
        model = AsymmetricCroCo3DStereo(cfg)
        p = 2 * cfg.patch_size
        params = random_params(model, jnp.zeros((1, p, p, 3)), np.array([[p, p]], np.int32))
        jax.block_until_ready(params)
        stages.append(("model (random init)", t_start, time.perf_counter()))

        t = time.perf_counter()
        frames = load_frames(args.video, size=args.size, num_frames=args.frames)
        n = len(frames.images)
        pcfg = PipelineConfig(size=args.size, num_frames=args.frames, solver=args.solver, batch_size=args.batch_size)
        edges = make_pairs(n, _graph(pcfg, n), symmetrize=True)
        stages.append(("load video", t, time.perf_counter()))

        t = time.perf_counter()
        pairs = predict_pairs(frames, model, params, edges, args.batch_size, progress=True)
        stages.append(("network (encode once + decode + heads)", t, time.perf_counter()))
        del params
        jax.clear_caches()

        t_al = time.perf_counter()
        res = global_align(pairs, AlignConfig(), solver=args.solver, progress=True)
        t = t_al
        for name, dt in res.timings.items():  # the alignment's own stages, in the order it ran them
            stages.append((f"align: {name}", t, t + dt))
            t += dt
        stages.append(("align: total", t_al, time.perf_counter()))

        t = time.perf_counter()
        rec = Reconstruction(images=pairs.images, c2w=res.c2w, intrinsics=res.intrinsics, depths=res.depths,
                             conf=res.conf, init_conf=res.init_conf, dynamic_masks=res.dynamic_masks,
                             pts3d=res.pts3d, meta={})
        with tempfile.TemporaryDirectory() as tmp:
            write_output_folder(args.output or pathlib.Path(tmp) / "out", rec, overwrite=True)
        stages.append(("write output folder", t, time.perf_counter()))
        t_end = time.perf_counter()

    h, w = frames.images.shape[1:3]
    # history = the last solve's (the re-solve with the updated masks when it ran)
    h = res.history.solutions[-1].history if res.history.solutions else None
    iters = len(getattr(h, "objective", getattr(h, "total", []))) if h is not None else 0
    print(f"\n{n} frames {w}x{h}, {len(edges)} directed pairs, model {args.config}, solver {args.solver} "
          f"({iters} iterations in the last solve), jax {jax.__version__} on {jax.devices()[0].platform}, "
          f"load average at end {os.getloadavg()[0]:.1f}")
    print("| stage | wall (s) | peak RSS in stage (MB) |\n|---|---|---|")
    for name, t0, t1 in stages:
        print(f"| {name} | {t1 - t0:.1f} | {rss.peak(t0, t1):.0f} |")
    print(f"| **whole run** | **{t_end - t_start:.1f}** | **{rss.peak(t_start, t_end):.0f}** |")
    net = [s for s in stages if s[0].startswith("network")][0]
    print(f"network: {(net[2] - net[1]) / len(edges):.2f} s per directed pair")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
