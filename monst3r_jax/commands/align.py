"""`monst3r-jax align --pairs FILE --output DIR`: global alignment of saved pairwise predictions."""

from __future__ import annotations

import time

from monst3r_jax.commands.flow_args import add_flow_arguments, check_flow_arguments, flow_for_pairs


def add_parser(sub):
    p = sub.add_parser("align", help="global alignment of a saved-pairs file, writing the official output folder")
    p.add_argument("--pairs", required=True, help="saved-pairs .npz (see monst3r_jax.align.pairs_io)")
    p.add_argument("--output", required=True, help="output folder (official layout)")
    p.add_argument("--solver", choices=("adam", "lm"), default=None,
                   help="adam = the paper's 300 Adam iterations; lm = second-order (default, or adam with --parity)")
    p.add_argument("--parity", action="store_true",
                   help="reproduce the official pipeline's quirks (stale MST focal, min-max self masks)")
    p.add_argument("--niter", type=int, default=300)
    p.add_argument("--lm-iters", type=int, default=None)
    p.add_argument("--schedule", choices=("linear", "cosine"), default="linear")
    p.add_argument("--lr", type=float, default=0.01)
    p.add_argument("--flow-loss-weight", type=float, default=0.01)
    p.add_argument("--translation-weight", type=float, default=1.0)
    p.add_argument("--temporal-smoothing-weight", type=float, default=0.01)
    p.add_argument("--chunk-size", type=int, default=8, help="edges per chunk inside the objective (memory)")
    p.add_argument("--window-wise", action="store_true",
                   help="window-wise alignment for long videos (frozen overlap frames, align/window.py)")
    p.add_argument("--window-size", type=int, default=100, help="frames per window (window-wise)")
    p.add_argument("--window-overlap", type=float, default=0.5, help="overlap ratio of consecutive windows")
    p.add_argument("--prev-output", default=None,
                   help="continue a previous output folder: its last int(size*overlap) frames are the first frames "
                        "of --pairs and stay frozen (implies --window-wise)")
    add_flow_arguments(p, when="when the pairs file holds no flows")
    p.add_argument("--tum-standard", action="store_true", help="pred_traj.txt quaternions scalar-last")
    p.add_argument("--sam2-weights", default=None,
                   help="SAM2.1 checkpoint (.pt as released, or an orbax folder): refine the self dynamic masks "
                        "as the official demo does (off without it)")
    p.add_argument("--sam2-config", default="sam2.1_hiera_l", help="SAM2 config: variant name or yaml path")
    p.add_argument("--overwrite", action="store_true")
    return p


def run(args) -> int:
    from monst3r_jax.align.api import global_align
    from monst3r_jax.align.config import AlignConfig
    from monst3r_jax.align.pairs_io import load_pairs
    from monst3r_jax.outputs import Reconstruction, check_output_folder, write_output_folder
    from monst3r_jax.pipeline import output_masks
    from monst3r_jax.sam2.refiner import refiner_or_none
    from monst3r_jax.utils import peak_rss_mb

    t0 = time.perf_counter()
    check_output_folder(args.output, args.overwrite)
    if args.sam2_weights is not None and (args.window_wise or args.prev_output is not None):
        raise ValueError("--sam2-weights is not available with --window-wise / --prev-output")
    check_flow_arguments(args)
    refiner = refiner_or_none(args.sam2_weights, args.sam2_config)
    pairs = load_pairs(args.pairs)
    flow_backend, flow = flow_for_pairs(args, pairs.flow_ij is not None, args.flow_loss_weight > 0)
    cfg = AlignConfig(niter=args.niter, schedule=args.schedule, lr=args.lr, flow_loss_weight=args.flow_loss_weight,
                      translation_weight=args.translation_weight,
                      temporal_smoothing_weight=args.temporal_smoothing_weight, chunk_size=args.chunk_size,
                      window_wise=args.window_wise or args.prev_output is not None, window_size=args.window_size,
                      window_overlap_ratio=args.window_overlap)
    if args.prev_output is not None:
        from monst3r_jax.align.window import global_align_windowed

        res = global_align_windowed(pairs, cfg, solver=args.solver, parity=args.parity, lm_iters=args.lm_iters,
                                    prev_output=args.prev_output, flow_backend=flow_backend)
    else:
        res = global_align(pairs, cfg, solver=args.solver, parity=args.parity, lm_iters=args.lm_iters,
                           mask_refiner=refiner, flow_backend=flow_backend)
    images, n_frames, n_edges = pairs.images, pairs.n_frames, pairs.n_edges
    del pairs  # the point maps and confidences (0.22 GB on room_orbit) are not needed for writing the folder
    rec = Reconstruction(images=images, c2w=res.c2w, intrinsics=res.intrinsics, depths=res.depths,
                         conf=res.conf, init_conf=res.init_conf, dynamic_masks=output_masks(res, args.parity),
                         pts3d=res.pts3d,
                         meta={"pairs": n_edges, "flow": flow,
                               **{f"time {k} (s)": f"{v:.2f}" for k, v in res.timings.items()},
                               "final objective": f"{res.losses['total']:.6g}"})
    write_output_folder(args.output, rec, overwrite=args.overwrite, tum_standard=args.tum_standard)
    print(f"aligned {n_frames} frames, {n_edges} pairs: "
          + ", ".join(f"{k} {v:.1f}s" for k, v in res.timings.items())
          + f"; objective {res.losses['total']:.6g}; total {time.perf_counter() - t0:.1f}s; "
          f"peak RSS {peak_rss_mb():.0f} MB -> {args.output}")
    return 0
