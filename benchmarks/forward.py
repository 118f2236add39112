"""Forward-pass benchmark of the MonST3R network on CPU (one symmetrized image pair).

    python benchmarks/forward.py                       # full size, 288x512, float32 (slow: minutes)
    python benchmarks/forward.py --config tiny_dpt     # smoke run
    python benchmarks/forward.py --video 6             # encode once per frame vs per pair, swinstride-5 graph
    python benchmarks/forward.py --xla default,tuned   # XLA:CPU option sets side by side (alternating calls)

Random-init params (the values do not change the cost). Reports the first call (trace + compile +
run), the median of >= 3 timed runs, peak RSS, and the achieved GFLOP/s (analytic FLOP count of the
network) next to a large float32 matmul timed in the same process. Prints a Markdown table.

``--video N``: a scene graph over N random frames (default swinstride-5, symmetrized, as the video
pipeline builds it) through `pairwise_inference` with ``encode_once`` on and off, measured side by
side in one process (each path warmed up first on a 2-frame graph with the same batch sizes, so
the timings exclude compiles), plus the analytic FLOP split encoder vs decoder + heads and the
measured seconds per encoded frame / per decoded pair, from which the ratio for a longer video
(``--project``) is extrapolated.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def flop_parts(cfg, h: int, w: int) -> dict[str, float]:
    """FLOPs (multiply-adds x 2 of every matmul / conv; elementwise ops not counted) of the stages:
    'encoder' per image, 'decoder' per pair (both branches + decoder_embed), 'heads' per pair (both)."""
    p = cfg.patch_size
    n = (h // p) * (w // p)
    ht, wt = h // p, w // p

    def block(d, mlp, cross):
        lin = 4 * d * d + 2 * d * mlp + (4 * d * d if cross else 0)  # qkv + proj (+ cross q,k,v,proj) + mlp
        att = 2 * n * d * (2 if cross else 1)  # q k^T and attn v, per token
        return n * (lin + att)

    de, dd = cfg.enc_embed_dim, cfg.dec_embed_dim
    enc = n * 3 * p * p * de + cfg.enc_depth * block(de, int(de * cfg.mlp_ratio), False)
    dec = 2 * (n * de * dd + cfg.dec_depth * block(dd, int(dd * cfg.mlp_ratio), True))
    nc = cfg.num_channels
    if cfg.head_type == "linear":
        head = n * dd * nc * p * p
    else:
        c = cfg.dpt_layer_dims
        f = cfg.dpt_feature_dim
        dims = [de if k == 0 else dd for k in cfg.dpt_hooks]
        head = n * sum(dims[k] * c[k] for k in range(4))  # 1x1 convs
        head += n * c[0] * c[0] * 16 + n * c[1] * c[1] * 4  # ConvTranspose k4 / k2 (per input pixel)
        h3, w3 = -(-ht // 2), -(-wt // 2)
        head += h3 * w3 * c[3] * c[3] * 9
        sizes = [(4 * ht, 4 * wt), (2 * ht, 2 * wt), (ht, wt), (h3, w3)]
        head += sum(a * b * c[k] * f * 9 for k, (a, b) in enumerate(sizes))  # layer_rn
        for k, (a, b) in enumerate(sizes):  # refinenets: RCUs (2 convs each), out_conv at low res
            a, b = (ht, wt) if k == 3 else (a, b)
            rcus = 1 if k == 3 else 2
            head += a * b * f * f * (9 * 2 * rcus + 1)
        head += (8 * ht) * (8 * wt) * f * (f // 2) * 9  # head.0 at H/2
        head += h * w * ((f // 2) * cfg.dpt_last_dim * 9 + cfg.dpt_last_dim * nc)  # head.2, head.4
    return {"encoder": 2.0 * enc, "decoder": 2.0 * dec, "heads": 2.0 * 2 * head}


def network_flops(cfg, h: int, w: int, batch: int, symmetrized: bool) -> float:
    """FLOPs of one forward over `batch` pairs (each image encoded once when symmetrized)."""
    f = flop_parts(cfg, h, w)
    n_enc = batch if symmetrized else 2 * batch  # images encoded
    return n_enc * f["encoder"] + batch * (f["decoder"] + f["heads"])


def matmul_gflops(n: int = 3072, runs: int = 3) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x, y: jnp.dot(x, y, precision=jax.lax.Precision.HIGHEST))
    f(a, a).block_until_ready()
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        f(a, a).block_until_ready()
        ts.append(time.perf_counter() - t)
    return 2 * n**3 / statistics.median(ts) / 1e9


def random_params(model, img, ts, seed: int = 0):
    """Params with the model's shapes: LayerNorm scale 1, biases 0, weights 0.02 * N(0, 1).

    Cheaper than model.init (which traces and compiles a forward pass); values do not change
    the cost."""
    shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), img, img, ts, ts))["params"]
    # one random block tiled over every weight: fast for 570 M parameters
    pool = 0.02 * np.random.default_rng(seed).standard_normal(1 << 20, np.float32)

    def make(path, leaf):
        name = jax.tree_util.keystr(path[-1:])
        if "scale" in name:
            return jnp.ones(leaf.shape, leaf.dtype)
        if "bias" in name:
            return jnp.zeros(leaf.shape, leaf.dtype)
        return jnp.asarray(np.resize(pool, leaf.shape))

    return jax.tree_util.tree_map_with_path(make, shapes)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="ViTLarge_BaseDecoder_512_dpt")
    ap.add_argument("--height", type=int, default=288)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--runs", type=int, default=3, help="timed runs after the first call (median reported)")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--no-scan", action="store_true", help="unrolled stacks (longer compile)")
    ap.add_argument("--video", type=int, default=0, metavar="N",
                    help="pairwise_inference over an N-frame scene graph, encode_once on vs off")
    ap.add_argument("--graph", default="swinstride-5", help="scene graph for --video")
    ap.add_argument("--batch-size", type=int, default=2, help="pairwise_inference batch size for --video")
    ap.add_argument("--project", type=int, default=65, help="--video: extrapolate the ratio to this many frames")
    ap.add_argument("--xla", default=None, metavar="SETS",
                    help="XLA:CPU option sets (monst3r_jax.jit.OPTION_SETS), e.g. 'default,tuned': with several, "
                         "each is compiled in this process and the timed calls alternate (side-by-side ratios)")
    ap.add_argument("--xla-default", action="store_true",
                    help="plain jax.jit with the backend's default options (same as --xla default)")
    args = ap.parse_args(argv)
    if args.runs < 1:
        ap.error("--runs must be >= 1")

    from monst3r_jax.config import model_config
    from monst3r_jax.model.croco import AsymmetricCroCo3DStereo

    cfg = model_config(args.config, dtype=args.dtype, scan=not args.no_scan)
    h, w = args.height, args.width
    if h % cfg.patch_size or w % cfg.patch_size:
        ap.error(f"--height/--width must be multiples of {cfg.patch_size}")
    model = AsymmetricCroCo3DStereo(cfg)
    small = jnp.zeros((1, 2 * cfg.patch_size, 2 * cfg.patch_size, 3), jnp.float32)
    sts = np.array([[2 * cfg.patch_size] * 2], np.int32)
    t0 = time.perf_counter()
    params = random_params(model, small, sts)
    t_init = time.perf_counter() - t0
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    if args.video:
        if args.video < 2 or args.batch_size < 2:
            ap.error("--video needs N >= 2 and --batch-size >= 2")
        return video_benchmark(args, cfg, model, params, n_params, t_init)

    rng = np.random.default_rng(0)
    a, b = (rng.uniform(-1, 1, size=(1, h, w, 3)).astype(np.float32) for _ in range(2))
    img1, img2 = jnp.asarray(np.concatenate([a, b])), jnp.asarray(np.concatenate([b, a]))
    ts = np.array([[h, w]] * 2, np.int32)
    from monst3r_jax.jit import option_sets

    fn = lambda p, x, y: model.apply({"params": p}, x, y, ts, ts, symmetrized=True)
    if args.xla_default or args.xla:
        try:
            sets = option_sets("default" if args.xla_default else args.xla)
        except ValueError as e:
            ap.error(str(e))
        if len(sets) > 1:
            return compare_xla(args, cfg, sets, fn, params, img1, img2)
        fwd = jax.jit(fn, compiler_options=next(iter(sets.values())))
    else:  # as inference.py: the network keeps XLA:CPU's defaults (BENCHMARKS.md, "XLA:CPU compiler options")
        fwd = jax.jit(fn)

    t0 = time.perf_counter()
    jax.block_until_ready(fwd(params, img1, img2))
    t_first = time.perf_counter() - t0
    times = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(params, img1, img2))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    flops = network_flops(cfg, h, w, batch=2, symmetrized=True)
    mm = matmul_gflops()
    rss_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux

    dev = jax.devices()[0]
    print(f"\n### Forward benchmark: {args.config} ({n_params:,} params), {h}x{w}, 1 symmetrized pair (B=2), "
          f"{args.dtype}\n")
    print(f"jax {jax.__version__}, {dev.platform} ({dev.device_kind}), {os.cpu_count()} CPUs visible, "
          f"init {t_init:.1f} s\n")
    print("| metric | value |")
    print("| --- | --- |")
    print(f"| first call (trace + compile + run) | {t_first:.2f} s |")
    print(f"| timed runs | {', '.join(f'{t:.2f}' for t in times)} s |")
    print(f"| median per symmetrized pair (B=2) | {med:.2f} s |")
    print(f"| per ordered pair | {med / 2:.2f} s |")
    print(f"| network FLOPs (analytic, matmul/conv) | {flops / 1e9:.1f} GFLOP |")
    print(f"| achieved | {flops / med / 1e9:.1f} GFLOP/s |")
    print(f"| float32 3072^3 matmul, same process | {mm:.1f} GFLOP/s |")
    print(f"| achieved / matmul | {flops / med / 1e9 / mm:.0%} |")
    print(f"| peak RSS | {rss_gib:.2f} GiB |")
    return 0


def compare_xla(args, cfg, sets: dict, fn, params, img1, img2) -> int:
    """Each option set compiled in this process; timed calls alternate set by set for `args.runs` rounds,
    so the ratios share the (shared, loaded) machine's conditions."""
    fwds, first, outs = {}, {}, {}
    for name, opts in sets.items():
        fwds[name] = jax.jit(fn, compiler_options=opts)
        t0 = time.perf_counter()
        outs[name] = jax.block_until_ready(fwds[name](params, img1, img2))
        first[name] = time.perf_counter() - t0
        print(f"[progress] {name}: first call {first[name]:.1f} s", file=sys.stderr, flush=True)
    times = {n: [] for n in sets}
    for r in range(args.runs):
        for name in sets:
            t0 = time.perf_counter()
            jax.block_until_ready(fwds[name](params, img1, img2))
            times[name].append(time.perf_counter() - t0)
            print(f"[progress] round {r}: {name} {times[name][-1]:.2f} s", file=sys.stderr, flush=True)
    ref = next(iter(sets))
    leaves = {n: jax.tree.leaves(o) for n, o in outs.items()}
    print(f"\n### XLA:CPU option sets side by side: {args.config}, {args.height}x{args.width}, 1 symmetrized pair "
          f"(B=2), {args.dtype}, {args.runs} alternating rounds, load average at end {os.getloadavg()[0]:.1f}\n")
    print(f"| option set | first call (s) | timed runs (s) | min (s) | median (s) | {ref} / set (median) | "
          f"{ref} / set (min) | max rel. diff vs {ref} |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in sets:
        t = times[name]
        diff = max(float(np.abs(np.asarray(a) - np.asarray(b)).max() / (np.abs(np.asarray(b)).max() + 1e-30))
                   for a, b in zip(leaves[name], leaves[ref]))
        print(f"| {name} `{sets[name]}` | {first[name]:.1f} | {', '.join(f'{x:.2f}' for x in t)} | {min(t):.2f} | "
              f"{statistics.median(t):.2f} | {statistics.median(times[ref]) / statistics.median(t):.2f}x | "
              f"{min(times[ref]) / min(t):.2f}x | {diff:.1e} |")
    return 0


def video_benchmark(args, cfg, model, params, n_params: int, t_init: float) -> int:
    from monst3r_jax.align.graph import make_pairs
    from monst3r_jax.inference import _batch_size, _compiled_decode, _compiled_encode, pairwise_inference

    h, w, n, bs = args.height, args.width, args.video, args.batch_size
    pairs = make_pairs(n, args.graph, symmetrize=True)
    e = len(pairs)
    rng = np.random.default_rng(0)
    frames = rng.uniform(-1, 1, size=(n, h, w, 3)).astype(np.float32)
    run = lambda imgs, prs, once: pairwise_inference(model, params, imgs, prs, batch_size=bs, progress=False,
                                                     encode_once=once)
    # warm-up on a 2-frame graph: the same compiled batch shapes as the full run (bs even, <= E, <= N)
    assert _batch_size(bs, e, 2) == _batch_size(bs, 2, 2) and _batch_size(bs, n, 1) == _batch_size(bs, 2, 1) == 2, \
        "use --batch-size 2"
    warm = {}
    for once in (False, True):
        t0 = time.perf_counter()
        run(frames[:2], np.array([(0, 1), (1, 0)]), once)
        warm[once] = time.perf_counter() - t0
        print(f"[progress] warm-up encode_once={once}: {warm[once]:.1f} s", file=sys.stderr, flush=True)
    timed, outs = {}, {}
    for once in (False, True):
        t0 = time.perf_counter()
        outs[once] = run(frames, pairs, once)
        timed[once] = time.perf_counter() - t0
        print(f"[progress] {e} pairs, encode_once={once}: {timed[once]:.1f} s", file=sys.stderr, flush=True)
    diff = max(float(np.abs(outs[True][k] - outs[False][k]).max() / np.abs(outs[False][k]).max()) for k in outs[True])
    # stage times on the already compiled batch functions (one batch of `bs` frames / pairs)
    ts_hw = (h, w)
    enc, _, _ = _compiled_encode(model, bs, h, w, ts_hw, 1)
    dec, _, _ = _compiled_decode(model, bs, h, w, ts_hw, ts_hw, 1)
    t0 = time.perf_counter()
    f, q = jax.block_until_ready(enc(params, jnp.asarray(frames[:bs])))
    t_enc = (time.perf_counter() - t0) / bs
    t0 = time.perf_counter()
    jax.block_until_ready(dec(params, f, q, f[::-1], q[::-1]))
    t_dec = (time.perf_counter() - t0) / bs
    fp = flop_parts(cfg, h, w)
    enc_share = fp["encoder"] / (fp["encoder"] + fp["decoder"] + fp["heads"])
    e_proj = len(make_pairs(args.project, args.graph, symmetrize=True))
    # symmetrized per-pair path: one encoded image per ordered pair; encode once: one per frame
    proj_old = e_proj * (t_enc + t_dec)
    proj_new = args.project * t_enc + e_proj * t_dec
    rss_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    tok_mb = (h // cfg.patch_size) * (w // cfg.patch_size) * cfg.enc_embed_dim * 4 / 1e6

    dev = jax.devices()[0]
    print(f"\n### Encode once per frame: {args.config} ({n_params:,} params), {h}x{w}, {args.dtype}, "
          f"{args.graph} over {n} frames = {e} directed pairs, batch {bs}\n")
    print(f"jax {jax.__version__}, {dev.platform} ({dev.device_kind}), {os.cpu_count()} CPUs visible, "
          f"init {t_init:.1f} s, load average at end {os.getloadavg()[0]:.1f}\n")
    print("| metric | encode_once=False (symmetrized per pair) | encode_once=True |")
    print("| --- | --- | --- |")
    print(f"| warm-up (2-frame graph, incl. compiles) | {warm[False]:.1f} s | {warm[True]:.1f} s |")
    print(f"| whole graph | {timed[False]:.1f} s | {timed[True]:.1f} s |")
    print(f"| **seconds per pair** | **{timed[False] / e:.2f}** | **{timed[True] / e:.2f}** |")
    print(f"| speed-up (off / on) | | **{timed[False] / timed[True]:.2f}x** |")
    print(f"| encoder runs | {e} images | {n} frames |")
    print(f"\nmax |on - off| / max |off| over the four outputs: {diff:.1e}\n")
    print("| FLOP split (analytic, matmul/conv) | GFLOP | share of one ordered pair with its own encode |")
    print("| --- | --- | --- |")
    for k, v in fp.items():
        unit = "per image" if k == "encoder" else "per pair"
        print(f"| {k} ({unit}) | {v / 1e9:.1f} | {v / sum(fp.values()):.0%} |")
    print(f"\nmeasured stage time: encoder {t_enc:.2f} s per frame, decoder + heads {t_dec:.2f} s per pair "
          f"(one batch of {bs}); encoder share of FLOPs {enc_share:.0%}, of time {t_enc / (t_enc + t_dec):.0%}\n")
    print(f"projected for {args.project} frames ({args.graph}, {e_proj} pairs): {proj_old / e_proj:.2f} vs "
          f"{proj_new / e_proj:.2f} s per pair = {proj_old / proj_new:.2f}x; kept tokens "
          f"{tok_mb:.1f} MB/frame, {args.project * tok_mb:.0f} MB. Peak RSS {rss_gib:.2f} GiB.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
