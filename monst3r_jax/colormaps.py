"""Colour maps for the report and the scene file without importing matplotlib (~0.45 s per process).

Each map is matplotlib's, sampled at 17 evenly spaced points (0..255 RGB) and interpolated linearly:
within 8 / 255 of the original everywhere (turbo; magma 4, viridis 6).
"""

from __future__ import annotations

import numpy as np

_ANCHORS = {
    "turbo": [[48, 18, 59], [64, 64, 162], [70, 107, 227], [66, 148, 255], [40, 188, 235], [24, 221, 194],
              [50, 242, 152], [109, 254, 98], [164, 252, 60], [205, 236, 52], [238, 207, 58], [253, 172, 52],
              [251, 126, 33], [235, 80, 14], [208, 47, 5], [169, 22, 1], [122, 4, 3]],
    "magma": [[0, 0, 4], [10, 8, 34], [29, 17, 71], [54, 16, 107], [81, 18, 124], [106, 28, 129], [131, 38, 129],
              [156, 46, 127], [183, 55, 121], [208, 65, 111], [231, 82, 99], [245, 107, 92], [252, 137, 97],
              [254, 167, 114], [254, 196, 136], [253, 226, 163], [252, 253, 191]],
    "viridis": [[68, 1, 84], [72, 24, 106], [71, 45, 123], [66, 64, 134], [59, 82, 139], [51, 99, 141],
                [44, 114, 142], [38, 130, 142], [33, 145, 140], [31, 160, 136], [40, 174, 128], [63, 188, 115],
                [94, 201, 98], [132, 212, 75], [173, 220, 48], [216, 226, 25], [253, 231, 37]],
}


def colormap(name: str, x) -> np.ndarray:
    """(..., 3) uint8 RGB of the map ``name`` at ``x`` in [0, 1] (clipped; NaN gives the low end)."""
    if name not in _ANCHORS:
        raise ValueError(f"unknown colour map {name!r}; choose from {', '.join(_ANCHORS)}")
    lut = np.asarray(_ANCHORS[name], np.float64)
    x = np.nan_to_num(np.clip(np.asarray(x, np.float64), 0.0, 1.0), nan=0.0)
    pos = np.linspace(0.0, 1.0, len(lut))
    return np.stack([np.interp(x, pos, lut[:, k]) for k in range(3)], -1).round().astype(np.uint8)


def normalise(img: np.ndarray, lo_pct: float = 1.0, hi_pct: float = 99.0) -> np.ndarray:
    """``img`` scaled to [0, 1] between its finite lo / hi percentiles (a constant image gives 0)."""
    img = np.asarray(img, np.float64)
    fin = img[np.isfinite(img)]
    if fin.size == 0:
        return np.zeros_like(img)
    lo, hi = np.percentile(fin, [lo_pct, hi_pct])
    return np.zeros_like(img) if hi <= lo else (img - lo) / (hi - lo)
