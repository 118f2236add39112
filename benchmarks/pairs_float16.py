"""What float16 pairs would cost the alignment: the bench scene's pairs rounded to float16 and back, aligned.

For each scene: the saved-pairs file (``align_e2e.export``), its float16 rounding error per key (relative to
|point| or conf), then
``monst3r-jax align`` (a fresh process, ``align_e2e.timed_align``) on the float32 pairs and on copies with
``pts`` (pts1, pts2) or all four keys rounded through float16; ATE / AbsRel / mask IoU against ``gt.npz``.

    python benchmarks/pairs_float16.py [--scenes room_orbit] [--solver lm] [--work /tmp/monst3r_f16]
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from align_e2e import export, metrics, timed_align  # noqa: E402

from monst3r_jax.align.pairs_io import load_pairs, save_pairs  # noqa: E402

VARIANTS = {"float32": (), "pts f16": ("pts1", "pts2"), "all f16": ("pts1", "pts2", "conf1", "conf2")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="room_orbit")
    ap.add_argument("--solver", default="lm", choices=("lm", "adam"))
    ap.add_argument("--work", default="/tmp/monst3r_f16")
    args = ap.parse_args(argv)
    work = pathlib.Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    for scene in args.scenes.split(","):
        src = export(scene, work, None)
        d = load_pairs(src)
        for k in ("pts1", "pts2", "conf1", "conf2"):
            a = getattr(d, k)
            err = np.abs(a.astype(np.float16).astype(np.float32) - a)
            # points: against the point's norm (a coordinate near 0 has a large relative but tiny absolute error)
            scale = np.linalg.norm(a, axis=-1, keepdims=True) if k.startswith("pts") else np.abs(a)
            rel = err / np.maximum(scale, 1e-30)
            print(f"{scene} {k}: max |x| {np.abs(a).max():.4g}, float16 relative error max {rel.max():.2e} "
                  f"mean {rel.mean():.2e}", flush=True)
        for name, keys in VARIANTS.items():
            path = src
            if keys:
                d = load_pairs(src)
                for k in keys:
                    setattr(d, k, getattr(d, k).astype(np.float16).astype(np.float32))
                path = work / f"{scene}_{name.replace(' ', '_')}.npz"
                save_pairs(path, d)
                del d
            out = work / f"out_{scene}_{name.replace(' ', '_')}"
            t = timed_align(path, out, args.solver, work / "cache")
            m = metrics(out, scene, None)
            print(f"{scene} {name:8s}: ATE {m['ate']:.5f}  AbsRel(s) {m['absrel_s']:.5f}  AbsRel(s&s) "
                  f"{m['absrel_ss']:.5f}  IoU {m['iou']:.3f}  ({t['wall_s']:.0f} s, {t['peak_rss_mb']:.0f} MB)",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
