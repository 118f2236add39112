#!/usr/bin/env python3
"""Whole-process alignment benchmark on the reference bench scenes, measured the way the official runs were.

For each scene: the saved-pairs file WITHOUT flow (``shared/bench/tools/export_pairs.py``, cached), then one
fresh process ``monst3r-jax align --pairs P --output D --solver S`` under ``/usr/bin/time -v`` (wall clock and
peak RSS of the whole process: imports, DIS flow, self masks, MST init, solve, mask update, clean-up, writing
the folder), then the metrics from the written folder (`outputs.read_output_folder`) against ``gt.npz``:
ATE / RPE (`eval.pose.pose_metrics`), AbsRel with median scale ('s') and lad2 scale & shift ('s&s',
max_depth 70) and the dynamic-mask IoU. Printed next to the official optimiser's run
(``scenes/<scene>/official/full.json``: process wall / peak RSS, final metrics).

``--cache cold`` gives each run an empty XLA compilation cache (first run on a machine), ``warm`` runs once to
fill a cache and then measures a second process (what a user sees from the second clip of the same size on).

Usage: python benchmarks/align_e2e.py [--scenes room_orbit,street_walk,room_handheld] [--solver lm|adam]
       [--parity] [--cache cold|warm] [--frames N] [--work DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
BENCH = ROOT.parent / "shared" / "bench"


def export(scene: str, work: pathlib.Path, frames: int | None) -> pathlib.Path:
    out = work / f"{scene}{f'_N{frames}' if frames else ''}.npz"
    if not out.exists():
        cmd = [sys.executable, str(BENCH / "tools" / "export_pairs.py"), str(BENCH / "scenes" / scene), str(out)]
        subprocess.run(cmd + (["--frames", str(frames)] if frames else []), check=True)
    return out


def time_v(stderr: str) -> dict:
    """wall_s, cpu_s (user + system) and peak_rss_mb (MiB) from a ``/usr/bin/time -v`` report."""
    m = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (?:(\d+):)?(\d+):([\d.]+)", stderr)
    wall = int(m.group(1) or 0) * 3600 + int(m.group(2)) * 60 + float(m.group(3))
    rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", stderr).group(1)) / 1024
    cpu = sum(float(re.search(rf"{k} time \(seconds\): ([\d.]+)", stderr).group(1)) for k in ("User", "System"))
    return dict(wall_s=wall, cpu_s=cpu, peak_rss_mb=rss)


def timed_align(pairs: pathlib.Path, out: pathlib.Path, solver: str, cache: pathlib.Path, parity: bool = False) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ, MONST3R_JAX_CACHE=str(cache))
    cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "monst3r_jax.cli", "align", "--pairs", str(pairs),
           "--output", str(out), "--solver", solver] + (["--parity"] if parity else [])
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"align failed ({r.returncode}):\n{r.stderr[-3000:]}")
    t = time_v(r.stderr)
    stages = re.search(r"aligned .*", r.stdout + r.stderr)
    return dict(wall_s=t["wall_s"], peak_rss_mb=t["peak_rss_mb"], summary=stages.group(0) if stages else "")


def metrics(out: pathlib.Path, scene: str, frames: int | None) -> dict:
    from monst3r_jax.eval.depth import depth_metrics
    from monst3r_jax.eval.pose import pose_metrics
    from monst3r_jax.outputs import read_output_folder

    gt = np.load(BENCH / "scenes" / scene / "gt.npz")
    n = frames or gt["c2w"].shape[0]
    rec = read_output_folder(out)
    pm = pose_metrics(np.asarray(rec.c2w, np.float64), gt["c2w"][:n])
    g = gt["depth"][:n].astype(np.float32)
    d = np.asarray(rec.depths, np.float32)
    s = depth_metrics(d, g, align="median", max_depth=70, post_clip_max=70)["abs_rel"]
    dss = depth_metrics(d, g, align="lad2", max_depth=70, post_clip_max=70)
    ss, d125 = dss["abs_rel"], dss["delta_1_25"]
    dm, gm = np.asarray(rec.dynamic_masks, bool), gt["dynamic_mask"][:n].astype(bool)
    iou = float((dm & gm).sum() / max((dm | gm).sum(), 1))
    return dict(ate=pm["ate"], rpe_t=pm["rpe_trans"], rpe_r=pm["rpe_rot"], absrel_s=s, absrel_ss=ss, d125_ss=d125,
                iou=iou)


def official(scene: str) -> dict:
    d = json.loads((BENCH / "scenes" / scene / "official" / "full.json").read_text())
    fin = d["metrics"]["final"]
    return dict(wall_s=d["process"]["wall_s"], peak_rss_mb=d["process"]["peak_rss_mb"], ate=fin["pose"]["ATE"],
                rpe_t=fin["pose"]["RPE_trans"], rpe_r=fin["pose"]["RPE_rot_deg"],
                absrel_ss=fin["depth"]["scale_shift_lad2"]["Abs Rel"], absrel_s=fin["depth"]["scale_median"]["Abs Rel"],
                d125_ss=fin["depth"]["scale_shift_lad2"]["\u03b4 < 1.25"])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="room_orbit,street_walk,room_handheld")
    ap.add_argument("--solver", default="lm", choices=("lm", "adam"))
    ap.add_argument("--cache", default="cold", choices=("cold", "warm"))
    ap.add_argument("--parity", action="store_true",
                    help="the official algorithm and quirks (`align --parity`: official self masks, Adam 300 it)")
    ap.add_argument("--frames", type=int, default=None, help="first N frames only (export_pairs.py --frames)")
    ap.add_argument("--work", default="/tmp/monst3r_align_e2e")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    work = pathlib.Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for scene in args.scenes.split(","):
        pairs = export(scene, work, args.frames)
        tag = f"{args.solver}{'_parity' if args.parity else ''}"
        cache = work / f"xla_cache_{scene}_{tag}"
        shutil.rmtree(cache, ignore_errors=True)
        out = work / f"out_{scene}_{tag}"
        if args.cache == "warm":
            timed_align(pairs, out, args.solver, cache, args.parity)  # fills the cache
        run = timed_align(pairs, out, args.solver, cache, args.parity)
        row = dict(scene=scene, solver=tag, cache=args.cache, **run, **metrics(out, scene, args.frames))
        if not args.frames:
            row["official"] = official(scene)
        rows.append(row)
        print(json.dumps(row), flush=True)
    keys = ("wall_s", "peak_rss_mb", "ate", "rpe_t", "rpe_r", "absrel_ss", "absrel_s", "d125_ss")
    head = " | ".join(f"{k} (ours / official)" for k in keys)
    print(f"\n| scene | solver | cache | {head} | IoU | wall ratio |")
    print("|" + "---|" * (len(keys) + 5))
    for r in rows:
        o = r.get("official", {})
        cells = [f"{r[k]:.4g} / {o[k]:.4g}" if k in o else f"{r[k]:.4g}" for k in keys]
        ratio = f"{o['wall_s'] / r['wall_s']:.1f}x" if o else "-"
        print(f"| {r['scene']} | {r['solver']} | {r['cache']} | " + " | ".join(cells)
              + f" | {r['iou']:.3f} | {ratio} |")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
