"""`monst3r-jax eval`: run / evaluate a benchmark sequence by sequence, resumably, and write tables.

    monst3r-jax eval --benchmark NAME --data ROOT --output DIR [--weights W] [--frames N] [--solver lm|adam]

* Real benchmarks (sintel_pose, tum_pose, scannet_pose, bonn_pose, sintel_depth, bonn_depth, kitti_depth,
  davis): ROOT is the dataset folder of the official data/ tree (e.g. data/sintel). For each sequence,
  DIR/<seq>/ holds the official output folder (pred_traj.txt, frame_XXXX.npy, ...). Missing ones are
  reconstructed with ``monst3r_jax.pipeline.reconstruct`` (needs --weights; the model is loaded once) on the
  benchmark's frames, loaded as the official eval does (512, cropped unless the benchmark uses --no_crop),
  with the eval-script settings (flow threshold 20, KITTI's flow/translation weights, DAVIS' graph).
  Pose metrics also go to DIR/<seq>_eval_metric.txt in the official format, and the pose benchmarks and
  DAVIS end with the official run summary DIR/_error_log.txt (per-sequence lines + the average line).
* ``--benchmark nyu_depth``: ROOT is data/nyu-v2 (val/nyu_images/*.png, val/nyu_depths/*.npy). Each image
  is its own item: ``monst3r_jax.pipeline.single_frame_depth`` (the image paired with itself, view-1 z, no
  alignment; official eval_depth at 512 with --no_crop) writes DIR/<name>/frame_0000.npy, evaluated with
  per-image median scaling, no depth cap, the prediction resized to the GT size (INTER_CUBIC).
* ``--benchmark synthetic``: ROOT is the shared bench's scenes folder (e.g. ../shared/bench/scenes). Each
  scene is exported to a saved-pairs file with the bench's tools/export_pairs.py (without --flow, so the
  alignment computes its own DIS flow, as the official run did; cached in DIR/_pairs/), aligned with
  ``monst3r_jax.align.api.global_align`` (--solver lm by default, or adam), written to DIR/<scene>/ and
  compared with the official optimiser's results stored in the bench (DIR/table_synthetic_vs_official.md).
* ``--masks gt`` (the official --use_gt_mask; the paper's DUSt3R-with-mask baseline) aligns with the benchmark's
  ground-truth dynamic masks instead of the estimated ones (synthetic: gt.npz; Sintel:
  training/dynamic_label_perfect); ``--masks DIR`` with the masks in DIR/<seq>/, one file per frame. As the
  official loader does, a frame whose mask is >= 80 % dynamic is used with an empty mask.
A sequence whose DIR/<seq>/metrics.json exists with the same settings (frames, size, solver, ...) is
skipped (--overwrite recomputes the metrics of existing predictions). Tables: DIR/table_<benchmark>_<kind>.md/.json.
"""

from __future__ import annotations

from pathlib import Path

from monst3r_jax.commands.common import nonneg_int, positive_int
from monst3r_jax.commands.flow_args import add_flow_arguments

# = sorted(monst3r_jax.eval.benchmarks.BENCHMARKS) + synthetic (kept literal so that building the CLI parser
# does not import numpy/scipy; a test checks they agree)
BENCHMARK_NAMES = ("bonn_depth", "bonn_pose", "davis", "kitti_depth", "nyu_depth", "scannet_pose", "sintel_depth",
                   "sintel_pose", "tum_pose", "synthetic")
# benchmark -> the official --eval_dataset name in DIR/_error_log.txt (the eval_pose runs; the depth benchmarks
# are evaluated here without poses and NYU is an eval_depth run, so they write no such file)
ERROR_LOG_DATASET = {"sintel_pose": "sintel", "tum_pose": "tum", "scannet_pose": "scannet", "bonn_pose": "bonn",
                     "davis": "davis", "synthetic": "synthetic"}
EVAL_FLOW_LOSS_THRE = 20.0  # the eval scripts' value (the demo uses 25), PIPELINE §5.1
# the benchmarks whose data holds ground-truth dynamic masks (--masks gt): the bench's gt.npz 'dynamic_mask',
# Sintel's training/dynamic_label_perfect (PIPELINE §9)
GT_MASK_BENCHMARKS = ("synthetic", "sintel_pose", "sintel_depth")


def add_parser(sub):
    import argparse

    p = sub.add_parser("eval", help="evaluate on a benchmark (pose ATE/RPE, video depth), resumable",
                       description=__doc__.replace("``", "`"), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--benchmark", required=True, choices=BENCHMARK_NAMES, help="which benchmark (see above)")
    p.add_argument("--data", required=True, help="dataset root for the benchmark (what each expects: see above)")
    p.add_argument("--output", required=True, help="output folder: one sub-folder per sequence + tables")
    p.add_argument("--weights", default=None, help="checkpoint for reconstructions that are missing")
    p.add_argument("--seq", action="append", default=None,
                   help="evaluate only this sequence (repeatable; an unknown name lists the valid ones)")
    p.add_argument("--frames", type=_frames_arg, default=0,
                   help="only the first N frames of each sequence (0: all; otherwise >= 2)")
    p.add_argument("--size", type=int, default=512, choices=(224, 512), help="network input size")
    p.add_argument("--solver", choices=("lm", "adam"), default=None,
                   help="global alignment solver (default lm; adam = the paper's loop)")
    p.add_argument("--niter", type=nonneg_int, default=300, help="Adam iterations (also sets the flow-term start)")
    p.add_argument("--lm-iters", type=positive_int, default=None, help="cap on LM iterations")
    p.add_argument("--batch-size", type=positive_int, default=16, help="network batch size (pairs per call)")
    add_flow_arguments(p, default=None,
                       when="default: dis, or with --flow-weights the official protocol's network: raft (RAFT v1, "
                            "raft-sintel.pth) on the Sintel benchmarks, sea-raft elsewhere")
    p.add_argument("--masks", default=None, metavar="gt|DIR",
                   help="dynamic masks used in the alignment instead of the estimated ones (the official "
                        "--use_gt_mask, the paper's DUSt3R-with-mask baseline): 'gt' = the benchmark's ground truth "
                        f"({', '.join(GT_MASK_BENCHMARKS)}), or DIR with DIR/<seq>/ holding one .png / .npy per "
                        "frame in name order (non-zero = dynamic)")
    p.add_argument("--overwrite", action="store_true", help="recompute metrics even if metrics.json exists")
    p.add_argument("--official-quat-quirk", action="store_true",
                   help="TUM/Bonn: misread GT quaternions as the official code does (changes RPE only)")
    return p


def _frames_arg(text: str) -> int:
    import argparse

    v = nonneg_int(text)
    if v == 1:
        raise argparse.ArgumentTypeError("expected 0 (all) or an integer >= 2, got '1'")
    return v


def _check_seq(args, names) -> None:
    """--seq names that are not sequences of the benchmark: one line listing the valid ones."""
    from monst3r_jax.cli import UserError

    unknown = sorted(set(args.seq or ()) - set(names))
    if unknown:
        valid = ", ".join(sorted(names)[:30]) + (" ..." if len(names) > 30 else "")
        raise UserError(f"--seq {', '.join(unknown)}: no such sequence in {args.data} ({args.benchmark}); "
                        f"valid: {valid or '(none found)'}")


class _NetworkReconstructor:
    """Runs the pipeline on one sequence's frames into its output folder; loads the model once, lazily."""

    def __init__(self, args):
        self.args = args
        self._model = None

    def model(self):
        from monst3r_jax.cli import UserError

        if self._model is None:
            if self.args.weights is None:
                raise UserError("predictions are missing: pass --weights to reconstruct them")
            from monst3r_jax.io.checkpoint import load_model

            self._model = load_model(self.args.weights)
        return self._model

    def __call__(self, seq_out: Path, images: list, run: dict, mask_files: list | None = None) -> None:
        from monst3r_jax.cli import UserError

        if self.args.benchmark == "nyu_depth":
            self._single_frame(seq_out, images, run)
            return
        try:
            from monst3r_jax.pipeline import PipelineConfig, reconstruct
        except ImportError as e:
            raise UserError(
                f"the reconstruction pipeline (monst3r_jax.pipeline.reconstruct) is not available ({e}); "
                f"put pred_traj.txt and frame_XXXX.npy into {seq_out} and rerun to evaluate them"
            ) from None
        from monst3r_jax.align.config import AlignConfig
        from monst3r_jax.eval.runner import load_eval_frames
        from monst3r_jax.outputs import write_output_folder

        a = self.args
        model, params = self.model()
        frames = load_eval_frames(images, size=a.size, crop=not run.get("no_crop", False))
        align = AlignConfig(niter=a.niter, flow_loss_thre=EVAL_FLOW_LOSS_THRE,
                            flow_loss_weight=run.get("flow_loss_weight", 0.01),
                            translation_weight=run.get("translation_weight", 1.0))
        cfg = PipelineConfig(size=a.size, num_frames=len(images), scene_graph=run.get("scene_graph",
                             "swinstride-5-noncyclic"), batch_size=a.batch_size, solver=a.solver, align=align,
                             lm_iters=a.lm_iters, progress=False, flow=_flow(a), flow_weights=a.flow_weights)
        masks = None
        if mask_files is not None:  # the frames' own crop (or resize) geometry, nearest sampling
            from monst3r_jax.io.mask_files import read_mask_files

            masks = read_mask_files(mask_files, frames.images.shape[1:3], frames.original_sizes, a.size,
                                    official=True)
        rec = reconstruct(frames, model, params, cfg, dynamic_masks=masks)
        write_output_folder(seq_out, rec, overwrite=True, glb=False, colmap=False, report=False)

    def _single_frame(self, seq_out: Path, images: list, run: dict) -> None:
        """NYU-v2 (official eval_depth): each image on its own, no alignment -> seq_out/frame_0000.npy
        at network resolution (the metrics resize it to the GT size with INTER_CUBIC)."""

        import numpy as np

        from monst3r_jax.eval.runner import load_eval_frames
        from monst3r_jax.pipeline import single_frame_depth

        if len(images) != 1:
            raise ValueError(f"single-frame depth expects one image per item, got {len(images)}")
        model, params = self.model()
        # load_eval_frames duplicates a lone image (the official pair); the depth needs only the first
        frames = load_eval_frames(images, size=self.args.size, crop=not run.get("no_crop", False))
        depth = single_frame_depth(frames.images[:1], model, params, batch_size=1)[0]
        from monst3r_jax.atomic import atomic_path

        with atomic_path(seq_out / "frame_0000.npy", suffix=".npy") as tmp:  # a half-written file is never "done"
            np.save(tmp, depth)


def _flow(args) -> str:
    from monst3r_jax.eval.runner import protocol_flow

    return protocol_flow(args.benchmark, getattr(args, "flow", None), getattr(args, "flow_weights", None))


def _settings(args, **extra) -> dict:
    # the flow only when learned: metrics.json of earlier (DIS) runs keep matching
    flow = _flow(args)
    learned = {"flow": flow, "flow_weights": str(args.flow_weights)} if flow != "dis" else {}
    masks = {"masks": args.masks if args.masks == "gt" else str(Path(args.masks).resolve())} if args.masks else {}
    return {"frames": args.frames, "solver": args.solver or "lm", "niter": args.niter, "lm_iters": args.lm_iters,
            **learned, **masks, **extra}


def _synthetic_items(args, out: Path):
    from monst3r_jax.eval.runner import (
        SYNTHETIC_DEPTH,
        EvalItem,
        align_pairs_to_folder,
        export_scene_pairs,
        load_synthetic_gt,
        synthetic_scenes,
    )

    scenes = list(synthetic_scenes(args.data))
    _check_seq(args, [s.name for s in scenes])
    for scene in scenes:
        if args.seq and scene.name not in args.seq:
            continue
        c2w, depth = load_synthetic_gt(scene)
        n = min(args.frames, len(c2w)) if args.frames else len(c2w)
        seq_out = out / scene.name
        pairs = out / "_pairs" / f"{scene.name}_N{n}.npz"

        def recon(scene=scene, seq_out=seq_out, pairs=pairs, n=n, full=len(c2w)):
            export_scene_pairs(scene, pairs, frames=n if n < full else 0)
            align_pairs_to_folder(pairs, seq_out, solver=args.solver or "lm", niter=args.niter,
                                  lm_iters=args.lm_iters, dynamic_masks=_synthetic_masks(args, scene))

        yield EvalItem(scene.name, seq_out, c2w[:n], (lambda d=depth[:n]: d), SYNTHETIC_DEPTH, recon,
                       _settings(args, frames=n))


def _synthetic_masks(args, scene: Path):
    """--masks for a bench scene: None, or ``(n, (H, W)) -> (n, H, W) bool`` (`runner.align_pairs_to_folder`)."""
    if args.masks is None:
        return None

    def masks(n, hw):
        from monst3r_jax.eval.runner import load_synthetic_masks
        from monst3r_jax.io.mask_files import read_mask_folder, zero_mostly_dynamic

        if args.masks != "gt":
            return read_mask_folder(Path(args.masks) / scene.name, n, hw, take_first=True, official=True)
        m = load_synthetic_masks(scene)[:n]
        if m.shape[1:] != tuple(hw):
            raise ValueError(f"{scene}/gt.npz: dynamic_mask is {m.shape[1:]}, the pairs are {tuple(hw)}")
        return zero_mostly_dynamic(m)

    return masks


def _mask_files(args, seq) -> list[Path] | None:
    """--masks for a real benchmark's sequence: the mask file of each of its frames (None: estimated masks)."""
    if args.masks is None:
        return None
    if args.masks == "gt":
        from monst3r_jax.eval.benchmarks import sintel_gt_mask_files

        return sintel_gt_mask_files(seq)  # GT_MASK_BENCHMARKS: only Sintel among the real ones
    from monst3r_jax.io.mask_files import mask_files

    return mask_files(Path(args.masks) / seq.name, len(seq.images), take_first=True)


def _check_masks(args) -> None:
    """--masks before any work: 'gt' only where the benchmark has ground truth; DIR must exist."""
    from monst3r_jax.cli import UserError

    if args.masks is None:
        return
    if args.benchmark == "nyu_depth":
        raise UserError("--masks: nyu_depth is single-frame depth, without the alignment the masks enter")
    if args.masks == "gt" and args.benchmark not in GT_MASK_BENCHMARKS:
        raise UserError(f"--masks gt: the {args.benchmark} benchmark has no ground-truth dynamic masks (those with "
                        f"them: {', '.join(GT_MASK_BENCHMARKS)}); give --masks DIR with DIR/<seq>/ mask files")
    if args.masks != "gt" and not Path(args.masks).is_dir():
        raise UserError(f"--masks {args.masks}: no such folder")


def _benchmark_items(args, out: Path, recon: _NetworkReconstructor):
    from monst3r_jax.cli import UserError
    from monst3r_jax.eval.benchmarks import BENCHMARKS, load_benchmark
    from monst3r_jax.eval.runner import EvalItem

    spec = BENCHMARKS[args.benchmark]
    kw = {}
    if args.benchmark in ("tum_pose", "bonn_pose", "bonn_depth"):
        kw["official_quat_quirk"] = args.official_quat_quirk
    run = {**spec["run"]}
    seqs = list(load_benchmark(args.benchmark, args.data, **kw))
    _check_seq(args, [s.name for s in seqs])
    for s in seqs:
        if args.seq and s.name not in args.seq:
            continue
        n = min(args.frames, len(s.images)) if args.frames else len(s.images)
        images = s.images[:n]
        gt_c2w = s.gt_c2w[:n] if spec["task"] == "pose" else None
        loader = None
        if spec["task"] in ("depth", "single_depth"):
            loader = (lambda s=s, n=n: s.load_gt_depth()[:n])
        protocols = {spec["depth"]["align"]: spec["depth"]} if loader is not None else None
        r = {**run, **s.extra}
        try:
            masks = _mask_files(args, s)
        except (ValueError, FileNotFoundError) as e:
            raise UserError(f"--masks {args.masks}: {e}") from None
        masks = masks[:n] if masks is not None else None
        yield EvalItem(s.name, out / s.name, gt_c2w, loader, protocols,
                       (lambda o=out / s.name, im=images, r=r, m=masks: recon(o, im, r, mask_files=m)),
                       _settings(args, frames=n, size=args.size, **r))


def _synthetic_comparison(args, out: Path, results: dict) -> str:
    from monst3r_jax.eval.runner import read_run_info
    from monst3r_jax.eval.table import load_official_synthetic, synthetic_row, write_synthetic_table

    ours = {n: synthetic_row(m, read_run_info(out / n)) for n, m in results.items()}
    official = {n: load_official_synthetic(args.data, n) for n in results}
    frames = {n: m.get("settings", {}).get("frames") for n, m in results.items()}
    note = ""
    short = sorted(n for n in results if official[n] and official[n].get("frames") not in (None, frames[n]))
    if short:
        note = (f"Ours on the first {', '.join(str(frames[n]) for n in short)} frames of {', '.join(short)}; "
                "the official rows are the full scenes (not comparable).")
    solver = args.solver or "lm"
    label = f"ours ({solver}" + (f", {args.niter} it)" if solver == "adam" else ")")
    return write_synthetic_table(out, ours, official, label=label, note=note)[0]


def run(args) -> int:
    from monst3r_jax.cli import UserError
    from monst3r_jax.eval.runner import evaluate_sequences
    from monst3r_jax.eval.table import write_table
    from monst3r_jax.flow.choice import check_flow_choice
    from monst3r_jax.outputs import check_writable_parent, refuse_overlap

    check_flow_choice(_flow(args), args.flow_weights)
    _check_masks(args)
    if args.benchmark == "synthetic" and _flow(args) != "dis":
        raise UserError("--benchmark synthetic aligns with DIS flow, as the official bench run did: drop --flow")
    out = Path(args.output)
    if not Path(args.data).is_dir():
        raise UserError(f"--data {args.data}: no such folder")
    refuse_overlap(out, [("--data", args.data)])
    check_writable_parent(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--output {out} exists and is not a folder")
    if args.benchmark == "synthetic":
        items = list(_synthetic_items(args, out))  # lists: a bad --seq fails before anything is written
    else:
        items = list(_benchmark_items(args, out, _NetworkReconstructor(args)))
    out.mkdir(parents=True, exist_ok=True)
    results = evaluate_sequences(items, out, overwrite=args.overwrite,
                                 error_log_dataset=ERROR_LOG_DATASET.get(args.benchmark))
    if not results:
        print("no sequences evaluated")
        return 1
    pose = {n: m["pose"] for n, m in results.items() if "pose" in m}
    if pose:
        print(write_table(out, args.benchmark, "pose", pose)[0])
    protos = sorted({k for m in results.values() for k in m.get("depth", {})})
    for proto in protos:
        depth = {n: m["depth"][proto] for n, m in results.items() if proto in m.get("depth", {})}
        print(write_table(out, args.benchmark, "depth", depth, stem=f"table_{args.benchmark}_depth_{proto}")[0])
    if args.benchmark == "synthetic":
        print(_synthetic_comparison(args, out, results))
    return 0
