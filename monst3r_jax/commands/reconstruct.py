"""`monst3r-jax reconstruct INPUT --weights W --output DIR`: the whole pipeline on a video or image folder."""

from __future__ import annotations

import time

from monst3r_jax.commands.flow_args import add_flow_arguments


def add_parser(sub):
    p = sub.add_parser("reconstruct", help="video / image folder -> poses, depth, masks, 4D point cloud")
    p.add_argument("input", help="video file (.mp4/.avi/.mov) or folder of images")
    p.add_argument("--weights", required=True, help=".pth, Hugging Face folder or repo id, or orbax folder")
    p.add_argument("--output", required=True)
    p.add_argument("--size", type=int, default=512, choices=(224, 512))
    p.add_argument("--fps", type=float, default=0.0)
    p.add_argument("--num-frames", type=int, default=200)
    p.add_argument("--mode", choices=("optimize", "feedforward"), default="optimize")
    p.add_argument("--scene-graph", default="swinstride-5-noncyclic")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--solver", choices=("adam", "lm"), default=None)
    p.add_argument("--parity", action="store_true", help="official quirks (see monst3r_jax.align.api)")
    p.add_argument("--niter", type=int, default=300)
    add_flow_arguments(p)
    p.add_argument("--save-pairs", default=None, help="also write the saved-pairs .npz (re-run `align` on it)")
    p.add_argument("--tum-standard", action="store_true")
    p.add_argument("--sam2-weights", default=None,
                   help="SAM2.1 checkpoint (.pt as released, or an orbax folder): refine the self dynamic masks "
                        "as the official demo does (off without it)")
    p.add_argument("--sam2-config", default="sam2.1_hiera_l", help="SAM2 config: variant name or yaml path")
    p.add_argument("--overwrite", action="store_true")
    return p


def run(args) -> int:
    import pathlib

    from monst3r_jax.align.config import AlignConfig
    from monst3r_jax.io.checkpoint import load_model
    from monst3r_jax.outputs import check_output_folder, write_output_folder
    from monst3r_jax.pipeline import PipelineConfig, reconstruct
    from monst3r_jax.sam2.refiner import refiner_or_none

    out = pathlib.Path(args.output)
    check_output_folder(out, args.overwrite)
    t0 = time.perf_counter()
    # the config first: a bad --flow / --flow-weights is refused before the checkpoint loads
    cfg = PipelineConfig(size=args.size, fps=args.fps, num_frames=args.num_frames, mode=args.mode,
                         scene_graph=args.scene_graph, batch_size=args.batch_size, solver=args.solver,
                         parity=args.parity, align=AlignConfig(niter=args.niter), flow=args.flow,
                         flow_weights=args.flow_weights)
    model, params = load_model(args.weights)
    refiner = refiner_or_none(args.sam2_weights, args.sam2_config)
    rec = reconstruct(args.input, model, params, cfg, save_pairs=args.save_pairs, mask_refiner=refiner)
    write_output_folder(out, rec, overwrite=args.overwrite, tum_standard=args.tum_standard)
    summary = ", ".join(f"{k}: {v}" for k, v in rec.meta.items())
    print(f"summary: {summary}; total {time.perf_counter() - t0:.1f}s")
    print(f"wrote {out}")
    return 0

