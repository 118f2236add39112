"""Dynamic-mask IoU against the bench ground truth: official-style min-max self masks, robust self masks, and the
masks updated with the global solution (monst3r_jax.align.masks.update_masks_global).

    python benchmarks/masks.py --scenes room_orbit street_walk room_handheld \
        [--pairs-dir /tmp/monst3r_align_bench] [--state official] [--json OUT.json]

Pairs files: ``{pairs_dir}/{scene}_flow.npz`` (``shared/bench/tools/export_pairs.py SCENE OUT.npz --flow``).
``--state official`` uses the official final poses / focals / depths of ``scenes/SCENE/official/full.npz`` as
the global solution (no solver run); ``--state lm`` runs ``global_align`` (default mode) and uses its result.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.environ.get("MONST3R_BENCH", os.path.join(os.path.dirname(ROOT), "shared", "bench"))


def prf(pred, gt):
    tp = np.logical_and(pred, gt).sum()
    union = np.logical_or(pred, gt).sum()
    return dict(iou=float(tp / max(union, 1)), precision=float(tp / max(pred.sum(), 1)),
                recall=float(tp / max(gt.sum(), 1)))


def _metrics(res, gt):
    from monst3r_jax.eval.depth import depth_metrics
    from monst3r_jax.eval.pose import pose_metrics

    n = len(res.c2w)
    pm = pose_metrics(np.asarray(res.c2w, np.float64), gt["c2w"][:n])
    d = depth_metrics(np.asarray(res.depths, np.float32), gt["depth"][:n].astype(np.float32), align="median",
                      max_depth=70, post_clip_max=70)
    return dict(ate=float(pm["ate"]), absrel=float(d["abs_rel"]), total=res.losses["total"])


def run_scene(scene: str, pairs_dir: str, state: str, robust: list[str], suffix: str = "_flow",
              resolve: bool = False, init_cfg=None) -> dict:
    from monst3r_jax.align.api import global_align
    from monst3r_jax.align.config import AlignConfig
    from monst3r_jax.align.masks import robust_self_masks, update_masks_global
    from monst3r_jax.align.pairs_io import load_pairs
    from monst3r_jax.align.stages import compute_dynamic_masks

    sdir = os.path.join(BENCH, "scenes", scene)
    path = os.path.join(pairs_dir, f"{scene}{suffix}.npz")
    pairs = load_pairs(path)
    if pairs.flow_ij is None:
        sys.exit(f"{path}: no flow_ij/flow_ji (export with --flow)")
    gt_all = np.load(os.path.join(sdir, "gt.npz"))
    gt = gt_all["dynamic_mask"][: pairs.n_frames]
    cfg = AlignConfig()
    row: dict = dict(scene=scene, frames=pairs.n_frames, edges=pairs.n_edges, state=state, timings={})
    t = time.perf_counter()
    init = {"minmax": compute_dynamic_masks(pairs, cfg, normalise="minmax", pnp="cv2")}
    row["timings"]["minmax"] = time.perf_counter() - t
    for name in robust:
        t = time.perf_counter()
        if name == "vote":  # the default mode's robust self masks
            init[name] = robust_self_masks(pairs.pts1, pairs.conf1, pairs.pts2, pairs.conf2, pairs.edges, pairs.flow_ij,
                                           pairs.flow_ji, pairs.n_frames, init_cfg, min_conf_thr=cfg.min_conf_thr)
        else:
            init[name] = compute_dynamic_masks(pairs, cfg, normalise=name, pnp="jax")
        row["timings"][name] = time.perf_counter() - t
    if state == "official":
        off = np.load(os.path.join(sdir, "official", "full.npz"))
        if len(off["final_c2w"]) == pairs.n_frames and not np.array_equal(off["edges"], pairs.edges):
            sys.exit(f"{path}: edges differ from the official run's")
        n = pairs.n_frames  # a prefix export: the official 24-frame solution restricted to its frames
        c2w, K, D = off["final_c2w"][:n], off["final_K"][:n], off["final_depth_f16"][:n].astype(np.float32)
        row["official_stored_mask"] = prf(off["final_dynamic_mask"][:n], gt)
    else:
        t = time.perf_counter()
        res = global_align(pairs, cfg, progress=False, clean=False)
        row["timings"]["global_align"] = time.perf_counter() - t
        row["global_align"] = dict(init_masks=prf(res.init_dynamic_masks, gt), updated=prf(res.dynamic_masks, gt),
                                   timings=res.timings, **_metrics(res, gt_all))
        if resolve:  # a second solve with the updated static mask: does it help the geometry?
            t = time.perf_counter()
            res2 = global_align(pairs, cfg, progress=False, clean=False, resolve_masks=True)
            row["timings"]["global_align_resolve"] = time.perf_counter() - t
            row["global_align_resolve"] = dict(updated=prf(res2.dynamic_masks, gt), **_metrics(res2, gt_all))
        c2w, K, D = res.c2w, res.intrinsics, res.depths
    row["init"] = {k: prf(v, gt) for k, v in init.items()}
    t = time.perf_counter()
    g = update_masks_global(c2w, K, D, pairs.flow_ij, pairs.flow_ji, pairs.edges)
    row["timings"]["update_global"] = time.perf_counter() - t
    row["global_only"] = prf(g.global_masks, gt)
    row["updated"] = {k: prf(g.global_masks | v, gt) for k, v in init.items()}
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["room_orbit", "street_walk", "room_handheld"])
    ap.add_argument("--pairs-dir", default="/tmp/monst3r_align_bench")
    ap.add_argument("--state", choices=["official", "lm"], default="official")
    ap.add_argument("--robust", nargs="+", default=["percentile", "vote"])
    ap.add_argument("--suffix", default="_flow", help="pairs file {pairs_dir}/{scene}{suffix}.npz")
    ap.add_argument("--resolve", action="store_true", help="with --state lm: also run a second solve")
    ap.add_argument("--init-alpha", type=float, default=None, help="robust self masks: alpha (default: module's)")
    ap.add_argument("--init-vote", type=float, default=None, help="robust self masks: vote threshold")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    rows = []
    for s in a.scenes:
        init_cfg = None
        if a.init_alpha is not None or a.init_vote is not None:
            from monst3r_jax.align.masks import SELF_MASK_CONFIG

            init_cfg = dataclasses.replace(SELF_MASK_CONFIG, **{k: v for k, v in
                                           (("alpha", a.init_alpha), ("vote", a.init_vote)) if v is not None})
        r = run_scene(s, a.pairs_dir, a.state, a.robust, a.suffix, a.resolve, init_cfg)
        rows.append(r)
        print(json.dumps(r), flush=True)
    print("\nIoU (precision / recall) vs gt.npz dynamic_mask, global state:", a.state)
    hdr = ["scene", "minmax (official)"] + [f"{k} init" for k in a.robust] + ["global only"] + \
        [f"{k} ∨ global" for k in ["minmax"] + a.robust]
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    for r in rows:
        def f(m):
            return f"{m['iou']:.3f} ({m['precision']:.2f} / {m['recall']:.2f})"
        cells = [r["scene"], f(r["init"]["minmax"])] + [f(r["init"][k]) for k in a.robust] + [f(r["global_only"])]
        cells += [f(r["updated"][k]) for k in ["minmax"] + a.robust]
        print("| " + " | ".join(cells) + " |")
    if a.json:
        tmp = a.json + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(rows, fh, indent=1)
        os.replace(tmp, a.json)


if __name__ == "__main__":
    main()
