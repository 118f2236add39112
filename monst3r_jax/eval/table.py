"""Per-sequence metrics -> benchmark tables (Markdown + JSON), laid out like the MonST3R paper tables,
with the paper's MonST3R numbers alongside.

Pose tables: ATE / RPE trans / RPE rot (deg), benchmark value = unweighted mean over sequences (as the
official ``calculate_averages``). Depth tables: Abs Rel / delta < 1.25 (plus the other metrics in JSON),
benchmark value = valid-pixel weighted mean (as ``depth_metric.ipynb``). delta is shown in percent, as in
the paper.

Paper numbers (MonST3R, arXiv 2410.03825, video depth Table 2 / pose Table 3 / single-frame depth table).
They were collected from several secondary copies of the tables that agree with each other; where
no two sources agreed the value is ``None`` ('n/a').
"""

from __future__ import annotations

import json
import math

import numpy as np

from monst3r_jax.atomic import atomic_write_text
from monst3r_jax.eval.depth import METRIC_KEYS, aggregate_depth_metrics

PAPER_MONST3R: dict[str, dict[str, float | None]] = {
    "sintel_depth": {"abs_rel": 0.335, "delta_1_25": 0.585},
    "bonn_depth": {"abs_rel": 0.063, "delta_1_25": 0.964},
    "kitti_depth": {"abs_rel": 0.104, "delta_1_25": 0.895},
    "nyu_depth": {"abs_rel": 0.102, "delta_1_25": 0.880},
    "sintel_pose": {"ate": 0.108, "rpe_trans": 0.042, "rpe_rot": 0.732},
    "tum_pose": {"ate": 0.063, "rpe_trans": None, "rpe_rot": 1.217},
    "scannet_pose": {"ate": 0.068, "rpe_trans": None, "rpe_rot": None},
}

POSE_COLS = (("ate", "ATE ↓"), ("rpe_trans", "RPE trans ↓"), ("rpe_rot", "RPE rot (deg) ↓"))
DEPTH_COLS = (("abs_rel", "Abs Rel ↓"), ("delta_1_25", "δ<1.25 (%) ↑"))


def _fmt(v, key: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if key.startswith("delta"):
        return f"{100.0 * v:.1f}"
    return f"{v:.3f}" if key in ("abs_rel", "ate", "rpe_trans", "rpe_rot") else f"{v:.4g}"


def aggregate_pose_metrics(per_seq: list[dict]) -> dict:
    """Unweighted mean over sequences of ate, rpe_trans, rpe_rot."""
    if not per_seq:
        raise ValueError("aggregate_pose_metrics: no sequences")
    return {k: float(np.mean([m[k] for m in per_seq])) for k, _ in POSE_COLS}


def benchmark_table(benchmark: str, kind: str, per_seq: dict[str, dict], paper=None) -> tuple[str, dict]:
    """Build (markdown, json-able dict) for one benchmark.

    kind: 'pose' (per_seq values have ate/rpe_trans/rpe_rot) or 'depth' (values are depth_metrics dicts).
    paper: the paper's numbers for this benchmark (default: PAPER_MONST3R.get(benchmark)).
    """
    if kind not in ("pose", "depth"):
        raise ValueError(f"table kind must be 'pose' or 'depth', got {kind!r}")
    if not per_seq:
        raise ValueError(f"{benchmark}: no per-sequence metrics to tabulate")
    paper = PAPER_MONST3R.get(benchmark, {}) if paper is None else paper
    names = sorted(per_seq)
    rows = [per_seq[n] for n in names]
    if kind == "pose":
        cols, agg = POSE_COLS, aggregate_pose_metrics(rows)
    else:
        cols, agg = DEPTH_COLS, aggregate_depth_metrics(rows)
    head = "| sequence | " + " | ".join(h for _, h in cols) + " |"
    lines = [f"### {benchmark}", "", head, "|" + "---|" * (len(cols) + 1)]
    for n, m in zip(names, rows):
        lines.append(f"| {n} | " + " | ".join(_fmt(m.get(k), k) for k, _ in cols) + " |")
    lines.append("| **mean (ours)** | " + " | ".join(f"**{_fmt(agg.get(k), k)}**" for k, _ in cols) + " |")
    lines.append("| MonST3R (paper) | " + " | ".join(_fmt(paper.get(k), k) for k, _ in cols) + " |")
    note = "unweighted mean over sequences" if kind == "pose" else "valid-pixel weighted mean over sequences"
    lines += ["", f"{len(names)} sequences; mean = {note}."]
    keys = [k for k, _ in POSE_COLS] if kind == "pose" else list(METRIC_KEYS) + ["valid_pixels"]
    js = {
        "benchmark": benchmark,
        "kind": kind,
        "sequences": {n: {k: m.get(k) for k in keys if k in m} for n, m in zip(names, rows)},
        "mean": agg,
        "paper_monst3r": paper,
    }
    return "\n".join(lines) + "\n", js


def write_table(out_dir, benchmark: str, kind: str, per_seq: dict[str, dict], stem: str | None = None):
    """Write ``<stem>.md`` and ``<stem>.json`` (stem defaults to ``table_<benchmark>_<kind>``)."""
    from pathlib import Path

    md, js = benchmark_table(benchmark, kind, per_seq)
    stem = stem or f"table_{benchmark}_{kind}"
    out = Path(out_dir)
    atomic_write_text(out / f"{stem}.md", md)
    atomic_write_text(out / f"{stem}.json", json.dumps(js, indent=1, default=float) + "\n")
    return md, js


# ----------------------------------------------------------------------------- synthetic bench: ours vs official
SYNTH_COLS = (("ate", "ATE ↓", "{:.4f}"), ("rpe_trans", "RPE t ↓", "{:.4f}"), ("rpe_rot", "RPE r (deg) ↓", "{:.3f}"),
              ("abs_rel_ss", "AbsRel s&s ↓", "{:.4f}"), ("abs_rel_s", "AbsRel s ↓", "{:.4f}"),
              ("wall_s", "wall s", "{:.1f}"), ("peak_rss_mb", "peak RSS MB", "{:.0f}"))


def synthetic_row(metrics: dict, run: dict) -> dict:
    """One scene of our run: metrics.json (pose + depth lad2/median) and run.json -> SYNTH_COLS values."""
    p, d = metrics.get("pose", {}), metrics.get("depth", {})
    return {"ate": p.get("ate"), "rpe_trans": p.get("rpe_trans"), "rpe_rot": p.get("rpe_rot"),
            "abs_rel_ss": d.get("lad2", {}).get("abs_rel"), "abs_rel_s": d.get("median", {}).get("abs_rel"),
            "wall_s": run.get("wall_s"), "peak_rss_mb": run.get("peak_rss_mb")}


def load_official_synthetic(scenes_root, scene: str) -> dict | None:
    """The official optimiser's final result on a bench scene (demo settings, flow on: run 'full'), from
    ``results_summary.json`` (metrics, peak RSS) and ``scenes/<scene>/official/full.json`` (process wall
    time); None if the bench has no official run of that scene."""
    from pathlib import Path

    root = Path(scenes_root)
    summary = next((p for p in (root / "results_summary.json", root.parent / "results_summary.json") if p.is_file()),
                   None)
    row = None
    if summary is not None:
        row = next((r for r in json.loads(summary.read_text())
                    if r.get("scene") == scene and r.get("run") == "full" and r.get("state") == "final"), None)
    full = root / scene / "official" / "full.json"
    if row is None and not full.is_file():
        return None
    out = dict.fromkeys(k for k, _, _ in SYNTH_COLS)
    if row is not None:
        out.update(ate=row["ATE"], rpe_trans=row["RPE_t"], rpe_rot=row["RPE_r"], abs_rel_ss=row["AbsRel_ss"],
                   abs_rel_s=row["AbsRel_s"], peak_rss_mb=row.get("peak_rss_mb"))
    if full.is_file():
        js = json.loads(full.read_text())
        fin = js.get("metrics", {}).get("final", {})
        if row is None and fin:
            dep = fin.get("depth", {})
            out.update(ate=fin["pose"]["ATE"], rpe_trans=fin["pose"]["RPE_trans"], rpe_rot=fin["pose"]["RPE_rot_deg"],
                       abs_rel_ss=dep.get("scale_shift_lad2", {}).get("Abs Rel"),
                       abs_rel_s=dep.get("scale_median", {}).get("Abs Rel"))
        out["wall_s"] = js.get("process", {}).get("wall_s")
        out["peak_rss_mb"] = out["peak_rss_mb"] or js.get("process", {}).get("peak_rss_mb")
        out["frames"] = js.get("N")
    return out


def synthetic_table(ours: dict[str, dict], official: dict[str, dict | None], label: str = "ours",
                    note: str = "") -> tuple[str, dict]:
    """(markdown, json) with one 'ours' row and one 'official' row per scene (SYNTH_COLS)."""
    if not ours:
        raise ValueError("synthetic_table: no scenes")

    def cells(v: dict | None) -> str:
        return " | ".join("n/a" if v is None or v.get(k) is None else fmt.format(v[k]) for k, _, fmt in SYNTH_COLS)

    lines = ["### synthetic bench: ours vs official", "",
             "| scene | run | " + " | ".join(h for _, h, _ in SYNTH_COLS) + " |", "|" + "---|" * (len(SYNTH_COLS) + 2)]
    for scene in sorted(ours):
        lines.append(f"| {scene} | {label} | {cells(ours[scene])} |")
        lines.append(f"| {scene} | official (Adam 300) | {cells(official.get(scene))} |")
    lines += ["", "ATE / RPE t in metres after Sim(3) Umeyama; AbsRel s&s = per-sequence scale & shift (lad2), "
              "s = median scale, 70 m cap; wall s = alignment incl. flow and masks (official: whole process); "
              "peak RSS = process maximum so far." + (f" {note}" if note else "")]
    js = {"ours_label": label, "ours": {s: ours[s] for s in sorted(ours)},
          "official": {s: official.get(s) for s in sorted(ours)}, "note": note}
    return "\n".join(lines) + "\n", js


def write_synthetic_table(out_dir, ours, official, label="ours", note="", stem="table_synthetic_vs_official"):
    from pathlib import Path

    md, js = synthetic_table(ours, official, label, note)
    atomic_write_text(Path(out_dir) / f"{stem}.md", md)
    atomic_write_text(Path(out_dir) / f"{stem}.json", json.dumps(js, indent=1, default=float) + "\n")
    return md, js
