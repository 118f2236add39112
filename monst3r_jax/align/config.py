"""`AlignConfig`: every knob of the global alignment, with the official demo values as defaults.

PIPELINE §5.1 (demo column) / bench README §4. Class defaults of the official optimiser differ
(translation_weight 0.1, flow start 0.15, flow threshold 50, cosine schedule, no temporal/flow term):
``AlignConfig.official_class_defaults()`` gives those.
"""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    # --- objective ---
    shared_focal: bool = True
    temporal_smoothing_weight: float = 0.01
    translation_weight: float = 1.0
    flow_loss_weight: float = 0.01
    flow_loss_start_epoch: float = 0.1  # fraction of niter (num_total_iter)
    flow_loss_thre: float = 25.0  # whole flow term dropped for one iteration above this (0 = never)
    pxl_thre: float = 50.0  # per-element smooth-L1 cut-off
    norm_pw_scale: bool = True  # pair scales renormalised to geometric mean 0.5 in every forward pass
    # --- solver ---
    # the solver object (`align.LMSolver`, `align.AdamSolver`, ...); None: Adam in parity mode, LM otherwise
    solver: object = None
    # --- Adam ---
    niter: int = 300
    schedule: str = "linear"  # 'linear' | 'cosine'
    lr: float = 0.01
    lr_min: float = 1e-3
    beta1: float = 0.9
    beta2: float = 0.9
    eps: float = 1e-8
    # --- init ---
    min_conf_thr: float = 3.0  # MST PnP mask (im_conf > thr)
    # --- memory ---
    chunk_size: int = 8  # edges per chunk inside the objective (bounds (E,H,W,.) intermediates)
    # drop compiled programs between stages when a persistent compilation cache can reload them
    # (jit.release_programs): a lower peak memory (`benchmarks/align_e2e.py`)
    release_programs: bool = True
    # --- window-wise mode (long videos, align/window.py; official demo defaults) ---
    window_wise: bool = False
    window_size: int = 100
    window_overlap_ratio: float = 0.5

    def __post_init__(self):
        if self.schedule not in ("linear", "cosine"):
            raise ValueError(f"AlignConfig.schedule must be 'linear' or 'cosine', got {self.schedule!r}")
        if self.chunk_size < 1:
            raise ValueError(f"AlignConfig.chunk_size must be >= 1, got {self.chunk_size}")
        if self.window_size < 2:
            raise ValueError(f"AlignConfig.window_size must be >= 2, got {self.window_size}")
        if not 0.0 <= self.window_overlap_ratio < 1.0:
            raise ValueError(f"AlignConfig.window_overlap_ratio must be in [0, 1), got {self.window_overlap_ratio}")
        if self.solver is not None and not isinstance(self.solver, str) and not hasattr(self.solver, "solve"):
            raise ValueError(f"AlignConfig.solver must be a solver object (LMSolver, AdamSolver, ...), a name or "
                             f"None, got {self.solver!r}")
        if self.niter < 0:
            raise ValueError(f"AlignConfig.niter must be >= 0, got {self.niter}")

    @property
    def flow_start_iter(self) -> int:
        """First iteration with the flow term: the official test is ``epoch >= niter * start`` (float64),
        i.e. the ceiling of that product for integer epochs."""
        return int(math.ceil(self.niter * self.flow_loss_start_epoch))

    def replace(self, **kw) -> AlignConfig:
        return dataclasses.replace(self, **kw)

    @classmethod
    def official_class_defaults(cls) -> AlignConfig:
        return cls(shared_focal=False, temporal_smoothing_weight=0.0, translation_weight=0.1,
                   flow_loss_weight=0.0, flow_loss_start_epoch=0.15, flow_loss_thre=50.0, schedule="cosine")


def lr_at(cfg: AlignConfig, it):
    """Learning rate of iteration ``it`` (0-based), t = it / niter (works on traced ``it``)."""
    t = it / cfg.niter
    if cfg.schedule == "linear":
        return cfg.lr + (cfg.lr_min - cfg.lr) * t
    import jax.numpy as jnp  # cosine: traced-friendly cos
    return cfg.lr_min + (cfg.lr - cfg.lr_min) * (1 + jnp.cos(jnp.pi * t)) / 2
