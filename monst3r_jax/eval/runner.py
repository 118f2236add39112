"""Evaluate reconstruction output folders (``pred_traj.txt`` + ``frame_XXXX.npy``) against ground truth,
one sequence at a time, resumably (a sequence whose ``metrics.json`` exists is not recomputed).

Output folder layout per sequence (PIPELINE §6): ``pred_traj.txt`` (t x y z qw qx qy qz, cam-to-world),
``frame_XXXX.npy`` (H,W) float32 z-depth. Metrics go to ``<seq_out>/metrics.json``; pose metrics also to
``<output>/<seq>_eval_metric.txt`` in the official format (parsed by the official ``process_directory``),
and a run can end with the official summary ``<output>/_error_log.txt`` (`write_error_log`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monst3r_jax.atomic import atomic_path, atomic_write_text
from monst3r_jax.eval.depth import depth_metrics
from monst3r_jax.eval.pose import pose_metrics
from monst3r_jax.io.trajectory_files import read_tum

METRICS_FILE = "metrics.json"
# the synthetic bench's depth protocols (bench README §4): s&s (lad2) and median scale, capped at 70 m
SYNTHETIC_DEPTH = {
    "lad2": dict(align="lad2", max_depth=70.0, post_clip_max=70.0),
    "median": dict(align="median", max_depth=70.0, post_clip_max=70.0),
}
_FRAME_RE = re.compile(r"frame_(\d+)\.npy$")


def protocol_flow(benchmark: str, flow: str | None, flow_weights) -> str:
    """The flow network a benchmark's run uses (PIPELINE §5.1 'sintel_ckpt'): ``flow`` when given; else, with
    ``flow_weights``, RAFT v1 for the Sintel benchmarks (the official eval loads ``raft-sintel.pth`` there) and
    SEA-RAFT for the others; DIS without weights."""
    if flow is not None:
        return flow
    if flow_weights is None:
        return "dis"
    return "raft" if benchmark.startswith("sintel") else "sea-raft"


def pred_depth_files(out_dir) -> list[Path]:
    out_dir = Path(out_dir)
    files = sorted(p for p in out_dir.glob("frame_*.npy") if _FRAME_RE.search(p.name))
    return sorted(files, key=lambda p: int(_FRAME_RE.search(p.name).group(1)))


def load_pred_depth(out_dir) -> np.ndarray:
    """(N,H,W) float32 predicted depth from ``frame_*.npy`` (numeric order)."""
    files = pred_depth_files(out_dir)
    if not files:
        raise FileNotFoundError(f"no predicted depth maps frame_*.npy in {out_dir}")
    maps = [np.load(p) for p in files]
    shapes = {m.shape for m in maps}
    if len(shapes) != 1 or maps[0].ndim != 2:
        raise ValueError(f"{out_dir}: frame_*.npy must all be (H,W) of one size, got {sorted(shapes)}")
    return np.stack(maps).astype(np.float32)


def load_pred_traj(out_dir) -> np.ndarray:
    """(N,4,4) camera-to-world from ``pred_traj.txt`` (scalar-first quaternions)."""
    c2w, _ = read_tum(Path(out_dir) / "pred_traj.txt", quat_order="wxyz")
    return c2w


def evaluate_output(out_dir, gt_c2w=None, gt_depth=None, depth_protocols: dict | None = None) -> dict:
    """Metrics of one output folder: {'pose': {...}} if gt_c2w given, {'depth': {name: {...}}} if gt_depth."""
    res: dict = {}
    if gt_c2w is not None:
        pred = load_pred_traj(out_dir)
        if len(pred) != len(gt_c2w):
            raise ValueError(f"{out_dir}/pred_traj.txt has {len(pred)} poses, ground truth has {len(gt_c2w)}")
        res["pose"] = pose_metrics(pred, gt_c2w)
    if gt_depth is not None:
        pred = load_pred_depth(out_dir)
        if len(pred) != len(gt_depth):
            raise ValueError(f"{out_dir}: {len(pred)} predicted depth maps, ground truth has {len(gt_depth)}")
        res["depth"] = {name: depth_metrics(pred, gt_depth, **kw) for name, kw in (depth_protocols or {}).items()}
    return res


def read_metrics(seq_out) -> dict | None:
    p = Path(seq_out) / METRICS_FILE
    return json.loads(p.read_text()) if p.is_file() else None


def write_metrics(seq_out, metrics: dict) -> None:
    atomic_write_text(Path(seq_out) / METRICS_FILE, json.dumps(metrics, indent=1, default=float) + "\n")


def has_predictions(seq_out, need_pose: bool, need_depth: bool) -> bool:
    seq_out = Path(seq_out)
    ok = True
    if need_pose:
        ok &= (seq_out / "pred_traj.txt").is_file()
    if need_depth:
        ok &= bool(pred_depth_files(seq_out))
    return ok


def load_eval_frames(paths, size: int = 512, crop: bool = True):
    """Benchmark frames as the official eval loads them -> `monst3r_jax.images.Frames`.

    crop=True is the demo's resize + centre crop; crop=False (``--no_crop``) resizes the long side the same
    way and then resizes (LANCZOS) to the multiple-of-16 size instead of cropping (square at 224), which
    keeps the whole field of view and changes the aspect ratio slightly.
    """
    import PIL.Image
    import PIL.ImageOps

    from monst3r_jax.images import Frames, InputError, _resize_long_side, load_frames

    paths = [Path(p) for p in paths]
    if crop:
        return load_frames(paths, size=size)
    out, sizes = [], []
    for p in paths:
        try:
            img = PIL.ImageOps.exif_transpose(PIL.Image.open(p)).convert("RGB")
        except (OSError, SyntaxError) as e:
            raise InputError(f"cannot read image {p}: {e}") from None
        w1, h1 = img.size
        sizes.append((w1, h1))
        img = _resize_long_side(img, round(size * max(w1 / h1, h1 / w1)) if size == 224 else size)
        cx, cy = img.size[0] // 2, img.size[1] // 2
        if size == 224:
            new = (2 * min(cx, cy),) * 2
        else:
            halfw = ((2 * cx) // 16) * 8
            # the official no-crop path crashes on square frames (float half height); use the crop's 3/4 rule
            halfh = 3 * halfw // 4 if img.size[0] == img.size[1] else ((2 * cy) // 16) * 8
            new = (2 * halfw, 2 * halfh)
        if min(new) < 16:
            raise InputError(f"image {p} ({w1}x{h1} px) is too small for size {size}")
        out.append(np.asarray(img.resize(new, PIL.Image.LANCZOS)))
    if len({a.shape for a in out}) > 1:
        raise InputError(f"frames of {paths[0].parent} have different sizes after resizing")
    if len(out) == 1:
        out, sizes, paths = out * 2, sizes * 2, paths * 2
    return Frames(images=np.stack(out), names=[str(p) for p in paths], original_sizes=sizes)


def synthetic_scenes(data_root) -> list[Path]:
    """Scene folders (with gt.npz) under the synthetic bench root (e.g. ../shared/bench/scenes)."""
    root = Path(data_root)
    if (root / "gt.npz").is_file():
        return [root]
    if not root.is_dir():
        raise FileNotFoundError(f"synthetic bench root not found: {root}")
    scenes = sorted(p for p in root.iterdir() if (p / "gt.npz").is_file())
    if not scenes:
        raise FileNotFoundError(f"no scene folders with gt.npz under {root}")
    return scenes


def load_synthetic_gt(scene_dir) -> tuple[np.ndarray, np.ndarray]:
    """(c2w (N,4,4) float64, depth (N,H,W) float32) of a synthetic bench scene (depth stored as float16)."""
    p = Path(scene_dir) / "gt.npz"
    if not p.is_file():
        raise FileNotFoundError(f"synthetic ground truth not found: {p}")
    with np.load(p) as g:
        for k in ("c2w", "depth"):
            if k not in g.files:
                raise ValueError(f"{p}: missing array {k!r}")
        return g["c2w"].astype(np.float64), g["depth"].astype(np.float32)


def load_synthetic_masks(scene_dir) -> np.ndarray:
    """(N,H,W) bool ground-truth dynamic masks of a synthetic bench scene (gt.npz 'dynamic_mask')."""
    p = Path(scene_dir) / "gt.npz"
    with np.load(p) as g:
        if "dynamic_mask" not in g.files:
            raise ValueError(f"{p}: missing array 'dynamic_mask' (needed by --masks gt)")
        return g["dynamic_mask"].astype(bool)


@dataclass
class EvalItem:
    """One sequence to evaluate.

    reconstruct: zero-argument callable writing the predictions into seq_out (None: they must exist).
    settings: what the predictions depend on (frames, solver, ...); stored in metrics.json, and a stored
    run with other settings is not reused.
    """

    name: str
    seq_out: Path
    gt_c2w: np.ndarray | None = None  # (N,4,4) camera-to-world
    depth_loader: Callable[[], np.ndarray] | None = None  # -> (N,H,W) GT depth
    depth_protocols: dict | None = None  # {name: depth_metrics kwargs}
    reconstruct: Callable[[], None] | None = None
    settings: dict = field(default_factory=dict)


def evaluate_sequences(items, output, overwrite: bool = False, log=print,
                       error_log_dataset: str | None = None) -> dict[str, dict]:
    """Resumable per-sequence loop over `EvalItem`s -> {name: metrics}.

    A sequence whose metrics.json exists (with the same settings) is skipped; one whose predictions are
    missing is reconstructed. Pose metrics also go to ``output/{seq}_eval_metric.txt`` (the official file).
    error_log_dataset: the official ``--eval_dataset`` name; when given, ``output/_error_log.txt`` (the
    official pose summary, see `format_error_log`) is written after the loop over every item of this run.
    """
    output = Path(output)
    results = {}
    for it in items:
        seq_out = Path(it.seq_out)
        cached = None if overwrite else read_metrics(seq_out)
        if cached is not None and cached.get("settings", {}) == _jsonable(it.settings):
            log(f"[{it.name}] metrics exist, skipping ({seq_out / METRICS_FILE})")
            metric_txt = output / f"{it.name}{EVAL_METRIC_SUFFIX}"
            if it.gt_c2w is not None and not metric_txt.is_file() and (seq_out / "pred_traj.txt").is_file():
                # finished before this file existed (or it was removed): the summary averages these files
                write_eval_metric_txt(metric_txt, it.name, load_pred_traj(seq_out), it.gt_c2w)
            results[it.name] = cached
            continue
        stale = cached is not None  # finished with other settings: the predictions are stale too
        need_pose = it.gt_c2w is not None or it.depth_loader is None  # no GT at all (DAVIS): still reconstruct
        have = has_predictions(seq_out, need_pose, it.depth_loader is not None)
        if it.reconstruct is not None and (stale or not have):
            log(f"[{it.name}] reconstructing into {seq_out}")
            it.reconstruct()
        elif not have:
            raise FileNotFoundError(f"[{it.name}] no predictions in {seq_out} and no reconstruction available")
        gt_depth = it.depth_loader() if it.depth_loader is not None else None
        m = evaluate_output(seq_out, it.gt_c2w, gt_depth, it.depth_protocols)
        m["sequence"] = it.name
        m["settings"] = _jsonable(it.settings)
        if it.gt_c2w is not None:
            write_eval_metric_txt(output / f"{it.name}{EVAL_METRIC_SUFFIX}", it.name, load_pred_traj(seq_out),
                                  it.gt_c2w)
        write_metrics(seq_out, m)
        results[it.name] = m
        log(f"[{it.name}] " + _summary(m))
    if error_log_dataset is not None and results:
        write_error_log(output, error_log_dataset, results)
    return results


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d, default=str))


# ----------------------------------------------------------------------------- official per-sequence file
# `{seq}_eval_metric.txt` as the official pose evaluation leaves it in the run folder: "Seq: <name> " and an
# empty line, then evo's printout (title lines, empty line, one "name<TAB>value" line per statistic, the names
# right-aligned to 10 characters, sorted, 6 decimals) of APE translation, RPE rotation (deg), RPE translation.
EVAL_METRIC_SUFFIX = "_eval_metric.txt"
_SIM3 = "(with Sim(3) Umeyama alignment)"
EVAL_METRIC_BLOCKS = (  # (key in the parsed dict, evo title lines)
    ("ate", ("APE w.r.t. translation part (m)", _SIM3)),
    ("rpe_rot", ("RPE w.r.t. rotation angle in degrees (deg)", "for delta = 1 (frames) using all pairs", _SIM3)),
    ("rpe_trans", ("RPE w.r.t. translation part (m)", "for delta = 1 (frames) using all pairs", _SIM3)),
)
STAT_NAMES = ("max", "mean", "median", "min", "rmse", "sse", "std")


def error_stats(err: np.ndarray) -> dict[str, float]:
    """evo's statistics of an error vector: rmse, mean, median, std (population), min, max, sse."""
    e = np.asarray(err, np.float64)
    return {"max": float(e.max()), "mean": float(e.mean()), "median": float(np.median(e)), "min": float(e.min()),
            "rmse": float(np.sqrt(np.mean(e**2))), "sse": float(np.sum(e**2)), "std": float(e.std())}


def pose_error_stats(pred_c2w: np.ndarray, gt_c2w: np.ndarray) -> dict[str, dict[str, float]]:
    """{'ate'|'rpe_rot'|'rpe_trans': error_stats} with the protocol of `pose_metrics` (Sim(3), delta 1)."""
    import warnings

    from monst3r_jax.eval.pose import DegenerateAlignmentWarning, align_trajectory, rpe_errors

    with warnings.catch_warnings():  # pose_metrics has already warned about a degenerate trajectory
        warnings.simplefilter("ignore", DegenerateAlignmentWarning)
        aligned, _, _ = align_trajectory(pred_c2w, gt_c2w)
    gt = np.asarray(gt_c2w, np.float64)
    ate = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=-1)
    et, er = rpe_errors(aligned, gt, 1)
    return {"ate": error_stats(ate), "rpe_rot": error_stats(er), "rpe_trans": error_stats(et)}


def format_eval_metric(seq: str, stats: dict[str, dict[str, float]]) -> str:
    text = f"Seq: {seq} \n\n"
    for key, title in EVAL_METRIC_BLOCKS:
        text += "\n".join(title) + "\n\n"
        text += "".join(f"{name:>10}\t{stats[key][name]:.6f}\n" for name in STAT_NAMES)
    return text


def write_eval_metric_txt(path, seq: str, pred_c2w: np.ndarray, gt_c2w: np.ndarray) -> None:
    atomic_write_text(path, format_eval_metric(seq, pose_error_stats(pred_c2w, gt_c2w)))


def read_eval_metric_txt(path) -> dict:
    """Parse an official (or our) ``{seq}_eval_metric.txt`` -> {'seq': str, 'ate'|'rpe_rot'|'rpe_trans': stats}."""
    path = Path(path)
    lines = path.read_text().splitlines()
    if not lines or not lines[0].startswith("Seq: "):
        raise ValueError(f"{path}: not an eval_metric file (first line must start with 'Seq: ')")
    out: dict = {"seq": lines[0][5:].strip()}
    key = None
    titles = {t[0]: k for k, t in EVAL_METRIC_BLOCKS}
    for line in lines[1:]:
        if line in titles:
            key = titles[line]
            out[key] = {}
            continue
        f = line.split("\t")
        if key is not None and len(f) == 2 and f[0].strip() in STAT_NAMES:
            out[key][f[0].strip()] = float(f[1])
    missing = [k for k, _ in EVAL_METRIC_BLOCKS if k not in out or "rmse" not in out[k]]
    if missing:
        raise ValueError(f"{path}: no rmse found for {missing}")
    return out


# ----------------------------------------------------------------------------- official run summary
# ``_error_log.txt`` as the official eval_pose leaves it in the run folder (pose_eval.py): per sequence
# "{dataset}-{seq:<16} | ATE: a, RPE trans: t, RPE rot: r" and then a, t, r on one line each (5 decimals;
# 0 for a sequence without GT), and at the end one "Average ATE: ..., Average RPE trans: ..., Average RPE
# rot: ..." line: the unweighted mean of the rmse values parsed back from the ``*_eval_metric.txt`` files
# (vo_eval.process_directory + calculate_averages, so the 6-decimal printed values; 0 when there are none).
# Differences, both for resumability: the official file is appended to on every run and averages every
# ``*_metric.txt`` under the folder; ours is rewritten with the sequences of this run (cached ones included).
ERROR_LOG = "_error_log.txt"
_LOG_LINE = re.compile(r"^(?P<dataset>.*?)-(?P<seq>.+?)\s* \| ATE: (?P<ate>\S+), RPE trans: (?P<rpe_trans>\S+), "
                       r"RPE rot: (?P<rpe_rot>\S+)$")
_AVG_LINE = re.compile(r"^Average ATE: (\S+), Average RPE trans: (\S+), Average RPE rot: (\S+)$")
POSE_KEYS = ("ate", "rpe_trans", "rpe_rot")


def format_error_log(dataset: str, per_seq: list[tuple[str, dict | None]], average: dict) -> str:
    """per_seq: [(seq, {'ate','rpe_trans','rpe_rot'} or None for no GT)] in run order; average: same keys."""
    text = ""
    for seq, p in per_seq:
        # no GT (DAVIS): "n/a" where the official file has 0.00000, which reads as a perfect score
        a, t, r = (_fmt5(None),) * 3 if p is None else (_fmt5(p[k]) for k in POSE_KEYS)
        text += f"{dataset}-{seq: <16} | ATE: {a}, RPE trans: {t}, RPE rot: {r}\n"
        text += f"{a}\n{t}\n{r}\n"
    a, t, r = (_fmt5(average[k]) for k in POSE_KEYS)
    return text + f"Average ATE: {a}, Average RPE trans: {t}, Average RPE rot: {r}\n"


def _fmt5(v) -> str:
    return "n/a" if v is None or v != v else f"{v:.5f}"


def _parse5(text: str) -> float:
    return float("nan") if text == "n/a" else float(text)


def error_log_average(metric_files) -> dict[str, float]:
    """Unweighted mean of the rmse values in ``*_eval_metric.txt`` files (NaN, written n/a, when none)."""
    parsed = [read_eval_metric_txt(f) for f in metric_files]
    if not parsed:
        return {k: float("nan") for k in POSE_KEYS}
    return {k: float(sum(p[k]["rmse"] for p in parsed) / len(parsed)) for k in POSE_KEYS}


def write_error_log(output, dataset: str, results: dict[str, dict]) -> Path:
    """``output/_error_log.txt`` of the sequences in `results` ({seq: metrics}, in run order)."""
    output = Path(output)
    per_seq = [(seq, m.get("pose")) for seq, m in results.items()]
    files = [output / f"{seq}{EVAL_METRIC_SUFFIX}" for seq, p in per_seq if p is not None]
    path = output / ERROR_LOG
    atomic_write_text(path, format_error_log(dataset, per_seq, error_log_average(f for f in files if f.is_file())))
    return path


def read_error_log(path) -> dict:
    """Parse ``_error_log.txt`` -> {'dataset': str, 'sequences': {seq: {ate, rpe_trans, rpe_rot}},
    'average': {ate, rpe_trans, rpe_rot}} (the last average line when the file holds several runs)."""
    path = Path(path)
    out: dict = {"dataset": None, "sequences": {}, "average": None}
    for line in path.read_text().splitlines():
        m = _LOG_LINE.match(line)
        if m:
            out["dataset"] = m["dataset"]
            out["sequences"][m["seq"]] = {k: _parse5(m[k]) for k in POSE_KEYS}
            continue
        m = _AVG_LINE.match(line)
        if m:
            out["average"] = dict(zip(POSE_KEYS, map(_parse5, m.groups()), strict=True))
    if out["average"] is None:
        raise ValueError(f"{path}: no 'Average ATE: ...' line (not an error log)")
    return out


def _summary(m: dict) -> str:
    parts = []
    if "pose" in m:
        p = m["pose"]
        parts.append(f"ATE {p['ate']:.4f} RPE t {p['rpe_trans']:.4f} RPE r {p['rpe_rot']:.3f}")
    for name, d in m.get("depth", {}).items():
        parts.append(f"{name}: AbsRel {d['abs_rel']:.4f} d1 {d['delta_1_25']:.4f}")
    return "; ".join(parts)


# ----------------------------------------------------------------------------- synthetic bench
RUN_FILE = "run.json"  # per-scene wall time / peak RSS / solver of our run


def export_script(data_root) -> Path:
    """The bench's ``tools/export_pairs.py`` next to the scenes folder (ROOT = bench/scenes or bench)."""
    root = Path(data_root).resolve()
    for cand in (root / "tools", root.parent / "tools", root.parent.parent / "tools"):
        if (cand / "export_pairs.py").is_file():
            return cand / "export_pairs.py"
    raise FileNotFoundError(f"synthetic bench: tools/export_pairs.py not found next to {root}")


def export_scene_pairs(scene_dir, out_npz, frames: int = 0, script=None) -> Path:
    """Saved-pairs file of a bench scene via ``export_pairs.py SCENE OUT [--frames N]`` (no --flow: the
    alignment computes its own DIS flow, as the official run did). Cached: an existing file is reused."""
    import subprocess
    import sys

    out_npz = Path(out_npz)
    if out_npz.is_file():
        return out_npz
    script = Path(script) if script else export_script(Path(scene_dir).parent)
    out_npz.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_npz, suffix=".npz") as tmp:  # .npz so np.savez keeps the name
        cmd = [sys.executable, str(script), str(scene_dir), str(tmp)] + (["--frames", str(frames)] if frames else [])
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            last = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["(no output)"]
            raise RuntimeError(f"{script} failed on {scene_dir} (exit {r.returncode}): {last[0]}")
    return out_npz


def align_pairs_to_folder(pairs_path, seq_out, solver: str = "lm", niter: int = 300, lm_iters: int | None = None,
                          progress: bool = False, dynamic_masks=None) -> dict:
    """`global_align` on a saved-pairs file -> official output folder in seq_out + ``run.json``
    (wall_s: load + alignment + writing, peak_rss_mb of this process so far, per-stage timings).
    ``dynamic_masks``: None (the self masks), or a callable ``(n_frames, (H, W)) -> (N, H, W) bool`` giving the
    masks used instead (ground truth or the user's: the official ``--use_gt_mask``)."""
    import time

    from monst3r_jax.align.api import global_align
    from monst3r_jax.align.config import AlignConfig
    from monst3r_jax.align.pairs_io import load_pairs
    from monst3r_jax.outputs import write_output_folder
    from monst3r_jax.utils import peak_rss_mb

    t0 = time.perf_counter()
    pairs = load_pairs(pairs_path)
    masks = None if dynamic_masks is None else dynamic_masks(pairs.n_frames, pairs.hw)
    res = global_align(pairs, AlignConfig(niter=niter), solver=solver, lm_iters=lm_iters, progress=progress,
                       dynamic_masks=masks)
    rec = res.to_reconstruction(pairs.images, {"pairs": pairs.n_edges, "solver": solver})
    write_output_folder(seq_out, rec, overwrite=True, glb=False, colmap=False, report=False)
    info = {"solver": solver, "niter": niter, "lm_iters": lm_iters, "frames": pairs.n_frames, "edges": pairs.n_edges,
            "wall_s": time.perf_counter() - t0, "peak_rss_mb": peak_rss_mb(),
            "timings_s": {k: float(v) for k, v in res.timings.items()},
            "focal_mean": float(np.mean(res.focals)), "objective": res.losses["total"]}
    atomic_write_text(Path(seq_out) / RUN_FILE, json.dumps(info, indent=1) + "\n")
    return info


def read_run_info(seq_out) -> dict:
    p = Path(seq_out) / RUN_FILE
    return json.loads(p.read_text()) if p.is_file() else {}
