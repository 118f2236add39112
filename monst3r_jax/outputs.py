"""The official output folder (PIPELINE.md §6) plus PLY, one npz and a COLMAP text export.

Everything is written into a temporary sibling folder that is renamed into place at the end, so a
crash never leaves a half-written result. File names follow the official demo so that the
official viser visualizer and evo read them unchanged:

| file | content |
|---|---|
| pred_traj.txt | `t x y z qw qx qy qz` cam-to-world, scalar-first (``tum_standard=True``: scalar-last) |
| pred_intrinsics.txt | N rows of 9 '%.6f' values (row-major K) |
| frame_XXXX.npy / .png | float32 z-depth (H, W) / RGB |
| conf_{i}.npy, init_conf_{i}.npy | log of the (cleaned) confidence / of the initial confidence |
| dynamic_mask_{i}.png, enlarged_dynamic_mask_{i}.png | 0/255; the second dilated by a k x k box |
| scene.glb | points with init_conf > min_conf_thr (image colours) and camera cones |
| points.ply | all points with conf > min_conf_thr: xyz, rgb, label (0 static, 1 dynamic), conf |
| reconstruction.npz | every array above in one file |
| colmap/{cameras,images,points3D}.txt | static part as a COLMAP text model |
| report.html, report_trajectory.svg, report_frames.png | static report: trajectory top view, frame strips |
| monst3r_output.json | marker + metadata (version, date, command, input, weights, warnings, summary) |

``--overwrite`` replaces only a folder recognisably ours (`is_output_folder`): one with the marker, or one
holding nothing but the files above (an official demo folder, one from before the marker existed).
"""

from __future__ import annotations

import json
import os
import pathlib
import re
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import PIL.Image

from monst3r_jax.atomic import atomic_dir, refuse_non_empty, remove_stale_temporaries
from monst3r_jax.geometry.unproject import unproject_np
from monst3r_jax.io.trajectory_files import read_intrinsics, read_tum, rotmat_to_quat_xyzw, write_intrinsics, write_tum
from monst3r_jax.reconstruction import Reconstruction  # noqa: F401  (re-exported: outputs.Reconstruction)


def unproject_to_world(depths: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """(N,H,W) z-depth, (N,3,3), (N,4,4) cam-to-world -> (N,H,W,3) world points (`geometry.unproject`)."""
    return unproject_np(depths, K, c2w)


def savez_mixed(path: pathlib.Path, arrays: dict, stored=()) -> None:
    """An ``.npz`` (what ``np.load`` reads) whose members are deflated except those named in ``stored``.

    Why: zlib gains little on the float maps (room_orbit: depths 0.85, init_conf 0.85, pts3d 0.91 of their
    size) but took ~0.55 s of the ~0.8 s that ``np.savez_compressed`` spent on the file; images, cleaned
    confidences and masks still shrink to 0.69 / 0.23 / 0.01."""
    import zipfile

    with zipfile.ZipFile(path, "w", allowZip64=True) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED if name in stored else zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)


def _dilate(mask: np.ndarray, k: int) -> np.ndarray:
    import cv2

    return cv2.dilate(mask.astype(np.uint8) * 255, np.ones((k, k), np.uint8), iterations=1)


def _safe_log(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.log(np.asarray(x, np.float32))  # cleaned pixels (conf 0) give -inf, as the official


def write_ply(path: pathlib.Path, xyz: np.ndarray, rgb: np.ndarray, label: np.ndarray, conf: np.ndarray) -> None:
    """Binary little-endian PLY: float xyz, uchar rgb, uchar label, float conf."""
    n = len(xyz)
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                   ("label", "u1"), ("conf", "<f4")])
    rec = np.empty(n, dt)
    for i, c in enumerate("xyz"):
        rec[c] = xyz[:, i]
    for i, c in enumerate(("red", "green", "blue")):
        rec[c] = rgb[:, i]
    rec["label"], rec["conf"] = label, conf
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              "property uchar label\nproperty float conf\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


def write_colmap(folder: pathlib.Path, rec: Reconstruction, pts: np.ndarray, rgb: np.ndarray,
                 max_points: int = 200_000) -> None:
    """COLMAP text model. COLMAP puts pixel centres at +0.5, our integer grid at 0: cx, cy get +0.5."""
    folder.mkdir()
    n, h, w = rec.depths.shape
    with open(folder / "cameras.txt", "w") as f:
        f.write("# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]\n")
        for i, k in enumerate(rec.intrinsics):
            f.write(f"{i + 1} PINHOLE {w} {h} {k[0, 0]:.6f} {k[1, 1]:.6f} {k[0, 2] + 0.5:.6f} {k[1, 2] + 0.5:.6f}\n")
    w2c = np.linalg.inv(rec.c2w)
    q = rotmat_to_quat_xyzw(w2c[:, :3, :3])[:, [3, 0, 1, 2]]
    with open(folder / "images.txt", "w") as f:
        f.write("# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for i in range(n):
            vals = " ".join(f"{v:.9f}" for v in (*q[i], *w2c[i, :3, 3]))
            f.write(f"{i + 1} {vals} {i + 1} frame_{i:04d}.png\n\n")
    if len(pts) > max_points:
        sel = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
        pts, rgb = pts[np.sort(sel)], rgb[np.sort(sel)]
    with open(folder / "points3D.txt", "w") as f:
        f.write("# POINT3D_ID X Y Z R G B ERROR TRACK[]\n")
        # one % per block of rows (the C formatter, no per-row Python): 2.3x faster than a loop of f-strings;
        # blocks bound the Python objects alive at once (~1.3 MB per 1000 rows)
        for b0 in range(0, len(pts), 10_000):
            p, c = np.asarray(pts[b0:b0 + 10_000], np.float64), np.asarray(rgb[b0:b0 + 10_000])
            cols = [range(b0 + 1, b0 + len(p) + 1)] + [p[:, k].tolist() for k in range(3)]
            cols += [c[:, k].tolist() for k in range(3)]
            f.write(("%d %.6f %.6f %.6f %d %d %d 0\n" * len(p)) % tuple(v for row in zip(*cols) for v in row))


def camera_cone(c2w: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """(6, 3) vertices (apex, 4 base corners, base centre) and (8, 3) faces of a 4-sided cone in world
    coordinates: apex at the optical centre, base (radius size / 2) at ``size`` along the camera's +z."""
    ang = np.arange(4) * (np.pi / 2)
    local = np.concatenate([[[0.0, 0.0, 0.0]],
                            np.stack([0.5 * size * np.cos(ang), 0.5 * size * np.sin(ang), np.full(4, size)], 1),
                            [[0.0, 0.0, size]]])  # apex, base ring, base centre
    # counter-clockwise seen from outside: normals point out of the cone
    faces = np.array([[0, 1 + (k + 1) % 4, 1 + k] for k in range(4)] + [[5, 1 + k, 1 + (k + 1) % 4] for k in range(4)])
    return local @ c2w[:3, :3].T + c2w[:3, 3], faces


def glb_anchor(c2w0: np.ndarray) -> np.ndarray:
    """(4, 4) world -> GLB transform of the official demo, inv(c2w_0 diag(1, -1, -1) R_y(180 deg)): frame 0's
    camera at the origin, its x and y axes negated (a half turn about its viewing axis)."""
    rot_y = np.diag([-1.0, 1.0, -1.0, 1.0])
    return np.linalg.inv(c2w0 @ np.diag([1.0, -1.0, -1.0, 1.0]) @ rot_y)


def write_glb(path: pathlib.Path, rec: Reconstruction, pts: np.ndarray, rgb: np.ndarray, cam_size: float = 0.05):
    """Point cloud + one camera cone per frame (coloured along viridis by frame index), re-anchored at frame 0
    as the official demo does (`glb_anchor`)."""
    from monst3r_jax.colormaps import colormap
    from monst3r_jax.glb import write_glb as _write

    T = glb_anchor(np.asarray(rec.c2w[0], np.float64))
    colors = colormap("viridis", np.arange(len(rec.c2w)) / max(len(rec.c2w) - 1, 1))
    cones = [(*camera_cone(T @ c2w, cam_size), colors[i]) for i, c2w in enumerate(rec.c2w)]
    world = np.asarray(pts, np.float64) @ T[:3, :3].T + T[:3, 3]
    _write(path, points=[(world, np.asarray(rgb, np.uint8))] if len(world) else [], meshes=cones)


MARKER = "monst3r_output.json"
# every name an output folder of ours (or the official demo's, or an eval sequence folder) may hold
_OUR_NAMES = re.compile(r"^(pred_traj\.txt|pred_intrinsics\.txt|frame_\d+\.(npy|png)|(init_)?conf_\d+\.npy|"
                        r"(enlarged_)?dynamic_mask_\d+\.png|scene\.glb|points\.ply|reconstruction\.npz|colmap|"
                        r"report\.html|report_\w+\.(svg|png)|demo\.txt|metrics\.json|run\.json|"
                        + re.escape(MARKER) + r")$")


def is_output_folder(folder: str | os.PathLike) -> bool:
    """True when ``folder`` carries our marker file or holds only names an output folder has."""
    folder = pathlib.Path(folder)
    if (folder / MARKER).is_file():
        return True
    return all(_OUR_NAMES.match(p.name) for p in folder.iterdir())


def _within(a: pathlib.Path, b: pathlib.Path) -> bool:
    """a == b or a is inside b (both resolved)."""
    return a == b or b in a.parents


def refuse_overlap(out: str | os.PathLike, inputs, flag: str = "--output") -> None:
    """Raise ValueError when the output folder is an input folder, contains one, or lies inside one.

    inputs: (flag, path) pairs; a folder input (image folder, dataset root) is guarded both ways, a file
    input (video, pairs file) only against an output that would hold it."""
    o = pathlib.Path(out).resolve()
    for name, p in inputs:
        if p is None or not pathlib.Path(p).exists():
            continue
        p = pathlib.Path(p).resolve()
        if p.is_dir() and _within(o, p):
            raise ValueError(f"{flag} {out} is {'the' if o == p else 'inside the'} {name} folder {p}; "
                             "choose an output folder outside the input")
        if _within(p, o) and o != p:
            raise ValueError(f"{flag} {out} contains the {name} {p}; choose an output folder outside the input")


def check_writable_parent(out: str | os.PathLike, flag: str = "--output") -> None:
    """Raise ValueError when ``out`` cannot be created: its nearest existing ancestor is a file or is not
    writable. Checked before the work, so the run does not fail after the computation."""
    out = pathlib.Path(out).absolute()
    anc = out if out.exists() else out.parent
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise ValueError(f"{flag} {out}: {anc} is a file, not a folder")
    target = anc if anc != out else out.parent
    if not os.access(target, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {out}: folder {target} is not writable")
    # access() answers for the permission bits only: root passes them, and read-only mounts, ACLs or a folder
    # like /proc/self refuse a new entry anyway; a folder created and removed at once is the real test
    # (named as `atomic_dir`'s temporaries, so one left by a kill here is removed by the next run)
    probe = target / f".{out.name}.tmp-{os.getpid()}-probe"
    try:
        probe.mkdir()
    except FileExistsError:
        pass
    except OSError as e:
        raise ValueError(f"{flag} {out}: folder {target} is not writable ({e.strerror or e})") from None
    else:
        probe.rmdir()


def check_output_folder(out: str | os.PathLike, overwrite: bool = False, inputs=(), flag: str = "--output") -> None:
    """Raise (FileExistsError / ValueError, one line naming ``flag``) before any work when ``out`` cannot be
    written: a file, a non-empty folder without ``overwrite``, with ``overwrite`` a folder that is not one
    of our outputs (`is_output_folder`: its files are never deleted), an output overlapping one of
    ``inputs`` ((name, path) pairs, see `refuse_overlap`), or an unwritable / file parent."""
    out = pathlib.Path(out)
    refuse_overlap(out, inputs, flag)
    check_writable_parent(out, flag)
    remove_stale_temporaries(out)
    refuse_non_empty(out, overwrite, hint="use --overwrite to replace it")
    if overwrite and out.is_dir() and any(out.iterdir()) and not is_output_folder(out):
        other = sorted(p.name for p in out.iterdir() if not _OUR_NAMES.match(p.name))
        raise FileExistsError(f"{flag} {out} is not a monst3r-jax output folder (it holds {', '.join(other[:3])}"
                              f"{' ...' if len(other) > 3 else ''}); --overwrite only replaces our own outputs")


def marker_text(meta: dict) -> str:
    """JSON of the marker file: the package version, the write date and ``meta`` (input, weights, command,
    warnings, ... as the command gave them)."""
    import datetime

    from monst3r_jax import __version__

    info = {"monst3r_jax_output": 1, "version": __version__,
            "written": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            **{str(k): v for k, v in meta.items()}}
    return json.dumps(info, indent=1, default=str) + "\n"


def write_output_folder(out: str | os.PathLike, rec: Reconstruction, overwrite: bool = False,
                        min_conf_thr: float = 1.1, tum_standard: bool = False, mask_dilation: int = 3,
                        glb: bool = True, colmap: bool = True, report: bool = True,
                        gt_c2w: np.ndarray | None = None) -> pathlib.Path:
    """Write `rec` into `out` atomically; refuse a non-empty `out` unless `overwrite` (and, even then, a
    folder that is not one of our outputs). gt_c2w: (N, 4, 4) ground truth for the report's trajectory."""
    out = pathlib.Path(out)
    check_output_folder(out, overwrite)
    n, h, w = rec.depths.shape
    for name, arr, shape in [("images", rec.images, (n, h, w, 3)), ("c2w", rec.c2w, (n, 4, 4)),
                             ("intrinsics", rec.intrinsics, (n, 3, 3)), ("conf", rec.conf, (n, h, w)),
                             ("init_conf", rec.init_conf, (n, h, w)), ("dynamic_masks", rec.dynamic_masks, (n, h, w))]:
        if tuple(np.shape(arr)) != shape:
            raise ValueError(f"Reconstruction.{name} has shape {np.shape(arr)}, expected {shape}")
    dyn = rec.dynamic_masks.astype(bool)
    world = rec.world_points()
    finite = np.isfinite(world).all(-1)  # a diverged solve is reported by the health checks, not a writer crash
    keep = (rec.conf > min_conf_thr) & finite
    glb_keep = (rec.init_conf > min_conf_thr) & finite

    def frames(tmp):
        for i in range(n):
            np.save(tmp / f"frame_{i:04d}.npy", rec.depths[i].astype(np.float32))
            PIL.Image.fromarray(rec.images[i]).save(tmp / f"frame_{i:04d}.png")
            np.save(tmp / f"conf_{i}.npy", _safe_log(rec.conf[i]))
            np.save(tmp / f"init_conf_{i}.npy", _safe_log(rec.init_conf[i]))
            PIL.Image.fromarray(dyn[i].astype(np.uint8) * 255).save(tmp / f"dynamic_mask_{i}.png")
            PIL.Image.fromarray(_dilate(dyn[i], mask_dilation)).save(tmp / f"enlarged_dynamic_mask_{i}.png")

    def small(tmp):
        write_tum(tmp / "pred_traj.txt", rec.c2w, quat_order="xyzw" if tum_standard else "wxyz")
        write_intrinsics(tmp / "pred_intrinsics.txt", rec.intrinsics)
        write_ply(tmp / "points.ply", world[keep], rec.images[keep], dyn[keep].astype(np.uint8), rec.conf[keep])
        if colmap:
            static = keep & ~dyn
            write_colmap(tmp / "colmap", rec, world[static], rec.images[static])

    def npz(tmp):
        arrays = dict(images=rec.images, c2w=rec.c2w, intrinsics=rec.intrinsics, depths=rec.depths.astype(np.float32),
                      conf=rec.conf.astype(np.float32), init_conf=rec.init_conf.astype(np.float32),
                      dynamic_masks=dyn, pts3d=world.astype(np.float32))
        savez_mixed(tmp / "reconstruction.npz", arrays, stored=("depths", "init_conf", "pts3d"))

    def scene(tmp):
        if glb:
            write_glb(tmp / "scene.glb", rec, world[glb_keep], rec.images[glb_keep])

    def html(tmp):
        if report:
            from monst3r_jax.report import write_report

            write_report(tmp, rec, rec.meta, gt_c2w=gt_c2w)

    def marker(tmp):
        (tmp / MARKER).write_text(marker_text(rec.meta))

    with atomic_dir(out) as tmp:
        # independent files, written side by side (PNG/zlib encoding and the plots release the GIL): the
        # room_orbit folder (24 frames at 144x256) took 2.9-3.2 s in sequence, 2.3-2.7 s side by side
        _run_writers(tmp, (html, npz, scene, frames, small, marker))
    return out


def _run_writers(tmp: pathlib.Path, jobs) -> None:
    """Run ``jobs(tmp)`` on threads; re-raise the first failure only once every writer has stopped, so that
    none writes into (and re-creates) the temporary folder after `atomic_dir` removed it. A Ctrl-C while
    waiting cancels the writers not yet started and still waits for the running ones (a second or so)."""
    pool = ThreadPoolExecutor(max_workers=5)
    futures = [pool.submit(job, tmp) for job in jobs]
    try:
        for f in futures:
            f.result()
    except BaseException:
        for f in futures:
            f.cancel()
        while True:
            try:
                pool.shutdown(wait=True)
                break
            except KeyboardInterrupt:  # a repeated Ctrl-C: keep waiting, the writers are short
                continue
        raise
    pool.shutdown(wait=True)


def read_output_folder(folder: str | os.PathLike, scalar_first: bool = True) -> Reconstruction:
    """Read an output folder (ours or the official demo's) back into a `Reconstruction`."""
    folder = pathlib.Path(folder)
    if not (folder / "pred_traj.txt").exists():
        raise FileNotFoundError(f"{folder} is not a reconstruction folder: pred_traj.txt is missing")
    c2w, _ = read_tum(folder / "pred_traj.txt", quat_order="wxyz" if scalar_first else "xyzw")
    n = len(c2w)
    k = read_intrinsics(folder / "pred_intrinsics.txt")
    if len(k) != n:
        raise ValueError(f"{folder}: {len(k)} intrinsics rows for {n} poses")
    depths = np.stack([np.load(folder / f"frame_{i:04d}.npy") for i in range(n)])
    images = np.stack([np.asarray(PIL.Image.open(folder / f"frame_{i:04d}.png").convert("RGB")) for i in range(n)])

    def _opt(pattern: str, loader, default):
        out = []
        for i in range(n):
            p = folder / pattern.format(i=i)
            out.append(loader(p) if p.exists() else default)
        return np.stack(out)

    ones = np.ones(depths.shape[1:], np.float32)
    conf = _opt("conf_{i}.npy", lambda p: np.exp(np.load(p)), ones)
    init_conf = _opt("init_conf_{i}.npy", lambda p: np.exp(np.load(p)), ones)
    dyn = _opt("dynamic_mask_{i}.png", lambda p: np.asarray(PIL.Image.open(p)) > 0, np.zeros(depths.shape[1:], bool))
    return Reconstruction(images=images, c2w=c2w, intrinsics=k, depths=depths, conf=conf, init_conf=init_conf,
                          dynamic_masks=dyn)
