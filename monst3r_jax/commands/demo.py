"""`monst3r-jax demo`: the whole pipeline on a bundled synthetic dynamic video, scored against its ground truth.

The clip is rendered on the fly by the procedural generator (`monst3r_jax.data.synthetic`), so the demo
needs no download. Network stage: the bundled small model when the package ships one
(`monst3r_jax/assets/small_model`); otherwise simulated pairwise predictions from the exact ground truth
(`monst3r_jax.simulate`, the reference bench's error model) — the demo says which one it used. Then DIS
optical flow, self dynamic masks, MST init, global alignment, the official output folder and
report.html, and ATE / AbsRel against the ground truth.
"""

from __future__ import annotations

import json
import pathlib
import time

from monst3r_jax.commands.common import nonneg_int, positive_int

BUNDLED = pathlib.Path(__file__).resolve().parents[1] / "assets" / "small_model"


def add_parser(sub):
    p = sub.add_parser("demo", help="run the pipeline on a bundled synthetic dynamic video and score it",
                       description=__doc__.splitlines()[0])
    p.add_argument("--output", default="monst3r_demo", help="output folder (replaced if it holds a previous demo)")
    p.add_argument("--frames", type=_frames, default=10, help="frames of the clip (>= 2) (default 10)")
    p.add_argument("--height", type=_side, default=64, help="frame height in px, a multiple of 16 (default 64)")
    p.add_argument("--width", type=_side, default=96, help="frame width in px, a multiple of 16 (default 96)")
    p.add_argument("--scene", default="room_handheld", choices=("room_orbit", "room_handheld", "street_walk"),
                   help="which procedural scene (default room_handheld)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="random seed of the scene (default 0)")
    p.add_argument("--solver", choices=("adam", "lm"), default="lm", help="global alignment solver (default lm)")
    p.add_argument("--simulate", action="store_true", help="use simulated predictions even if a model is bundled")
    return p


def _frames(text: str) -> int:
    import argparse

    v = positive_int(text)
    if v < 2:
        raise argparse.ArgumentTypeError(f"expected an integer >= 2, got {text!r}")
    return v


def _side(text: str) -> int:
    import argparse

    v = positive_int(text)
    if v % 16 or v < 32:
        raise argparse.ArgumentTypeError(f"expected a multiple of 16, >= 32, got {text!r}")
    return v


def run(args) -> int:

    from monst3r_jax.align.config import AlignConfig
    from monst3r_jax.align.graph import make_pairs
    from monst3r_jax.align.pairs_io import PairsData
    from monst3r_jax.data.synthetic import make_scene
    from monst3r_jax.eval import depth_metrics, pose_metrics
    from monst3r_jax.images import Frames
    from monst3r_jax.outputs import write_output_folder
    from monst3r_jax.pipeline import PipelineConfig, _graph, predict_pairs, reconstruct_from_pairs
    from monst3r_jax.simulate import simulate_pair_predictions

    t0 = time.perf_counter()
    from monst3r_jax.health import check_reconstruction
    from monst3r_jax.outputs import MARKER, check_writable_parent

    out = pathlib.Path(args.output)
    check_writable_parent(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--output {out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not ((out / "demo.txt").exists() or (out / MARKER).exists()):
        raise FileExistsError(f"--output {out} exists and is not a previous demo output; choose another --output")
    scene = make_scene(args.scene, n_frames=args.frames, H=args.height, W=args.width, seed=args.seed)
    print(f"scene '{args.scene}': {args.frames} frames {args.height}x{args.width}, "
          f"{100 * scene.dynamic_mask.mean():.1f}% moving pixels")
    cfg = PipelineConfig(solver=args.solver, align=AlignConfig())
    edges = make_pairs(args.frames, _graph(cfg, args.frames), symmetrize=True)
    use_model = BUNDLED.exists() and not args.simulate
    t = time.perf_counter()
    if use_model:
        import jax
        import numpy as np

        from monst3r_jax.io.checkpoint import load_model

        model, params = load_model(BUNDLED)
        frames = Frames(images=scene.rgb, names=[f"frame_{i}" for i in range(args.frames)],
                        original_sizes=[(args.width, args.height)] * args.frames)
        pairs = predict_pairs(frames, model, params, edges)
        n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
        info_file = BUNDLED / "training.json"  # written next to the weights when the model was bundled
        info = json.loads(info_file.read_text()) if info_file.is_file() else {}
        trained_on = info.get("trained_on", "synthetic clips")
        source = (f"REAL network predictions from the bundled small model ({n_params / 1e6:.2f}M params, "
                  f"trained on {trained_on} only)")
        hw = info.get("resolution_hw")
        if hw and tuple(hw) != (args.height, args.width):
            print(f"warning: the bundled model was trained at {hw[0]}x{hw[1]}, this clip is "
                  f"{args.height}x{args.width}; expect lower accuracy")
    else:
        sim = simulate_pair_predictions(scene.depth, scene.c2w, scene.K, edges, scene.dynamic_mask, seed=args.seed)
        pairs = PairsData(edges=edges, images=scene.rgb, **sim)
        why = "--simulate given" if BUNDLED.exists() else "no trained model is bundled in this install"
        source = f"SIMULATED predictions (ground truth + bench error model; {why})"
    print(f"network stage: {source}, {len(edges)} pairs, {time.perf_counter() - t:.1f}s")
    rec = reconstruct_from_pairs(pairs, cfg)
    pm = pose_metrics(rec.c2w, scene.c2w)
    dm = depth_metrics(rec.depths, scene.depth, align="median")
    rec.meta = {"scene": args.scene, "network stage": source, "pairs": len(edges), **rec.meta,
                "ATE": f"{pm['ate']:.4f}", "RPE trans": f"{pm['rpe_trans']:.4f}",
                "RPE rot (deg)": f"{pm['rpe_rot']:.3f}", "AbsRel (median scale)": f"{dm['abs_rel']:.4f}",
                "delta<1.25": f"{dm['delta_1_25']:.4f}"}
    warnings = check_reconstruction(rec, weights=BUNDLED if use_model else None, synthetic_input=True)
    for w in warnings:
        print(f"warning: {w}")
    rec.meta["warnings"] = warnings
    write_output_folder(out, rec, overwrite=True, gt_c2w=scene.c2w)
    (out / "demo.txt").write_text("\n".join(f"{k}: {v}" for k, v in rec.meta.items()) + "\n")
    print(f"accuracy vs ground truth: ATE {pm['ate']:.4f}, RPE trans {pm['rpe_trans']:.4f}, "
          f"RPE rot {pm['rpe_rot']:.3f} deg, AbsRel {dm['abs_rel']:.4f}, delta<1.25 {dm['delta_1_25']:.4f}")
    print(f"focal {rec.intrinsics[:, 0, 0].mean():.1f} px (true {scene.K[0, 0]:.1f}); "
          f"total {time.perf_counter() - t0:.1f}s; outputs and report.html in {out}/")
    return 0
