"""A static `report.html` beside the outputs (no server needed): the trajectory and a strip of frames.

* ``report_trajectory.svg``: camera positions seen from above (x right, z up, equal scale, a scale bar in
  scene units), the path in grey, one dot per frame coloured by index (viridis), each camera's forward axis
  as a short line, and the ground truth (Sim(3)-aligned to the estimate, dashed) when it is known.
* ``report_frames.png``: a few evenly spaced frames in rows RGB, depth (turbo), dynamic-mask overlay (red)
  and log confidence (magma); each map row shares one scale (the 1st-99th percentile of the frames shown),
  drawn as a colour bar with its end values at the row's right.
* ``report.html``: the run's metadata (input, weights, command, date, stage times, ...), a warnings panel
  (the health checks, monst3r_jax.health) and the two images.

Drawn with numpy, PIL and plain SVG text: matplotlib is not imported (it cost ~0.45 s in every run).
"""

from __future__ import annotations

import html
import pathlib

import numpy as np
import PIL.Image
import PIL.ImageDraw

from monst3r_jax.colormaps import colormap

_ROWS = ("RGB", "Depth", "Dynamic mask", "log confidence")


def _strip_indices(n: int, k: int = 6) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(int))


def _nice(x: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above ``x``."""
    if not np.isfinite(x) or x <= 0:
        return 1.0
    k = 10.0 ** np.floor(np.log10(x))
    return float(max(m * k for m in (1, 2, 5) if m * k <= x))


def _aligned_gt(c2w: np.ndarray, gt_c2w: np.ndarray) -> np.ndarray | None:
    """(N, 2) top-view GT positions mapped onto the estimate by Umeyama Sim(3) (None when degenerate)."""
    from monst3r_jax.eval.pose import umeyama_sim3

    est, gt = np.asarray(c2w, np.float64)[:, :3, 3], np.asarray(gt_c2w, np.float64)[:, :3, 3]
    if len(gt) != len(est) or not (np.isfinite(est).all() and np.isfinite(gt).all()):
        return None
    sim, degenerate = umeyama_sim3(gt, est)
    return None if degenerate else (sim.s * gt @ sim.R.T + sim.t)[:, [0, 2]]


def trajectory_svg(c2w: np.ndarray, size: int = 420, margin: int = 30, gt_c2w: np.ndarray | None = None) -> str:
    """SVG text of the top view (x-z plane) of the camera-to-world poses ``c2w`` (N, 4, 4); ``gt_c2w``
    (N, 4, 4), when given, is drawn dashed after a Sim(3) alignment onto the estimate."""
    c2w = np.nan_to_num(np.asarray(c2w, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    pos = c2w[:, :3, 3][:, [0, 2]]  # (N, 2) x, z
    fwd = c2w[:, :3, 2][:, [0, 2]]
    gt = _aligned_gt(c2w, gt_c2w) if gt_c2w is not None else None
    both = pos if gt is None else np.concatenate([pos, gt])
    lo, hi = both.min(0), both.max(0)
    span = float((hi - lo).max()) or 1.0
    scale = (size - 2 * margin) / span
    centre = (lo + hi) / 2

    def xy(p):  # world (x, z) -> svg (right, down): z up on the page
        return margin + (size - 2 * margin) / 2 + (p[..., 0] - centre[0]) * scale, \
            margin + (size - 2 * margin) / 2 - (p[..., 1] - centre[1]) * scale

    px, py = xy(pos)
    n = len(pos)
    colors = colormap("viridis", np.arange(n) / max(n - 1, 1))
    arrow = 0.12 * span * fwd / np.maximum(np.linalg.norm(fwd, axis=1, keepdims=True), 1e-12)
    ax, ay = xy(pos + arrow)
    bar = _nice(0.25 * span)
    parts = [f"<svg xmlns='http://www.w3.org/2000/svg' width='{size}' height='{size}' viewBox='0 0 {size} {size}'>",
             f"<rect width='{size}' height='{size}' fill='white'/>",
             f"<text x='{size / 2}' y='16' text-anchor='middle' font-size='13' font-family='sans-serif'>"
             "camera trajectory (top view)</text>",
             f"<text x='{size / 2}' y='{size - 6}' text-anchor='middle' font-size='11'>x</text>",
             f"<text x='8' y='{size / 2}' font-size='11'>z</text>",
             f"<line class='scalebar' x1='{size - margin - bar * scale:.2f}' y1='{size - 20}' x2='{size - margin}' "
             f"y2='{size - 20}' stroke='black' stroke-width='2'/>",
             f"<text x='{size - margin - bar * scale / 2:.2f}' y='{size - 24}' text-anchor='middle' font-size='10'>"
             f"{bar:g} (scene units)</text>"]
    if gt is not None:
        gx, gy = xy(gt)
        parts += ["<polyline class='gt' fill='none' stroke='#2ca02c' stroke-width='1.5' stroke-dasharray='4,3' "
                  "points='" + " ".join(f"{x:.1f},{y:.1f}" for x, y in zip(gx, gy)) + "'/>",
                  f"<text x='{margin}' y='{size - 24}' font-size='10' fill='#2ca02c'>- - ground truth "
                  "(Sim(3)-aligned)</text>"]
    parts.append("<polyline fill='none' stroke='#999' stroke-width='1' points='"
                 + " ".join(f"{x:.1f},{y:.1f}" for x, y in zip(px, py)) + "'/>")
    for i in range(n):
        parts.append(f"<line x1='{px[i]:.1f}' y1='{py[i]:.1f}' x2='{ax[i]:.1f}' y2='{ay[i]:.1f}' "
                     "stroke='#ff7f0e' stroke-width='1.5'/>")
    for i in range(n):
        r, g, b = (int(c) for c in colors[i])
        parts.append(f"<circle class='cam' data-frame='{i}' cx='{px[i]:.2f}' cy='{py[i]:.2f}' r='3.5' "
                     f"fill='rgb({r},{g},{b})'><title>frame {i}</title></circle>")
    parts.append("</svg>")
    return "\n".join(parts)


def row_range(maps: np.ndarray, lo_pct: float = 1.0, hi_pct: float = 99.0) -> tuple[float, float]:
    """The (lo, hi) one colour scale of a report row: percentiles of the finite values of ``maps``."""
    fin = np.asarray(maps, np.float64)
    fin = fin[np.isfinite(fin)]
    if fin.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(fin, [lo_pct, hi_pct])
    return float(lo), float(hi) if hi > lo else float(lo) + 1.0


def _scaled(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (np.asarray(x, np.float64) - lo) / (hi - lo)


def frames_mosaic(rec, idx, max_width: int = 256) -> np.ndarray:
    """(H', W', 3) uint8 grid: rows `_ROWS`, columns the frames ``idx``, with a label column, a header and a
    colour bar (with its end values) after each map row."""
    n, h, w = rec.depths.shape
    step = max(1, int(np.ceil(w / max_width)))  # plain subsampling keeps each tile's pixels exact
    logc = np.log(np.maximum(rec.conf, 1.0))  # cleaned pixels (conf 0) shown as 0, not -inf
    ranges = {"Depth": ("turbo", *row_range(rec.depths[idx])), "log confidence": ("magma", *row_range(logc[idx]))}

    def tile(row: str, i: int) -> np.ndarray:
        if row == "RGB":
            t = rec.images[i]
        elif row == "Depth":
            t = colormap("turbo", _scaled(rec.depths[i], *ranges[row][1:]))
        elif row == "Dynamic mask":
            t = _overlay(rec.images[i], rec.dynamic_masks[i])
        else:
            t = colormap("magma", _scaled(logc[i], *ranges[row][1:]))
        return np.asarray(t, np.uint8)[::step, ::step]

    th, tw = tile("RGB", 0).shape[:2]
    label_w, head_h, gap, bar_w, bar_text = 110, 18, 4, 12, 64
    x_bar = label_w + len(idx) * (tw + gap) + 2
    out = np.full((head_h + len(_ROWS) * (th + gap), x_bar + bar_w + bar_text, 3), 255, np.uint8)
    for r, row in enumerate(_ROWS):
        for c, i in enumerate(idx):
            y, x = head_h + r * (th + gap), label_w + c * (tw + gap)
            out[y:y + th, x:x + tw] = tile(row, i)
        if row in ranges:
            y = head_h + r * (th + gap)
            grad = colormap(ranges[row][0], np.linspace(1.0, 0.0, th))  # high values at the top
            out[y:y + th, x_bar:x_bar + bar_w] = grad[:, None, :]
    img = PIL.Image.fromarray(out)
    draw = PIL.ImageDraw.Draw(img)
    for c, i in enumerate(idx):
        draw.text((label_w + c * (tw + gap) + 2, 3), f"frame {i}", fill=(0, 0, 0))
    for r, row in enumerate(_ROWS):
        y = head_h + r * (th + gap)
        draw.text((4, y + th // 2 - 5), row, fill=(0, 0, 0))
        if row in ranges:
            _, lo, hi = ranges[row]
            draw.text((x_bar + bar_w + 3, y), f"{hi:.3g}", fill=(0, 0, 0))
            draw.text((x_bar + bar_w + 3, y + th - 11), f"{lo:.3g}", fill=(0, 0, 0))
    return np.asarray(img)


def warnings_html(warnings) -> str:
    """The warnings panel: the health checks' sentences, or a line saying none fired."""
    if not warnings:
        return "<div class='ok'>Health checks: no warnings.</div>"
    items = "".join(f"<li>{html.escape(str(w))}</li>" for w in warnings)
    return f"<div class='warn'><b>Warnings ({len(warnings)})</b><ul>{items}</ul></div>"


def write_report(folder: str | pathlib.Path, rec, meta: dict | None = None, gt_c2w=None) -> pathlib.Path:
    """Write report.html, report_trajectory.svg and report_frames.png into `folder` for a `Reconstruction`.

    meta: the table's rows (its 'warnings' list goes to the warnings panel); gt_c2w: (N, 4, 4) ground truth
    drawn in the trajectory plot."""
    folder = pathlib.Path(folder)
    n = len(rec.c2w)
    (folder / "report_trajectory.svg").write_text(trajectory_svg(rec.c2w, gt_c2w=gt_c2w))
    PIL.Image.fromarray(frames_mosaic(rec, _strip_indices(n))).save(folder / "report_frames.png")
    pngs = [("Trajectory", "report_trajectory.svg"), ("Frames", "report_frames.png")]

    meta = dict(meta or {})
    warnings = meta.pop("warnings", None) or []
    focal = rec.intrinsics[:, 0, 0]
    meta.setdefault("frames", n)
    meta.setdefault("resolution (H x W)", f"{rec.depths.shape[1]} x {rec.depths.shape[2]}")
    meta.setdefault("focal (px)", f"{focal.mean():.2f} (min {focal.min():.2f}, max {focal.max():.2f})")
    meta.setdefault("dynamic pixels", f"{100 * rec.dynamic_masks.mean():.1f} %")
    table = "\n".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>" for k, v in meta.items())
    imgs = "\n".join(f"<h2>{t}</h2><img src='{p}' alt='{t}'>" for t, p in pngs)
    style = ("body{font-family:sans-serif;margin:2em}td{padding:2px 10px}img{max-width:100%}"
             ".warn{background:#fff3cd;border:1px solid #e0b000;padding:.5em 1em;margin:1em 0}"
             ".ok{background:#e8f5e9;border:1px solid #7cb342;padding:.5em 1em;margin:1em 0}")
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>monst3r-jax report</title>"
            f"<style>{style}</style></head><body><h1>monst3r-jax reconstruction</h1>{warnings_html(warnings)}"
            f"<table>{table}</table>{imgs}</body></html>")
    path = folder / "report.html"
    path.write_text(page)
    return path


def _overlay(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = rgb.astype(np.float32).copy()
    out[mask] = 0.5 * out[mask] + 0.5 * np.array([255.0, 0.0, 0.0])
    return out.astype(np.uint8)
