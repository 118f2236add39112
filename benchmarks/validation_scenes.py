#!/usr/bin/env python3
"""Build the mask-validation set (monst3r_jax.data.validation) into a cache folder outside the repo.

Per scene ``{cache}/{name}/``: ``pairs.npz`` (saved-pairs file: the demo graph swinstride-5-noncyclic
symmetrised, 190 directed pairs for 24 frames, the bench's simulated predictions
(`simulate.simulate_bench_predictions`) and DIS flows (OpenCV medium, float16, as the bench)), ``gt.npz``
(depth float16, dynamic_mask, c2w, K: the bench layout) and ``meta.json`` (recipe, split, mover coverage).
Everything is deterministic in the scene index; existing scenes are kept unless ``--overwrite``.

    python benchmarks/validation_scenes.py [--cache /tmp/monst3r_validation] [--scenes all|tune|held|0,3,..]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # this checkout's monst3r_jax
DEFAULT_CACHE = os.environ.get("MONST3R_VAL_CACHE", "/tmp/monst3r_validation")


def select(spec: str) -> list[int]:
    """Scene indices from 'all', 'tune', 'held' or a comma list."""
    from monst3r_jax.data.validation import N_ALL, split

    if spec in ("all", "tune", "held"):  # 'tune' includes the extra tuning scenes (data.validation.TUNE_EXTRA)
        return [k for k in range(N_ALL) if spec == "all" or split(k) == spec]
    return [int(x) for x in spec.split(",")]


def build(k: int, cache: pathlib.Path, n_frames: int = 24, H: int = 144, W: int = 256,
          overwrite: bool = False) -> pathlib.Path:
    """Render scene k, simulate its pairs, compute the flows; returns its folder."""
    from monst3r_jax.align.graph import make_pairs
    from monst3r_jax.align.pairs_io import PairsData, save_pairs
    from monst3r_jax.data.validation import make_validation_scene, recipe, scene_name, split
    from monst3r_jax.flow import DISFlow
    from monst3r_jax.simulate import simulate_bench_predictions

    out = cache / scene_name(k)
    if (out / "meta.json").exists() and not overwrite:
        return out
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    sc = make_validation_scene(k, n_frames, H, W)
    t_render = time.perf_counter() - t
    edges = make_pairs(n_frames, "swinstride-5-noncyclic", symmetrize=True)
    f = float(sc.K[0, 0])
    sim = simulate_bench_predictions(sc.depth, sc.dynamic_mask, sc.c2w, f, edges, seed=sc.seed)
    fij, fji = DISFlow(progress=False)(sc.rgb, edges)
    cam, mov = recipe(k)
    meta = dict(index=k, name=scene_name(k), camera=cam, movers=mov, split=split(k), seed=sc.seed, focal=f,
                frames=n_frames, H=H, W=W, coverage=float(sc.dynamic_mask.mean()),
                coverage_per_frame=[float(c) for c in sc.dynamic_mask.mean(axis=(1, 2))],
                path_length=float(np.linalg.norm(np.diff(sc.c2w[:, :3, 3], axis=0), axis=1).sum()),
                build_s=round(time.perf_counter() - t, 1), render_s=round(t_render, 1))
    save_pairs(out / "pairs.npz", PairsData(edges=edges, images=sc.rgb, flow_ij=fij, flow_ji=fji,
                                            meta=json.dumps(dict(source="validation", **meta)), **sim))
    np.savez_compressed(out / "gt.npz", depth=sc.depth.astype(np.float16), dynamic_mask=sc.dynamic_mask, c2w=sc.c2w,
                        K=sc.K)
    (out / "meta.json").write_text(json.dumps(meta, indent=1))  # last: marks the scene complete
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=DEFAULT_CACHE)
    ap.add_argument("--scenes", default="all")
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    cache = pathlib.Path(a.cache)
    for k in select(a.scenes):
        d = build(k, cache, overwrite=a.overwrite)
        m = json.loads((d / "meta.json").read_text())
        print(f"{m['name']:28s} {m['split']:4s} coverage {100 * m['coverage']:5.1f} %  path {m['path_length']:.2f} m"
              f"  built in {m['build_s']} s", flush=True)


if __name__ == "__main__":
    main()
