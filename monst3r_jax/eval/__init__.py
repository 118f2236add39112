"""Evaluation: depth and pose metrics (official protocols), benchmark readers, tables; the TUM / intrinsics file
functions of `monst3r_jax.io.trajectory_files` are re-exported here."""

from monst3r_jax.eval.depth import aggregate_depth_metrics, depth_metrics
from monst3r_jax.eval.pose import DegenerateAlignmentWarning, pose_metrics, umeyama_sim3
from monst3r_jax.eval.table import benchmark_table, write_table
from monst3r_jax.io.trajectory_files import (
    c2w_to_tum_rows,
    read_intrinsics,
    read_tum,
    tum_rows_to_c2w,
    write_intrinsics,
    write_tum,
)

__all__ = [
    "DegenerateAlignmentWarning",
    "aggregate_depth_metrics",
    "benchmark_table",
    "c2w_to_tum_rows",
    "depth_metrics",
    "pose_metrics",
    "read_intrinsics",
    "read_tum",
    "tum_rows_to_c2w",
    "umeyama_sim3",
    "write_intrinsics",
    "write_table",
    "write_tum",
]
