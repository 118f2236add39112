#!/usr/bin/env python3
"""SAM2.1 hiera-large on CPU with random weights: image encoder seconds per frame, whole refinement, peak RSS.

* ``encoder``: ``ImageEncoder`` (Hiera-L trunk + FPN neck) on 1024² frames, one jitted call per frame as the
  refinement makes them; prints compile time, seconds per frame (median of ``--frames``) and peak RSS.
* ``refine``: ``monst3r_jax.sam2.refine_dynamic_masks`` (both passes, MonST3R's odd/even prompts) on a
  synthetic ``--frames``-frame clip at ``--hw`` (the working resolution, 288x512 for 16:9 at 512) with a
  moving-square prompt; prints total seconds (first call, compiles included), seconds per frame and peak RSS.
* ``load --pt FILE``: ``load_sam2`` of a released-layout checkpoint: seconds and peak RSS.
* ``rss``: peak RSS against clip length for each ``--stores`` policy of the feature store (each run in its own
  process), ``--clips`` frames (default 8,16,32) of the tiny config with its heads ``--width`` 256 channels wide
  (hiera-l's) at ``--image-size`` 512: 4 MB of features a frame (hiera-l at 1024: 16 MB) at a small cost;
  prints the least-squares slope in MB per frame.
* ``all``: each case above (but load) in its own process (so each peak RSS is its own): the encoder, then the refinement
  of ``--clips`` (default 24 and 65 frames, the demo's lengths).

Weights: normal(0, 0.02) for every parameter (speed does not depend on the values; the object score decides
nothing about the work done, every step runs the same program).

Usage: python benchmarks/sam2.py encoder [--frames 3] [--size 1024]
       python benchmarks/sam2.py refine --frames 24 [--hw 288x512]
       python benchmarks/sam2.py load --pt sam2.1_hiera_large.pt
       python benchmarks/sam2.py rss [--clips 8,16,32] [--stores memory,disk] [--image-size 512 --width 256]
       python benchmarks/sam2.py all [--clips 24,65]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np


def _random_like(abstract, seed: int = 0):
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda a: jnp.asarray((0.02 * rng.standard_normal(a.shape)).astype(a.dtype)), abstract)


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def encoder(frames: int, size: int, config: str) -> None:
    import jax
    import jax.numpy as jnp

    from monst3r_jax.sam2.image_encoder import ImageEncoder
    from monst3r_jax.sam2.yaml_config import sam2_config
    from monst3r_jax.utils import peak_rss_mb

    cfg = sam2_config(config).replace(image_size=size)
    model = ImageEncoder(cfg)
    x = jax.ShapeDtypeStruct((1, size, size, 3), jnp.float32)
    variables = _random_like(jax.eval_shape(model.init, jax.random.PRNGKey(0), x))
    fn = jax.jit(model.apply)
    rng = np.random.default_rng(1)
    t = time.perf_counter()
    lowered = fn.lower(variables, x)
    compiled = lowered.compile()
    t_compile = time.perf_counter() - t
    flops = (lowered.cost_analysis() or {}).get("flops", float("nan"))
    times = []
    for _ in range(frames):
        img = jnp.asarray(rng.standard_normal((1, size, size, 3)).astype(np.float32))
        t = time.perf_counter()
        jax.block_until_ready(compiled(variables, img))
        times.append(time.perf_counter() - t)
    print(f"encoder {config} {size}x{size}: {flops / 1e12:.2f} TFLOP a frame; compile {t_compile:.1f} s; "
          f"per frame {np.median(times):.2f} s ({flops / 1e9 / np.median(times):.0f} GFLOP/s) "
          f"(median of {frames}: {', '.join(f'{s:.2f}' for s in times)}); peak RSS {peak_rss_mb():.0f} MB; "
          f"load {_load()}", flush=True)


def _clip(n: int, h: int, w: int):
    """A smooth background with a bright square moving right: frames (N, H, W, 3) in [0, 1], masks (N, H, W)."""
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    bg = 0.5 + 0.25 * np.sin(9 * xx)[..., None] * np.cos(7 * yy)[..., None] * np.array([1.0, 0.7, 0.4])
    images = np.repeat(bg[None], n, 0).astype(np.float32)
    masks = np.zeros((n, h, w), bool)
    s = max(h, w) // 8
    for i in range(n):
        x0 = (i * w // (2 * n)) % (w - s)
        images[i, h // 3:h // 3 + s, x0:x0 + s] = (0.9, 0.1, 0.1)
        masks[i, h // 3:h // 3 + s, x0:x0 + s] = True
    return images, masks


def _widen(cfg, c: int):
    """cfg with its heads (FPN, memory attention, memory encoder input) c channels wide: the per-frame
    feature bytes of a wide model at the cost of a tiny trunk."""
    ma, me = cfg.memory_attention, cfg.memory_encoder
    return cfg.replace(
        neck=cfg.neck.replace(d_model=c, num_pos_feats=c),
        memory_attention=ma.replace(d_model=c, self_attention=ma.self_attention.replace(embedding_dim=c),
                                    cross_attention=ma.cross_attention.replace(embedding_dim=c)),
        memory_encoder=me.replace(in_dim=c, mask_downsampler=me.mask_downsampler.replace(embed_dim=c),
                                  fuser=me.fuser.replace(dim=c)))


def refine(frames: int, hw: tuple[int, int], config: str, store: str = "auto", image_size: int | None = None,
           width: int | None = None) -> None:
    import jax

    from monst3r_jax.sam2 import refine_dynamic_masks
    from monst3r_jax.sam2.load import abstract_variables, sam2_model
    from monst3r_jax.sam2.yaml_config import sam2_config
    from monst3r_jax.utils import peak_rss_mb

    cfg = sam2_config(config)
    cfg = cfg if image_size is None else cfg.replace(image_size=image_size)
    model = sam2_model(cfg if width is None else _widen(cfg, width))
    variables = _random_like(abstract_variables(model))
    jax.block_until_ready(variables)
    rss_weights = peak_rss_mb()
    images, masks = _clip(frames, *hw)
    t, cpu = time.perf_counter(), time.process_time()
    kw = {} if store == "auto" else {"feature_store": store}  # "auto" also runs checkouts without the option
    out = refine_dynamic_masks(model, variables, images, masks, **kw)
    total, cpu = time.perf_counter() - t, time.process_time() - cpu
    print(f"refine {config}@{model.cfg.image_size} C={model.cfg.hidden_dim} store={store} {frames} frames "
          f"{hw[0]}x{hw[1]}: {total:.1f} s ({total / frames:.2f} s/frame, compiles "
          f"included; process CPU {cpu:.0f} s, the measure on a shared machine); "
          f"sam2 pixels {int(out['sam2_masks'].sum())}; peak RSS {peak_rss_mb():.0f} MB "
          f"(weights loaded: {rss_weights:.0f} MB); load {_load()}", flush=True)


def rss(clips: list[int], stores: list[str], hw: str, config: str, image_size: int, width: int) -> None:
    import re

    me = [sys.executable, os.path.abspath(__file__), "refine", "--hw", hw, "--config", config]
    # the children import this checkout's monst3r_jax unless PYTHONPATH names another
    env = dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", os.path.dirname(os.path.dirname(me[1]))))
    me += ["--image-size", str(image_size), "--width", str(width)]
    for store in stores:
        peaks = []
        for n in clips:
            out = subprocess.run(me + ["--frames", str(n), "--feature-store", store], check=True, env=env,
                                 capture_output=True, text=True).stdout
            print(out.strip(), flush=True)
            peaks.append(float(re.search(r"peak RSS (\d+) MB", out).group(1)))
        slope = np.polyfit(clips, peaks, 1)[0] if len(clips) > 1 else float("nan")
        print(f"rss store={store}: " + ", ".join(f"{n} frames {p:.0f} MB" for n, p in zip(clips, peaks))
              + f"; slope {slope:.2f} MB/frame; load {_load()}", flush=True)


def load(pt: str, config: str) -> None:
    import jax

    from monst3r_jax.sam2.load import load_sam2
    from monst3r_jax.utils import peak_rss_mb

    t = time.perf_counter()
    _, variables = load_sam2(pt, config)
    jax.block_until_ready(variables)
    print(f"load_sam2 {pt} ({config}): {time.perf_counter() - t:.1f} s; peak RSS {peak_rss_mb():.0f} MB; "
          f"load {_load()}", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=("encoder", "refine", "load", "rss", "all"))
    ap.add_argument("--pt", default=None, help="checkpoint for 'load'")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--size", type=int, default=1024, help="encoder input size")
    ap.add_argument("--hw", default=None, help="clip frame size HxW for refine (288x512) and rss (144x256)")
    ap.add_argument("--clips", default=None, help="clip lengths for 'all' (24,65) and 'rss' (8,16,32)")
    ap.add_argument("--feature-store", default="auto", choices=("auto", "memory", "disk"), help="for refine")
    ap.add_argument("--stores", default="memory,disk", help="feature-store policies for 'rss'")
    ap.add_argument("--image-size", type=int, default=None, help="SAM2 input size for refine/rss (rss: 512)")
    ap.add_argument("--width", type=int, default=None, help="heads' channels for refine/rss (rss: 256)")
    ap.add_argument("--config", default=None, help="sam2.1_hiera_l (rss: tiny)")
    a = ap.parse_args(argv)
    if a.what != "rss":
        a.config, a.hw = a.config or "sam2.1_hiera_l", a.hw or "288x512"
    if a.what == "encoder":
        encoder(a.frames, a.size, a.config)
    elif a.what == "load":
        if a.pt is None:
            ap.error("load needs --pt")
        load(a.pt, a.config)
    elif a.what == "refine":
        h, w = (int(v) for v in a.hw.lower().split("x"))
        refine(a.frames, (h, w), a.config, a.feature_store, a.image_size, a.width)
    elif a.what == "rss":
        rss([int(n) for n in (a.clips or "8,16,32").split(",")], a.stores.split(","), a.hw or "144x256",
            a.config or "tiny", a.image_size or 512, a.width or 256)
    else:
        me = [sys.executable, os.path.abspath(__file__)]
        subprocess.run(me + ["encoder", "--frames", str(a.frames), "--size", str(a.size), "--config", a.config],
                       check=True)
        for n in (a.clips or "24,65").split(","):
            subprocess.run(me + ["refine", "--frames", n, "--hw", a.hw, "--config", a.config], check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
