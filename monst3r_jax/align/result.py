"""What the alignment returns (`AlignResult`) and what it can start from (`Preset`: frames of a previous output)."""

from __future__ import annotations

import dataclasses

import numpy as np

from monst3r_jax.reconstruction import Reconstruction


@dataclasses.dataclass
class AlignHistory:
    """``solutions``: the `solution.Solution` of every solve in order (the re-solve after the mask update
    last; per window in window mode); ``windows``: the plan's (start, opt_start, end) per window;
    ``window_params``: every window's solved parameters (window mode, ``keep_windows``)."""

    solutions: list
    windows: list
    window_params: list | None = None

    @property
    def stop(self) -> str:
        """The stop reason of the last solve (`solution.Stop`)."""
        return self.solutions[-1].stop if self.solutions else ""


@dataclasses.dataclass
class AlignResult:
    c2w: np.ndarray  # (N, 4, 4) camera-to-world
    focals: np.ndarray  # (N,)
    intrinsics: np.ndarray  # (N, 3, 3)
    depths: np.ndarray  # (N, H, W) z-depth
    dynamic_masks: np.ndarray  # (N, H, W) bool
    pts3d: np.ndarray  # (N, H, W, 3) world points
    conf: np.ndarray  # (N, H, W) per-frame max raw confidence (official im_conf), cleaned when `clean`
    init_conf: np.ndarray  # (N, H, W) same, never modified
    init_c2w: np.ndarray  # (N, 4, 4) after the MST init
    losses: dict  # final objective terms ('total' + terms, floats)
    timings: dict  # seconds per stage
    history: AlignHistory  # the solver's `Solution` of every solve, the windows
    init_dynamic_masks: np.ndarray | None = None  # (N, H, W) bool masks used by the solve (before the global update)
    sam2_masks: np.ndarray | None = None  # (N, H, W) bool SAM2-only masks when a mask_refiner ran (official output)

    def to_reconstruction(self, images: np.ndarray, meta: dict | None = None,
                          dynamic_masks: np.ndarray | None = None) -> Reconstruction:
        """The output record: ``images`` (N, H, W, 3) uint8 (the pairs' frames); ``meta`` first, then the
        stage times, the final objective and the last solve's stop reason; ``dynamic_masks`` instead of this
        result's (e.g. the SAM2-only masks of parity mode, `pipeline.output_masks`)."""
        m = {**(meta or {}), **{f"time {k} (s)": f"{v:.2f}" for k, v in self.timings.items()},
             "final objective": f"{self.losses['total']:.6g}", "solver stop": self.history.stop}
        return Reconstruction(images=images, c2w=self.c2w, intrinsics=self.intrinsics, depths=self.depths,
                              conf=self.conf, init_conf=self.init_conf,
                              dynamic_masks=self.dynamic_masks if dynamic_masks is None else dynamic_masks,
                              pts3d=self.pts3d, meta=m)


@dataclasses.dataclass(frozen=True)
class Preset:
    """Frames whose pose, depth and intrinsics are given and held (a previous output's last frames, which are
    the first frames of the new pairs): c2w (K, 4, 4), depths (K, H, W), intrinsics (K, 3, 3), images
    (K, H, W, 3) uint8 (checked against the pairs)."""

    c2w: np.ndarray
    depths: np.ndarray
    intrinsics: np.ndarray
    images: np.ndarray
    source: str = "preset"  # named in error messages

    @classmethod
    def from_reconstruction(cls, rec: Reconstruction, n: int, source: str = "preset") -> Preset:
        """The last ``n`` frames of ``rec``."""
        if n < 1:
            raise ValueError(f"{source}: a preset needs at least one frame, got {n}")
        if len(rec.c2w) < n:
            raise ValueError(f"{source}: {len(rec.c2w)} frames, the overlap needs at least {n}")
        return cls(c2w=np.asarray(rec.c2w[-n:], np.float64), depths=np.asarray(rec.depths[-n:]),
                   intrinsics=np.asarray(rec.intrinsics[-n:], np.float64), images=np.asarray(rec.images[-n:]),
                   source=source)

    @property
    def n(self) -> int:
        return len(self.c2w)

    @property
    def focal(self) -> float:
        """Mean of (fx + fy) / 2 (the shared focal the window solve holds)."""
        k = self.intrinsics
        return float(np.mean((k[:, 0, 0] + k[:, 1, 1]) / 2))
