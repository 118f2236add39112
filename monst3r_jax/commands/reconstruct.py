"""`monst3r-jax reconstruct INPUT --weights W --output DIR`: the whole pipeline on a video or image folder.

Every option and the input are checked before any work; the frames are loaded before the weights, so a bad
input fails in a second. The output folder appears complete or not at all (see monst3r_jax.outputs).
"""

from __future__ import annotations

import time

from monst3r_jax.commands.common import add_feedback_flags, nonneg_int, positive_float, positive_int
from monst3r_jax.commands.flow_args import add_flow_arguments, check_flow_arguments
from monst3r_jax.commands.known_args import add_known_arguments, check_known_arguments, frame_focal_scale, read_known

WEIGHT_SUFFIXES = (".pth", ".pt", ".bin", ".safetensors")


def add_parser(sub):
    p = sub.add_parser("reconstruct", help="video / image folder -> poses, depth, masks, 4D point cloud",
                       description=__doc__.splitlines()[0])
    p.add_argument("input",
                   help="video file (.mp4/.avi/.mov), folder of images (.jpg/.png, sorted by name) or one image")
    p.add_argument("--weights", required=True,
                   help=".pth file, Hugging Face folder or repo id (org/name[@rev]), or orbax folder (convert)")
    p.add_argument("--output", required=True,
                   help="output folder (created; must be new or empty, or an earlier output with --overwrite)")
    p.add_argument("--size", type=int, default=512, choices=(224, 512),
                   help="network input size: 512 (long side) or 224 (square crop) (default 512)")
    p.add_argument("--fps", type=positive_float, default=None,
                   help="video: subsample to about this many frames per second (default: every frame)")
    p.add_argument("--num-frames", type=positive_int, default=200, help="use at most the first N frames (default 200)")
    p.add_argument("--mode", choices=("optimize", "feedforward"), default="optimize",
                   help="optimize: global alignment (default); feedforward: pairs to the middle frame, PnP poses")
    p.add_argument("--scene-graph", default="swinstride-5-noncyclic",
                   help="pair graph, e.g. swinstride-5-noncyclic (default), complete, logwin-3, oneref-0")
    p.add_argument("--batch-size", type=positive_int, default=16, help="pairs per network call (default 16)")
    p.add_argument("--solver", choices=("adam", "lm"), default=None,
                   help="global alignment solver: lm (default) or adam (the paper's loop; default with --parity)")
    p.add_argument("--parity", action="store_true", help="official quirks (see monst3r_jax.align.api)")
    p.add_argument("--niter", type=nonneg_int, default=300,
                   help="Adam iterations (also sets when the flow term starts) (default 300)")
    add_flow_arguments(p)
    p.add_argument("--save-pairs", default=None,
                   help="also write the network's pair predictions to this .npz (re-run `align` on it)")
    p.add_argument("--tum-standard", action="store_true", help="pred_traj.txt quaternions scalar-last (x y z w)")
    p.add_argument("--sam2-weights", default=None,
                   help="SAM2.1 checkpoint (.pt as released, or an orbax folder): refine the self dynamic masks "
                        "as the official demo does (off without it)")
    p.add_argument("--sam2-config", default="sam2.1_hiera_l", help="SAM2 config: variant name or yaml path")
    p.add_argument("--masks", default=None,
                   help="folder of dynamic masks, one .png / .npy per frame in name order (non-zero = dynamic), at "
                        "the original frame size or the working size: replace the computed masks (official "
                        "--use_gt_mask)")
    add_known_arguments(p, "the original frame size (scaled here to the network's working size)")
    p.add_argument("--overwrite", action="store_true", help="replace --output if it is an earlier output folder")
    add_feedback_flags(p)
    return p


def check_weights_arg(weights: str) -> None:
    """A local-looking --weights that does not exist fails now, not after the frames are loaded."""
    import pathlib

    from monst3r_jax.cli import UserError

    p = pathlib.Path(weights).expanduser()
    local = p.suffix.lower() in WEIGHT_SUFFIXES or weights.startswith((".", "/", "~")) or p.exists()
    if local and not p.exists():
        raise UserError(f"--weights {weights}: no such file or folder")


def check_scene_graph(name: str, flag: str = "--scene-graph") -> None:
    from monst3r_jax.align.graph import make_pairs
    from monst3r_jax.cli import UserError

    try:
        make_pairs(12, name, symmetrize=False)
    except ValueError as e:
        raise UserError(f"{flag} {name}: {str(e).removeprefix('make_pairs: ')}") from None


def _check(args):
    import pathlib

    from monst3r_jax.cli import UserError
    from monst3r_jax.outputs import check_output_folder, check_writable_parent

    if not pathlib.Path(args.input).exists():
        raise UserError(f"input {args.input} does not exist")
    check_weights_arg(args.weights)
    check_scene_graph(args.scene_graph)
    if args.sam2_weights is not None and not pathlib.Path(args.sam2_weights).exists():
        raise UserError(f"--sam2-weights {args.sam2_weights}: no such file or folder")
    if args.masks is not None and not pathlib.Path(args.masks).is_dir():
        raise UserError(f"--masks {args.masks}: no such folder")
    known = [f for f, v in (("--masks", args.masks), ("--focal", args.focal), ("--intrinsics", args.intrinsics),
                            ("--poses", args.poses)) if v is not None]
    if known and args.mode == "feedforward":
        raise UserError(f"{known[0]} needs --mode optimize (the feed-forward mode has no alignment)")
    check_known_arguments(args)
    check_output_folder(args.output, args.overwrite, inputs=[("input", args.input), ("weights", args.weights)])
    if args.save_pairs is not None:
        sp, out = pathlib.Path(args.save_pairs).resolve(), pathlib.Path(args.output).resolve()
        if out in sp.parents:
            raise UserError(f"--save-pairs {args.save_pairs} is inside --output (which is replaced as a whole)")
        if sp.is_dir():
            raise UserError(f"--save-pairs {args.save_pairs} is a folder; give a .npz file name")
        if sp.exists() and not args.overwrite:
            raise UserError(f"--save-pairs {args.save_pairs} exists (use --overwrite to replace it)")
        check_writable_parent(sp, "--save-pairs")


def run(args) -> int:
    import pathlib

    from monst3r_jax.align.config import AlignConfig
    from monst3r_jax.commands.common import Console, command_line, now, write_result
    from monst3r_jax.health import check_reconstruction
    from monst3r_jax.images import load_frames

    con = Console.of(args)
    check_flow_arguments(args)  # flag combinations first: nothing is read or loaded before them
    _check(args)
    t0 = time.perf_counter()
    from monst3r_jax.align.graph import make_pairs
    from monst3r_jax.pipeline import PipelineConfig, _graph, reconstruct

    cfg = PipelineConfig(size=args.size, fps=args.fps or 0.0, num_frames=args.num_frames, mode=args.mode,
                         scene_graph=args.scene_graph, batch_size=args.batch_size, solver=args.solver,
                         parity=args.parity, align=AlignConfig(niter=args.niter), progress=con.progress,
                         flow=args.flow, flow_weights=args.flow_weights)
    frames = load_frames(args.input, size=cfg.size, fps=cfg.fps, num_frames=cfg.num_frames)
    n, h, w = frames.images.shape[:3]
    masks = None
    if args.masks is not None:
        from monst3r_jax.cli import UserError
        from monst3r_jax.io.mask_files import read_mask_folder

        try:
            masks = read_mask_folder(args.masks, n, (h, w), frames.original_sizes, cfg.size)
        except ValueError as e:
            raise UserError(str(e)) from None
    focal, c2w = read_known(args, n, frame_focal_scale(frames.original_sizes[0], cfg.size))
    t_load = time.perf_counter() - t0
    graph = "oneref_mid" if cfg.mode == "feedforward" else _graph(cfg, n)
    n_pairs = len(make_pairs(n, graph, symmetrize=cfg.mode != "feedforward"))
    import jax

    dev = jax.devices()[0]
    con.start("reconstruct", {"frames": n, "size": f"{h}x{w}", "weights": args.weights, "graph": graph,
                              "pairs": n_pairs, "mode": cfg.mode, "device": f"{dev.platform} ({dev.device_kind})"})
    from monst3r_jax.io.checkpoint import load_model
    from monst3r_jax.sam2.refiner import refiner_or_none

    model, params = load_model(args.weights)
    refiner = refiner_or_none(args.sam2_weights, args.sam2_config)
    with con.reporting():  # the alignment stages and solver objectives
        rec = reconstruct(frames, model, params, cfg, save_pairs=args.save_pairs, mask_refiner=refiner,
                          dynamic_masks=masks, known_focal=focal, known_c2w=c2w)
    rec.meta["time load (s)"] = f"{t_load:.2f}"  # the frames were loaded here, before the weights
    write_result(args, con, rec, {"input": str(pathlib.Path(args.input).resolve()), "weights": args.weights,
                                  "command": command_line(), "date": now(), "graph": graph},
                 check_reconstruction(rec, weights=args.weights), t0)
    return 0
