"""Camera trajectory files: TUM rows, ``pred_traj.txt``, ``pred_intrinsics.txt``.

A TUM row is ``t x y z q q q q``: timestamp, camera position (camera-to-world translation) and the
camera-to-world rotation as a unit quaternion. The quaternion order differs between producers, so every
function here takes it explicitly:

* ``quat_order='wxyz'`` (scalar first): the official MonST3R ``pred_traj.txt`` (written through evo with
  ``str()`` floats, t = 0.0, 1.0, ...).
* ``quat_order='xyzw'`` (scalar last): the standard TUM RGB-D format (``groundtruth.txt`` of TUM / Bonn).

Reading a ``pred_traj.txt`` with a standard TUM reader (xyzw) silently gives wrong rotations.
All poses are camera-to-world 4x4 float64. Writes are atomic (temporary file + ``os.replace``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from monst3r_jax.atomic import atomic_write_text

QUAT_ORDERS = ("wxyz", "xyzw")


def rotmat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions, scalar last, scalar part >= 0 (float64).

    The float64 numpy twin of `geometry.rotation.rotmat_to_quat_xyzw` (JAX, float32 unless x64 is on, which
    would round the 17-digit TUM rows) for the file writers and the viewer, which run without JAX; and no
    scipy ``Rotation`` (~0.3 s to import in every run). Each matrix uses the best-conditioned of the four
    standard formulas: the one whose 4 |q_k|^2 (1 + trace, or 1 + 2 R_kk - trace) is largest, so no division
    is by a small number. Sign: scalar part >= 0 (the JAX one follows roma's convention instead)."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    d = np.diagonal(R, axis1=-2, axis2=-1)
    cand = np.stack([1 + 2 * d[..., 0] - tr, 1 + 2 * d[..., 1] - tr, 1 + 2 * d[..., 2] - tr, 1 + tr], -1)
    k = np.argmax(cand, -1)  # (...,) 0, 1, 2: x, y, z largest; 3: w largest
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300))  # 4 |q_k|
    r = lambda i, j: R[..., i, j]  # noqa: E731
    qx = np.stack([s / 4, (r(0, 1) + r(1, 0)) / s, (r(0, 2) + r(2, 0)) / s, (r(2, 1) - r(1, 2)) / s], -1)
    qy = np.stack([(r(0, 1) + r(1, 0)) / s, s / 4, (r(1, 2) + r(2, 1)) / s, (r(0, 2) - r(2, 0)) / s], -1)
    qz = np.stack([(r(0, 2) + r(2, 0)) / s, (r(1, 2) + r(2, 1)) / s, s / 4, (r(1, 0) - r(0, 1)) / s], -1)
    qw = np.stack([(r(2, 1) - r(1, 2)) / s, (r(0, 2) - r(2, 0)) / s, (r(1, 0) - r(0, 1)) / s, s / 4], -1)
    q = np.choose(k[..., None], [qx, qy, qz, qw])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0, -q, q)


def quat_xyzw_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions, scalar last (normalised here) -> (..., 3, 3) rotation matrices (float64); the
    numpy twin of `geometry.rotation.quat_xyzw_to_rotmat` (see `rotmat_to_quat_xyzw`)."""
    q = np.asarray(q, np.float64)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _check_order(quat_order: str) -> None:
    if quat_order not in QUAT_ORDERS:
        raise ValueError(f"quat_order must be one of {QUAT_ORDERS}, got {quat_order!r}")


def _check_c2w(c2w: np.ndarray, name: str = "c2w") -> np.ndarray:
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{name} must have shape (N,4,4) or (N,3,4), got {c2w.shape}")
    if not np.all(np.isfinite(c2w)):
        raise ValueError(f"{name} contains non-finite values")
    return c2w


def c2w_to_tum_rows(c2w: np.ndarray, quat_order: str = "wxyz") -> np.ndarray:
    """(N,4,4) camera-to-world -> (N,7) rows ``x y z q0 q1 q2 q3`` (quaternion in ``quat_order``).

    The quaternion sign is canonicalised to a non-negative scalar part (q and -q are the same rotation).
    """
    _check_order(quat_order)
    c2w = _check_c2w(c2w)
    xyzw = rotmat_to_quat_xyzw(c2w[:, :3, :3])  # (N,4) scalar last, scalar >= 0
    q = xyzw if quat_order == "xyzw" else xyzw[:, [3, 0, 1, 2]]
    return np.concatenate([c2w[:, :3, 3], q], axis=1)


def tum_rows_to_c2w(rows: np.ndarray, quat_order: str = "wxyz") -> np.ndarray:
    """(N,7) rows ``x y z q0 q1 q2 q3`` -> (N,4,4) camera-to-world; quaternions are normalised."""
    _check_order(quat_order)
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 7:
        raise ValueError(f"TUM rows must have shape (N,7) = x y z + quaternion, got {rows.shape}")
    q = rows[:, 3:]
    norm = np.linalg.norm(q, axis=1)
    if np.any(norm < 1e-12) or not np.all(np.isfinite(q)):
        raise ValueError("TUM rows contain a zero or non-finite quaternion")
    xyzw = q if quat_order == "xyzw" else q[:, [1, 2, 3, 0]]
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :3] = quat_xyzw_to_rotmat(xyzw)  # normalises
    out[:, :3, 3] = rows[:, :3]
    return out


def format_tum(c2w: np.ndarray, timestamps=None, quat_order: str = "wxyz") -> str:
    """The text of a TUM file: one ``t x y z q q q q`` line per pose, values as Python ``str(float)``."""
    rows = c2w_to_tum_rows(c2w, quat_order)
    if timestamps is None:
        timestamps = np.arange(len(rows), dtype=np.float64)
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if len(timestamps) != len(rows):
        raise ValueError(f"{len(timestamps)} timestamps for {len(rows)} poses")
    lines = [" ".join(str(float(v)) for v in (t, *r)) for t, r in zip(timestamps, rows)]
    return "".join(line + "\n" for line in lines)


def write_tum(path, c2w: np.ndarray, timestamps=None, quat_order: str = "wxyz") -> None:
    """Write a TUM trajectory (default: the official ``pred_traj.txt`` convention, wxyz, t = 0,1,...)."""
    atomic_write_text(path, format_tum(c2w, timestamps, quat_order))


def read_tum_rows(path) -> np.ndarray:
    """(N,8) float64 rows of a TUM-like text file (comments '#', blank lines, commas/tabs allowed)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path}")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.replace(",", " ").replace("\t", " ").strip()
        if not line or line.startswith("#"):
            continue
        vals = line.split()
        if len(vals) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 values (t x y z + quaternion), got {len(vals)}")
        try:
            rows.append([float(v) for v in vals])
        except ValueError as e:
            raise ValueError(f"{path}:{lineno}: {e}") from None
    if not rows:
        raise ValueError(f"no poses in trajectory file {path}")
    return np.asarray(rows, dtype=np.float64)


def read_tum(path, quat_order: str = "wxyz") -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (c2w (N,4,4) float64, timestamps (N,) float64).

    ``quat_order`` must be given for the file at hand: 'wxyz' for ``pred_traj.txt``, 'xyzw' for TUM/Bonn GT.
    """
    rows = read_tum_rows(path)
    try:
        c2w = tum_rows_to_c2w(rows[:, 1:], quat_order)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return c2w, rows[:, 0].copy()


def write_intrinsics(path, K: np.ndarray) -> None:
    """Write (N,3,3) intrinsics as N rows of 9 '%.6f' values (the official ``pred_intrinsics.txt``)."""
    K = np.asarray(K, dtype=np.float64)
    if K.ndim != 3 or K.shape[1:] != (3, 3):
        raise ValueError(f"intrinsics must have shape (N,3,3), got {K.shape}")
    text = "".join(" ".join(f"{v:.6f}" for v in k.reshape(9)) + "\n" for k in K)
    atomic_write_text(path, text)


def read_intrinsics(path) -> np.ndarray:
    """Read ``pred_intrinsics.txt`` -> (N,3,3) float64."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"intrinsics file not found: {path}")
    data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if data.shape[1] != 9:
        raise ValueError(f"{path}: expected 9 values per row (flattened 3x3), got {data.shape[1]}")
    return data.reshape(-1, 3, 3)
