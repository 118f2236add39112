#!/usr/bin/env python3
"""Second-order global alignment (IRLS-LM, `monst3r_jax.align.lm`) on the bench scenes vs the official runs.

For each scene: the saved-pairs file (``shared/bench/tools/export_pairs.py --flow``, cached), the official
MST init from ``official/full.npz`` with pair poses re-fitted by Procrustes and the official self masks
(both via ``benchmarks/align.py``: ``export``, ``init_params``), then the `LMSolver` with the demo settings.
Prints the final objective (H5's objective, flow on) next to the official final loss, ATE / RPE
(`eval.pose.pose_metrics`) and AbsRel (`eval.depth.depth_metrics`, median scale 's' and lad2 's&s',
max_depth 70) next to the official final state, wall time and peak RSS of this process.

Usage: python benchmarks/align_lm.py [--scenes room_orbit,...] [--iters 20] [--cache DIR]
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import sys
import time

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from align import BENCH, export, init_params  # noqa: E402

from monst3r_jax.align.config import AlignConfig  # noqa: E402
from monst3r_jax.align.lm import LMConfig, LMSolver  # noqa: E402
from monst3r_jax.align.objective import make_align_data, objective  # noqa: E402
from monst3r_jax.align.pairs_io import load_pairs  # noqa: E402
from monst3r_jax.align.params import cam_to_world, depths, focal_values  # noqa: E402
from monst3r_jax.align.solution import Problem  # noqa: E402
from monst3r_jax.eval.depth import depth_metrics  # noqa: E402
from monst3r_jax.eval.pose import pose_metrics  # noqa: E402


def _metrics(c2w, depth, gt):
    pm = pose_metrics(np.asarray(c2w, np.float64), gt["c2w"])
    g = gt["depth"].astype(np.float32)
    d = np.asarray(depth, np.float32)
    s = depth_metrics(d, g, align="median", max_depth=70, post_clip_max=70)["abs_rel"]
    ss = depth_metrics(d, g, align="lad2", max_depth=70, post_clip_max=70)["abs_rel"]
    return dict(ate=pm["ate"], rpe_t=pm["rpe_trans"], rpe_r=pm["rpe_rot"], absrel_s=s, absrel_ss=ss)


def run_scene(scene: str, args) -> dict:
    cfg = AlignConfig()
    t0 = time.perf_counter()
    pairs = load_pairs(export(scene, pathlib.Path(args.cache)))
    off = np.load(BENCH / "scenes" / scene / "official" / "full.npz")
    gt = np.load(BENCH / "scenes" / scene / "gt.npz")
    data = make_align_data(pairs, cfg, dynamic_masks=off["final_dynamic_mask"])
    p0 = init_params(pairs, off, cfg)
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    per_it = []

    def cb(it, p, row):  # metrics per iteration (off the clock only roughly: they are cheap)
        if args.per_iter:
            m = _metrics(cam_to_world(p), depths(p), gt)
            per_it.append(m)
            print(f"  it {it}: obj {row['objective']:.5f} ate {m['ate']:.4f} absrel_s {m['absrel_s']:.5f} "
                  f"absrel_ss {m['absrel_ss']:.5f} t {row['time']:.1f}s", flush=True)

    lmc = LMConfig(max_iters=args.iters, lam0=args.lam0, **({"rtol": args.rtol} if args.rtol is not None else {}))
    sol = LMSolver(lmc, verbose=args.verbose).solve(p0, Problem(data, cfg), callback=cb)
    p, info = sol.params, sol.history
    jax.block_until_ready(p)
    wall = time.perf_counter() - t0
    final = float(jax.jit(objective, static_argnums=(2, 3))(p, data, cfg, cfg.flow_start_iter)[0])
    it_t = np.diff(info.time)
    ours = _metrics(cam_to_world(p), depths(p), gt)
    official = _metrics(off["final_c2w"], off["final_depth_f16"], gt)
    return dict(scene=scene, E=pairs.n_edges, iters=len(info.objective), accepted=int(info.accepted.sum()),
                obj0=info.init_objective, obj=final, obj_off=float(off["curve_total"][-1]),
                focal=float(focal_values(p)[0]), focal_off=float(np.mean(off["final_focals"])),
                wall_s=wall, s_per_iter=float(np.median(it_t)) if len(it_t) else float("nan"),
                first_iter_s=float(info.time[0]), load_s=t_load,
                peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                **{k: v for k, v in ours.items()}, **{k + "_off": v for k, v in official.items()})


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="room_orbit,street_walk,room_handheld")
    ap.add_argument("--iters", type=int, default=20, help="LM iterations (max)")
    ap.add_argument("--cache", default="/tmp/monst3r_align_bench", help="where exported pairs files go")
    ap.add_argument("--lam0", type=float, default=LMConfig.lam0, help="initial Marquardt damping")
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--per-iter", action="store_true", help="print ATE / AbsRel after every iteration")
    ap.add_argument("--rtol", type=float, default=None, help="LM stopping tolerance (default: LMConfig.rtol)")
    args = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; LM max {args.iters} iterations")
    cols = ("scene", "E", "iters", "accepted", "obj0", "obj", "obj_off", "ate", "ate_off", "rpe_t", "rpe_t_off",
            "rpe_r", "rpe_r_off", "absrel_s", "absrel_s_off", "absrel_ss", "absrel_ss_off", "focal", "focal_off",
            "wall_s", "first_iter_s", "s_per_iter", "peak_rss_mb")
    print(" | ".join(cols))
    for scene in args.scenes.split(","):
        r = run_scene(scene, args)
        print(" | ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols), flush=True)


if __name__ == "__main__":
    main()
