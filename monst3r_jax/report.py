"""A static `report.html` beside the outputs (no server needed): the trajectory and a strip of frames.

* ``report_trajectory.svg``: camera positions seen from above (x right, z up, equal scale), the path in
  grey, one dot per frame coloured by index (viridis) and each camera's forward axis as a short line.
* ``report_frames.png``: a few evenly spaced frames in rows RGB, depth (turbo), dynamic-mask overlay (red)
  and log confidence (magma), each image scaled between its 1st and 99th percentile.

Drawn with numpy, PIL and plain SVG text: matplotlib is not imported (it cost ~0.45 s in every run).
"""

from __future__ import annotations

import html
import pathlib

import numpy as np
import PIL.Image
import PIL.ImageDraw

from monst3r_jax.colormaps import colormap, normalise

_ROWS = ("RGB", "Depth", "Dynamic mask", "log confidence")


def _strip_indices(n: int, k: int = 6) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(int))


def trajectory_svg(c2w: np.ndarray, size: int = 420, margin: int = 30) -> str:
    """SVG text of the top view (x-z plane) of the camera-to-world poses ``c2w`` (N, 4, 4)."""
    pos = np.asarray(c2w, np.float64)[:, :3, 3][:, [0, 2]]  # (N, 2) x, z
    fwd = np.asarray(c2w, np.float64)[:, :3, 2][:, [0, 2]]
    lo, hi = pos.min(0), pos.max(0)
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
    parts = [f"<svg xmlns='http://www.w3.org/2000/svg' width='{size}' height='{size}' viewBox='0 0 {size} {size}'>",
             f"<rect width='{size}' height='{size}' fill='white'/>",
             f"<text x='{size / 2}' y='16' text-anchor='middle' font-size='13' font-family='sans-serif'>"
             "camera trajectory (top view)</text>",
             f"<text x='{size / 2}' y='{size - 6}' text-anchor='middle' font-size='11'>x</text>",
             f"<text x='8' y='{size / 2}' font-size='11'>z</text>",
             "<polyline fill='none' stroke='#999' stroke-width='1' points='"
             + " ".join(f"{x:.1f},{y:.1f}" for x, y in zip(px, py)) + "'/>"]
    for i in range(n):
        parts.append(f"<line x1='{px[i]:.1f}' y1='{py[i]:.1f}' x2='{ax[i]:.1f}' y2='{ay[i]:.1f}' "
                     "stroke='#ff7f0e' stroke-width='1.5'/>")
    for i in range(n):
        r, g, b = (int(c) for c in colors[i])
        parts.append(f"<circle class='cam' data-frame='{i}' cx='{px[i]:.2f}' cy='{py[i]:.2f}' r='3.5' "
                     f"fill='rgb({r},{g},{b})'><title>frame {i}</title></circle>")
    parts.append("</svg>")
    return "\n".join(parts)


def frames_mosaic(rec, idx, max_width: int = 256) -> np.ndarray:
    """(H', W', 3) uint8 grid: rows `_ROWS`, columns the frames ``idx``, with a label column and a header."""
    n, h, w = rec.depths.shape
    step = max(1, int(np.ceil(w / max_width)))  # plain subsampling keeps each tile's pixels exact
    logc = np.log(np.maximum(rec.conf, 1.0))  # cleaned pixels (conf 0) shown as 0, not -inf

    def tile(row: str, i: int) -> np.ndarray:
        if row == "RGB":
            t = rec.images[i]
        elif row == "Depth":
            t = colormap("turbo", normalise(rec.depths[i]))
        elif row == "Dynamic mask":
            t = _overlay(rec.images[i], rec.dynamic_masks[i])
        else:
            t = colormap("magma", normalise(logc[i]))
        return np.asarray(t, np.uint8)[::step, ::step]

    th, tw = tile("RGB", 0).shape[:2]
    label_w, head_h, gap = 110, 18, 4
    out = np.full((head_h + len(_ROWS) * (th + gap), label_w + len(idx) * (tw + gap), 3), 255, np.uint8)
    for r, row in enumerate(_ROWS):
        for c, i in enumerate(idx):
            y, x = head_h + r * (th + gap), label_w + c * (tw + gap)
            out[y:y + th, x:x + tw] = tile(row, i)
    img = PIL.Image.fromarray(out)
    draw = PIL.ImageDraw.Draw(img)
    for c, i in enumerate(idx):
        draw.text((label_w + c * (tw + gap) + 2, 3), f"frame {i}", fill=(0, 0, 0))
    for r, row in enumerate(_ROWS):
        draw.text((4, head_h + r * (th + gap) + th // 2 - 5), row, fill=(0, 0, 0))
    return np.asarray(img)


def write_report(folder: str | pathlib.Path, rec, meta: dict | None = None) -> pathlib.Path:
    """Write report.html, report_trajectory.svg and report_frames.png into `folder` for a `Reconstruction`."""
    folder = pathlib.Path(folder)
    n = len(rec.c2w)
    (folder / "report_trajectory.svg").write_text(trajectory_svg(rec.c2w))
    PIL.Image.fromarray(frames_mosaic(rec, _strip_indices(n))).save(folder / "report_frames.png")
    pngs = [("Trajectory", "report_trajectory.svg"), ("Frames", "report_frames.png")]

    meta = dict(meta or {})
    focal = rec.intrinsics[:, 0, 0]
    meta.setdefault("frames", n)
    meta.setdefault("resolution (H x W)", f"{rec.depths.shape[1]} x {rec.depths.shape[2]}")
    meta.setdefault("focal (px)", f"{focal.mean():.2f} (min {focal.min():.2f}, max {focal.max():.2f})")
    meta.setdefault("dynamic pixels", f"{100 * rec.dynamic_masks.mean():.1f} %")
    table = "\n".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>" for k, v in meta.items())
    imgs = "\n".join(f"<h2>{t}</h2><img src='{p}' alt='{t}'>" for t, p in pngs)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>monst3r-jax report</title>"
            f"<style>body{{font-family:sans-serif;margin:2em}}td{{padding:2px 10px}}img{{max-width:100%}}</style>"
            f"</head><body><h1>monst3r-jax reconstruction</h1><table>{table}</table>{imgs}</body></html>")
    path = folder / "report.html"
    path.write_text(page)
    return path


def _overlay(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = rgb.astype(np.float32).copy()
    out[mask] = 0.5 * out[mask] + 0.5 * np.array([255.0, 0.0, 0.0])
    return out.astype(np.uint8)
