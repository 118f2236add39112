"""The known-input flags of `reconstruct` and `align`: --focal / --intrinsics, --poses (held fixed)."""

from __future__ import annotations

import pathlib

import numpy as np

from monst3r_jax.commands.common import positive_float


def add_known_arguments(p, focal_size: str) -> None:
    """``focal_size``: which image size a focal in pixels refers to (the command's help)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--focal", type=positive_float, default=None,
                   help=f"known focal length in pixels at {focal_size}, held fixed")
    g.add_argument("--intrinsics", default=None,
                   help=f"known intrinsics file, one 3x3 K per line (9 values, as pred_intrinsics.txt) for every "
                        f"frame or one line for all, pixels at {focal_size}; the focal (fx+fy)/2 is held fixed, the "
                        f"principal point stays at the image centre")
    p.add_argument("--poses", default=None,
                   help="known camera-to-world poses, TUM text 't x y z qw qx qy qz' one line per frame (as "
                        "pred_traj.txt), held fixed (they set the world frame and scale)")
    p.add_argument("--poses-xyzw", action="store_true",
                   help="the --poses quaternions are scalar-last (standard TUM 't x y z qx qy qz qw')")


def check_known_arguments(args) -> None:
    """Files exist (before any work)."""
    from monst3r_jax.cli import UserError

    for flag, path in (("--intrinsics", args.intrinsics), ("--poses", args.poses)):
        if path is not None and not pathlib.Path(path).is_file():
            raise UserError(f"{flag} {path}: no such file")


def read_known(args, n: int, focal_scale: float = 1.0):
    """-> (focal (N,) pixels at the working size or None, c2w (N, 4, 4) or None), or a one-line UserError.
    ``focal_scale``: working size / the size the user's focal refers to."""
    from monst3r_jax.align.known import check_known
    from monst3r_jax.cli import UserError
    from monst3r_jax.io.trajectory_files import read_intrinsics, read_tum

    focal = c2w = None
    try:
        if args.focal is not None:
            focal = np.full(n, args.focal * focal_scale)
        if args.intrinsics is not None:
            K = read_intrinsics(args.intrinsics)
            if len(K) not in (1, n):
                raise ValueError(f"{len(K)} intrinsics for {n} frames (give one line, or one per frame)")
            if not np.isfinite(K).all():
                raise ValueError("non-finite values")
            focal = np.broadcast_to((K[:, 0, 0] + K[:, 1, 1]) / 2 * focal_scale, (n,))
        check_known(n, focal=focal)
    except ValueError as e:
        flag = "--focal" if args.focal is not None else "--intrinsics " + str(args.intrinsics)
        raise UserError(f"{flag}: {e}") from None
    if args.poses is not None:
        try:
            c2w, _ = read_tum(args.poses, "xyzw" if args.poses_xyzw else "wxyz")
            if len(c2w) != n:
                raise ValueError(f"{len(c2w)} poses for {n} frames")
            _, c2w = check_known(n, c2w=c2w)
        except ValueError as e:
            raise UserError(f"--poses {args.poses}: {e}") from None
    return focal, c2w


def frame_focal_scale(original_size: tuple[int, int], size: int) -> float:
    """Working-size pixels per original pixel of a frame (w, h) under the frames' resize rule (`images.crop_image`:
    the long side to ``size``, or for 224 to round(224 * aspect); the crop does not scale)."""
    w, h = original_size
    long_edge = round(size * max(w / h, h / w)) if size == 224 else size
    return long_edge / max(w, h)
