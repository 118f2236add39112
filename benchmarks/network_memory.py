"""Peak RSS of the network stage against the number of pairs: gathered in memory, float16, streamed to a file.

Each point runs in a fresh process: a random-weight model (default the ``tiny_dpt`` architecture, fast
enough for hundreds of pairs at 288x512), random frames, the reconstruct default graph
(swinstride-5-noncyclic, symmetrised), then one network stage:

* ``memory``: ``pipeline.predict_pairs`` (float32 pairs gathered on the host, what ``reconstruct`` does);
* ``float16``: ``pairwise_inference(pts_dtype=np.float16)`` (float16 points, float32 confidences);
* ``file``: ``pipeline.predict_pairs_to_file`` (each batch written to the saved-pairs file).

A 0.05 s sampler thread gives the stage's peak RSS above the RSS before it. A least-squares line over the
points gives the fixed and the per-pair term of each mode. ``--full-size`` then adds, without running it,
what the full-size network would hold (ViT-L/base/DPT at the same size, batch ``--batch-size``): its
parameters, XLA's buffer sizes of the compiled encoder and decoder programs (``memory_analysis``), the kept
encoder tokens, and extrapolates each mode to ``--target-pairs`` (600: the 65-frame demo graph).

    python benchmarks/network_memory.py [--frames 8,16,32] [--batch-size 8] [--full-size]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
MODES = ("memory", "float16", "file")


def _model(config: str, h: int, w: int):
    import jax.numpy as jnp

    sys.path.insert(0, str(HERE))
    from forward import random_params

    from monst3r_jax.config import model_config
    from monst3r_jax.model.croco import AsymmetricCroCo3DStereo

    model = AsymmetricCroCo3DStereo(model_config(config))
    p = 2 * model.config.patch_size
    return model, random_params(model, jnp.zeros((1, p, p, 3)), np.array([[p, p]], np.int32))


def child(args) -> dict:
    """One network stage in this process; returns the measured numbers."""
    import jax
    from reconstruct_video import RssSampler

    from monst3r_jax.align.graph import make_pairs
    from monst3r_jax.images import Frames
    from monst3r_jax.inference import pairwise_inference
    from monst3r_jax.pipeline import PipelineConfig, _graph, predict_pairs, predict_pairs_to_file

    model, params = _model(args.config, args.height, args.width)
    jax.block_until_ready(params)
    n = args.n
    rng = np.random.default_rng(0)
    frames = Frames(images=rng.integers(0, 256, (n, args.height, args.width, 3), dtype=np.uint8),
                    names=[str(i) for i in range(n)], original_sizes=[(args.width, args.height)] * n)
    edges = make_pairs(n, _graph(PipelineConfig(), n), symmetrize=True)
    with RssSampler(period=0.05) as rss, tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        time.sleep(0.2)
        t0 = time.perf_counter()
        if args.mode == "memory":
            held = predict_pairs(frames, model, params, edges, args.batch_size, progress=False)
        elif args.mode == "float16":
            held = pairwise_inference(model, params, frames.normalized(), edges, batch_size=args.batch_size,
                                      progress=False, pts_dtype=np.float16)
        else:
            predict_pairs_to_file(pathlib.Path(tmp) / "pairs.npz", frames, model, params, edges, args.batch_size,
                                  progress=False)
            held = None
        t1 = time.perf_counter()
        time.sleep(0.2)
        del held
    base = min(r for t, r in rss.samples if t < t0)
    return {"mode": args.mode, "frames": n, "pairs": len(edges), "base_mb": base, "peak_mb": rss.peak(t0, t1 + 0.2),
            "wall_s": t1 - t0}


def full_size(args) -> dict:
    """Parameters, compiled program buffers and token bytes of the full-size network (nothing is run)."""
    import jax
    import jax.numpy as jnp

    from monst3r_jax.config import model_config
    from monst3r_jax.inference import _compiled_decode, _compiled_encode
    from monst3r_jax.model.croco import AsymmetricCroCo3DStereo
    from monst3r_jax.utils import peak_rss_mb

    model = AsymmetricCroCo3DStereo(model_config("ViTLarge_BaseDecoder_512_dpt"))
    h, w, bs = args.height, args.width, args.batch_size
    img = jax.ShapeDtypeStruct((bs, h, w, 3), jnp.float32)
    p, ts = 2 * model.config.patch_size, np.array([[32, 32]], np.int32)
    pshape = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), jnp.zeros((1, p, p, 3)),
                                               jnp.zeros((1, p, p, 3)), ts, ts))["params"]
    param_mb = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(pshape)) / 2**20
    enc, _, _ = _compiled_encode(model, bs, h, w, (h, w), 1)
    f, q = jax.eval_shape(enc, pshape, img)
    dec, _, _ = _compiled_decode(model, bs, h, w, (h, w), (h, w), 1)
    mb = 2**-20
    tok = (f.size * f.dtype.itemsize + q.size * q.dtype.itemsize) * mb
    out = {"param_mb": param_mb, "token_mb_per_frame": tok / bs,
           "encode_io_mb": img.size * 4 * mb + tok, "decode_io_mb": 2 * tok + bs * h * w * 8 * 4 * mb}
    for name, fn, a in (("encode", enc, (pshape, img)), ("decode", dec, (pshape, f, q, f, q))):
        out[f"{name}_temp_mb"] = fn.lower(*a).compile().memory_analysis().temp_size_in_bytes * mb
    out["compile_process_peak_mb"] = peak_rss_mb()  # nothing materialised: runtime + compiler peak
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="8,16,32", help="comma-separated clip lengths")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--config", default="tiny_dpt")
    ap.add_argument("--height", type=int, default=288)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--full-size", action="store_true", help="add the full-size network's fixed terms")
    ap.add_argument("--target-pairs", type=int, default=600)
    ap.add_argument("--target-frames", type=int, default=65)
    ap.add_argument("--tmp", default=None, help="folder for the streamed file (default: the system's)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="memory", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=8, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    sys.path[:0] = [str(HERE.parent), str(HERE)]  # this checkout's package
    if args.child:
        print("RESULT " + json.dumps(child(args)), flush=True)
        return 0
    rows = []
    # the child imports this checkout's package, not an installed one
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE.parent), os.environ.get("PYTHONPATH", "")])}
    common = ["--config", args.config, "--height", str(args.height), "--width", str(args.width),
              "--batch-size", str(args.batch_size)] + (["--tmp", args.tmp] if args.tmp else [])
    modes = [m for m in args.modes.split(",") if m]
    for mode in modes:
        for n in map(int, args.frames.split(",")):
            r = subprocess.run([sys.executable, __file__, "--child", "--mode", mode, "--n", str(n)] + common,
                               capture_output=True, text=True, env=env)
            if r.returncode:
                sys.exit(f"child {mode} {n} frames failed:\n{r.stderr[-3000:]}")
            row = json.loads(next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT "))[7:])
            row["stage_mb"] = row["peak_mb"] - row["base_mb"]
            rows.append(row)
            print(f"{mode:8s} frames {n:4d} pairs {row['pairs']:5d}  before {row['base_mb']:7.0f} MB  "
                  f"stage peak {row['peak_mb']:7.0f} MB (+{row['stage_mb']:6.0f})  {row['wall_s']:6.1f} s", flush=True)
    fits = {}
    for mode in modes:
        pts = [(r["pairs"], r["stage_mb"]) for r in rows if r["mode"] == mode]
        if len(pts) >= 2:
            slope, icpt = np.polyfit(*np.array(pts).T, 1)
            fits[mode] = (icpt, slope)
            print(f"fit {mode:8s}: stage = {icpt:6.0f} MB + {slope:6.3f} MB/pair  "
                  f"(per-pair f32 outputs: {args.height * args.width * 8 * 4 / 2**20:.3f} MB)")
    if args.full_size:
        fs = full_size(args)
        print("full size: " + ", ".join(f"{k} {v:.1f}" for k, v in fs.items()))
        # tokens twice: the per-batch encoder outputs and their concatenation, for a moment
        fixed = (fs["param_mb"] + 2 * fs["token_mb_per_frame"] * args.target_frames
                 + max(fs["encode_temp_mb"] + fs["encode_io_mb"], fs["decode_temp_mb"] + fs["decode_io_mb"]))
        for mode, (_, slope) in fits.items():
            print(f"full size, {args.target_frames} frames / {args.target_pairs} pairs, {mode:8s}: params + tokens "
                  f"+ programs {fixed:6.0f} MB + pairs {slope * args.target_pairs:6.0f} MB = "
                  f"{fixed + slope * args.target_pairs:6.0f} MB (plus the runtime's base)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
