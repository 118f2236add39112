"""Benchmark readers and frame selection (PIPELINE.md §9), on the layouts the official preparation
scripts (``datasets_preprocess/prepare_*.py``) leave, with a fallback to the raw dataset layouts.

Each ``*_sequences(root)`` returns a list of :class:`Sequence` (sorted by name). ``root`` is the dataset
folder of the official ``data/`` tree (``data/sintel``, ``data/tum``, ``data/bonn``, ``data/scannetv2``,
``data/kitti``, ``data/nyu-v2``, ``data/davis``).

| benchmark | frames | GT |
|---|---|---|
| Sintel pose | 14 sequences, all frames of training/final | camdata_left/*.cam (world-to-cam, inverted) |
| Sintel depth | all sequences of training/final | training/depth/*.dpt |
| TUM-dynamics | rgb_90 (raw: rgb<->groundtruth association < 0.02 s, every 3rd, first 90) | groundtruth_90.txt (xyzw) |
| ScanNet | color_90 (raw: sorted color/*.jpg [0:270:3]) | pose_90.txt (16 values, cam-to-world) |
| Bonn | rgb_110 (raw: sorted rgb/*.png [30:140]) of 5 sequences | groundtruth_110.txt (rows 30:140), depth png/5000 |
| KITTI depth | image_gathered (raw: first 110 GT-depth frames of each val drive) | png/256 |
| NYU-v2 | each val image alone | nyu_depths/*.npy |
| DAVIS | JPEGImages/480p/<seq> | none |

Official quirk (``vo_eval.load_traj`` for 'tum' format, used for TUM and Bonn): the GT quaternion is
rolled to xyzw and then handed to evo as wxyz, i.e. the GT rotations are *misread* (ATE is unaffected,
RPE is). ``official_quat_quirk=True`` reproduces that; the default reads the GT correctly.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monst3r_jax.eval import gt_io
from monst3r_jax.eval.pose import associate_timestamps
from monst3r_jax.io.trajectory_files import read_tum_rows, tum_rows_to_c2w

SINTEL_POSE_SEQS = ("alley_2", "ambush_4", "ambush_5", "ambush_6", "cave_2", "cave_4", "market_2",
                    "market_5", "market_6", "shaman_3", "sleeping_1", "sleeping_2", "temple_2", "temple_3")
BONN_SEQS = ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous")
IMG_EXTS = (".png", ".jpg", ".jpeg")


@dataclass(eq=False)
class Sequence:
    """One evaluation sequence: input frames and whatever ground truth the benchmark has."""

    benchmark: str
    name: str
    images: list[Path]
    gt_c2w: np.ndarray | None = None  # (N,4,4) camera-to-world
    gt_timestamps: np.ndarray | None = None  # (N,)
    gt_depth: list[Path] | None = None  # one file per frame
    depth_format: str | None = None  # 'dpt' | 'png5000' | 'png256' | 'png1000' | 'npy'
    extra: dict = field(default_factory=dict)

    def load_gt_depth(self) -> np.ndarray:
        """(N,H,W) float ground-truth depth in metres, 0 = invalid."""
        if not self.gt_depth:
            raise ValueError(f"{self.benchmark}/{self.name}: no ground-truth depth")
        return np.stack([read_depth(p, self.depth_format) for p in self.gt_depth], 0)


def read_depth(path, fmt: str) -> np.ndarray:
    if fmt == "dpt":
        return gt_io.read_sintel_dpt(path)
    if fmt == "npy":
        return gt_io.read_npy_depth(path)
    m = re.fullmatch(r"png(\d+)", fmt or "")
    if m:
        return gt_io.read_png_depth(path, float(m.group(1)))
    raise ValueError(f"unknown depth format {fmt!r}")


# ----------------------------------------------------------------------------- helpers
def _dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise FileNotFoundError(f"{what}: folder not found: {path}")
    return path


def _file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{what}: file not found: {path}")
    return path


def _files(folder: Path, exts, what: str, key=None) -> list[Path]:
    _dir(folder, what)
    out = sorted((p for p in folder.iterdir() if p.suffix.lower() in exts and p.is_file()), key=key)
    if not out:
        raise FileNotFoundError(f"{what}: no {'/'.join(exts)} files in {folder}")
    return out


def _int_stem(p: Path) -> int:
    try:
        return int(p.stem)
    except ValueError:
        raise ValueError(f"expected an integer file name, got {p}") from None


def _sub(root: Path, name: str) -> Path:
    """root/name if it exists, else root (accept both data/bonn and data/bonn/rgbd_bonn_dataset)."""
    return root / name if (root / name).is_dir() else root


def _tum_gt(rows: np.ndarray, quirk: bool) -> np.ndarray:
    """(N,8) TUM rows t x y z qx qy qz qw -> (N,4,4) c2w (quirk: quaternion columns read as wxyz)."""
    return tum_rows_to_c2w(rows[:, 1:], "wxyz" if quirk else "xyzw")


# ----------------------------------------------------------------------------- Sintel
def sintel_sequences(root, task: str = "pose", seqs=None) -> list[Sequence]:
    """Sintel: task 'pose' (14 sequences, GT cameras) or 'depth' (all sequences, GT .dpt)."""
    root = Path(root)
    train = _dir(root / "training", "Sintel")
    final = _dir(train / "final", "Sintel images")
    if seqs is None:
        seqs = SINTEL_POSE_SEQS if task == "pose" else sorted(p.name for p in final.iterdir() if p.is_dir())
    out = []
    for seq in seqs:
        imgs = _files(final / seq, (".png",), f"Sintel {seq} images")
        s = Sequence("sintel", seq, imgs)
        if task == "pose":
            cams = _files(train / "camdata_left" / seq, (".cam",), f"Sintel {seq} cameras")
            c2w = []
            for c in cams:
                _, w2c = gt_io.read_sintel_cam(c)
                c2w.append(np.linalg.inv(np.vstack([w2c, [0, 0, 0, 1]])))
            c2w = np.stack(c2w)
            c2w[:, :3, 3] -= c2w[:, :3, 3].mean(0)  # the official mean-centring (no effect after Sim(3))
            s.gt_c2w = c2w
            s.gt_timestamps = np.array([float(c.stem.split("_")[-1]) for c in cams])
            if len(cams) != len(imgs):
                raise ValueError(f"Sintel {seq}: {len(imgs)} images but {len(cams)} .cam files")
        elif task == "depth":
            s.gt_depth = _files(train / "depth" / seq, (".dpt",), f"Sintel {seq} depth")
            s.depth_format = "dpt"
            if len(s.gt_depth) != len(imgs):
                raise ValueError(f"Sintel {seq}: {len(imgs)} images but {len(s.gt_depth)} .dpt files")
        else:
            raise ValueError(f"Sintel task must be 'pose' or 'depth', got {task!r}")
        out.append(s)
    return out


def sintel_gt_mask_files(seq: Sequence) -> list[Path]:
    """Sintel ground-truth dynamic masks of a sequence's frames: training/dynamic_label_perfect/<seq>/<frame>.png
    (the official ``sintel_get_dynamics.py --threshold 0.1`` output; PIPELINE §9), one per image, same names."""
    files = [p.parent.parent.parent / "dynamic_label_perfect" / p.parent.name / p.name for p in seq.images]
    missing = [p for p in files if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"Sintel {seq.name}: {len(missing)} of {len(files)} ground-truth dynamic masks "
                                f"missing (first {missing[0]}; made by the official sintel_get_dynamics.py)")
    return files


# ----------------------------------------------------------------------------- TUM dynamics
def read_tum_list(path: Path) -> tuple[np.ndarray, list[list[str]]]:
    """TUM list file (rgb.txt, groundtruth.txt): (timestamps (M,), remaining fields per line)."""
    _file(path, "TUM list")
    ts, data = [], []
    for line in path.read_text().replace(",", " ").replace("\t", " ").splitlines():
        f = line.split()
        if len(f) < 2 or f[0].startswith("#"):
            continue
        ts.append(float(f[0]))
        data.append(f[1:])
    return np.asarray(ts), data


def select_tum_frames(seq_dir: Path, max_diff: float = 0.02, stride: int = 3, n: int = 90):
    """Raw TUM: associate rgb.txt and groundtruth.txt (|dt| < 0.02 s, greedy closest first),
    keep every ``stride``-th match, the first ``n``. Returns (image paths, GT rows (n,8))."""
    t_rgb, rgb = read_tum_list(seq_dir / "rgb.txt")
    t_gt, gt = read_tum_list(seq_dir / "groundtruth.txt")
    i_rgb, i_gt = associate_timestamps(t_rgb, t_gt, max_diff=max_diff, strict=True)
    order = np.argsort(t_rgb[i_rgb], kind="stable")  # matches sorted by rgb time
    i_rgb, i_gt = i_rgb[order][::stride][:n], i_gt[order][::stride][:n]
    images = [seq_dir / rgb[i][0] for i in i_rgb]
    rows = np.array([[t_gt[j], *map(float, gt[j][:7])] for j in i_gt])
    return images, rows


def tum_sequences(root, official_quat_quirk: bool = False) -> list[Sequence]:
    """TUM RGB-D dynamic sequences under root (each folder with rgb_90/ + groundtruth_90.txt, or raw)."""
    root = _dir(Path(root), "TUM root")
    out = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        if (d / "rgb_90").is_dir():
            imgs = _files(d / "rgb_90", IMG_EXTS, f"TUM {d.name} rgb_90")
            rows = read_tum_rows(_file(d / "groundtruth_90.txt", f"TUM {d.name} GT"))
        elif (d / "rgb.txt").is_file():
            imgs, rows = select_tum_frames(d)
        else:
            continue
        if len(imgs) != len(rows):
            raise ValueError(f"TUM {d.name}: {len(imgs)} frames but {len(rows)} GT poses")
        out.append(Sequence("tum", d.name, imgs, _tum_gt(rows, official_quat_quirk), rows[:, 0]))
    if not out:
        raise FileNotFoundError(f"TUM: no sequence folders with rgb_90/ or rgb.txt under {root}")
    return out


# ----------------------------------------------------------------------------- Bonn
def bonn_sequences(root, seqs=BONN_SEQS, official_quat_quirk: bool = False,
                   start: int = 30, stop: int = 140) -> list[Sequence]:
    """Bonn RGB-D dynamic: 5 sequences, sorted frames [30:140], GT rows 30:140 (matched by row)."""
    base = _sub(Path(root), "rgbd_bonn_dataset")
    out = []
    for seq in seqs:
        d = _dir(base / f"rgbd_bonn_{seq}", f"Bonn {seq}")
        if (d / "rgb_110").is_dir():
            imgs = _files(d / "rgb_110", (".png",), f"Bonn {seq} rgb_110")
            depth = _files(d / "depth_110", (".png",), f"Bonn {seq} depth_110")
            rows = np.loadtxt(_file(d / "groundtruth_110.txt", f"Bonn {seq} GT"), ndmin=2)
        else:
            imgs = _files(d / "rgb", (".png",), f"Bonn {seq} rgb")[start:stop]
            depth = _files(d / "depth", (".png",), f"Bonn {seq} depth")[start:stop]
            rows = np.loadtxt(_file(d / "groundtruth.txt", f"Bonn {seq} GT"), ndmin=2)[start:stop]
        if not (len(imgs) == len(depth) == len(rows)):
            raise ValueError(f"Bonn {seq}: {len(imgs)} images, {len(depth)} depth maps, {len(rows)} GT poses")
        out.append(Sequence("bonn", seq, imgs, _tum_gt(rows, official_quat_quirk), rows[:, 0], depth, "png5000"))
    return out


# ----------------------------------------------------------------------------- ScanNet
def scannet_sequences(root, n: int = 90, stride: int = 3) -> list[Sequence]:
    """ScanNet: color_90/ + pose_90.txt (16 values per row), or raw color/*.jpg, pose/*.txt [0:270:3]."""
    root = _dir(Path(root), "ScanNet root")
    out = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        if (d / "color_90").is_dir():
            imgs = _files(d / "color_90", (".jpg",), f"ScanNet {d.name} color_90")
            poses = np.loadtxt(_file(d / "pose_90.txt", f"ScanNet {d.name} poses"), ndmin=2)
            if poses.shape[1] != 16:
                raise ValueError(f"ScanNet {d.name}/pose_90.txt: expected 16 values per row, got {poses.shape[1]}")
            c2w = poses.reshape(-1, 4, 4)
        elif (d / "color").is_dir():
            imgs = _files(d / "color", (".jpg",), f"ScanNet {d.name} color", key=_int_stem)[: n * stride : stride]
            pfiles = _files(d / "pose", (".txt",), f"ScanNet {d.name} pose", key=_int_stem)[: n * stride : stride]
            c2w = np.stack([np.loadtxt(p).reshape(4, 4) for p in pfiles])
        else:
            continue
        if len(imgs) != len(c2w):
            raise ValueError(f"ScanNet {d.name}: {len(imgs)} frames but {len(c2w)} poses")
        out.append(Sequence("scannet", d.name, imgs, c2w, np.arange(len(c2w), dtype=np.float64)))
    if not out:
        raise FileNotFoundError(f"ScanNet: no scene folders with color_90/ or color/ under {root}")
    return out


# ----------------------------------------------------------------------------- KITTI
def kitti_sequences(root, n: int = 110) -> list[Sequence]:
    """KITTI depth: depth_selection/val_selection_cropped/{image,groundtruth_depth}_gathered/<drive>_02,
    or raw: val/<drive>/proj_depth/groundtruth/image_02 (first 110) + raw/<drive>/image_02/data."""
    root = Path(root)
    sel = root / "depth_selection" / "val_selection_cropped"
    out = []
    if sel.is_dir():
        img_root = _dir(sel / "image_gathered", "KITTI images")
        gt_root = _dir(sel / "groundtruth_depth_gathered", "KITTI GT depth")
        for d in sorted(p for p in img_root.iterdir() if p.is_dir()):
            imgs = _files(d, (".png",), f"KITTI {d.name} images")
            depth = _files(gt_root / d.name, (".png",), f"KITTI {d.name} GT depth")
            if [p.name for p in imgs] != [p.name for p in depth]:
                raise ValueError(f"KITTI {d.name}: image and GT depth file names differ")
            out.append(Sequence("kitti", d.name, imgs, gt_depth=depth, depth_format="png256"))
    else:
        val = _dir(root / "val", "KITTI (neither depth_selection/val_selection_cropped nor val/)")
        for d in sorted(p for p in val.iterdir() if p.is_dir()):
            depth = _files(d / "proj_depth" / "groundtruth" / "image_02", (".png",), f"KITTI {d.name} GT")[:n]
            imgs = [root / "raw" / d.name / "image_02" / "data" / p.name for p in depth]
            missing = [p for p in imgs if not p.is_file()]
            if missing:
                raise FileNotFoundError(f"KITTI {d.name}: image not found: {missing[0]}")
            out.append(Sequence("kitti", d.name + "_02", imgs, gt_depth=depth, depth_format="png256"))
    if not out:
        raise FileNotFoundError(f"KITTI: no drives under {root}")
    return out


# ----------------------------------------------------------------------------- NYU-v2, DAVIS
def nyu_frames(root) -> list[Sequence]:
    """NYU-v2 val: one single-frame 'sequence' per val/nyu_images/<name>.png with val/nyu_depths/<name>.npy."""
    val = _sub(Path(root), "val")
    imgs = _files(val / "nyu_images", (".png",), "NYU-v2 images")
    out = []
    for im in imgs:
        gt = _file(val / "nyu_depths" / f"{im.stem}.npy", f"NYU-v2 GT depth for {im.name}")
        out.append(Sequence("nyu", im.stem, [im], gt_depth=[gt], depth_format="npy"))
    return out


def davis_sequences(root) -> list[Sequence]:
    """DAVIS: DAVIS/JPEGImages/480p/<seq>/*.jpg (no GT). Sequences > 95 frames use swinstride-4."""
    base = _sub(Path(root), "DAVIS") / "JPEGImages" / "480p"
    _dir(base, "DAVIS JPEGImages/480p")
    out = []
    for d in sorted(p for p in base.iterdir() if p.is_dir()):
        imgs = _files(d, (".jpg", ".jpeg", ".png"), f"DAVIS {d.name}")
        graph = "swinstride-4-noncyclic" if len(imgs) > 95 else "swinstride-5-noncyclic"
        out.append(Sequence("davis", d.name, imgs, extra={"scene_graph": graph}))
    return out


# ----------------------------------------------------------------------------- registry
# per benchmark: task, reader, pipeline option overrides (PIPELINE §9), depth-metric settings
BENCHMARKS: dict[str, dict] = {
    "sintel_pose": dict(task="pose", reader=lambda r, **k: sintel_sequences(r, "pose"), run={}),
    "tum_pose": dict(task="pose", reader=tum_sequences, run={}),
    "scannet_pose": dict(task="pose", reader=scannet_sequences, run={}),
    "bonn_pose": dict(task="pose", reader=bonn_sequences, run={"no_crop": True}),
    "sintel_depth": dict(task="depth", reader=lambda r, **k: sintel_sequences(r, "depth"),
                         run={"no_crop": True, "full_seq": True},
                         depth=dict(align="lad2", max_depth=70.0, post_clip_max=70.0)),
    "bonn_depth": dict(task="depth", reader=bonn_sequences, run={"no_crop": True},
                       depth=dict(align="lad2", max_depth=70.0)),
    "kitti_depth": dict(task="depth", reader=kitti_sequences,
                        run={"no_crop": True, "flow_loss_weight": 0.0, "translation_weight": 1e-3},
                        depth=dict(align="lad2", max_depth=None)),
    "nyu_depth": dict(task="single_depth", reader=nyu_frames, run={"no_crop": True},
                      depth=dict(align="median", max_depth=None)),
    "davis": dict(task="none", reader=davis_sequences, run={}),
}


def load_benchmark(name: str, root, **kwargs) -> list[Sequence]:
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; choose one of {sorted(BENCHMARKS)} or 'synthetic'")
    return BENCHMARKS[name]["reader"](root, **kwargs)
