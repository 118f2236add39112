#!/usr/bin/env python
"""PnP-RANSAC benchmark: our jitted, vmapped JAX ``pnp_ransac`` vs a Python loop over cv2.solvePnPRansac.

Problems: pred2 of directed edges (i, j) of the bench scenes, decoded exactly with the bench's
``tools/pred_sim.py`` (frame j's points in camera i's frame, with the simulated network errors and
outliers), mask conf2 > 3 (the official MST init threshold), integer pixel grid, pp = (W/2, H/2), known
focal = the scene's GT focal. Ground truth: c2w of camera j in camera i's frame, translation times the
pair scale. Both methods get the same hypothesis count (cv2 ``iterationsCount``, our ``num_hypotheses``),
5 px threshold; cv2 uses SOLVEPNP_SQPNP like the official code.

    python benchmarks/pnp.py                      # 600 pairs at 144x256, counts 10 and 100
    python benchmarks/pnp.py --pairs 60 --iters 100   # quick
    python benchmarks/pnp.py --upsample 2         # 288x512 (pointmaps bilinearly resampled, focal x 2)
    python benchmarks/pnp.py --seed 1 --pairs 400 # another pair selection (held-out check)
    python benchmarks/pnp.py --pairs 0 --repeats 1  # every bench edge (1160 pairs), accuracy with bootstrap CIs
    python benchmarks/pnp.py --xla default,tuned  # XLA:CPU option sets side by side (alternating rounds)
    python benchmarks/pnp.py --xla-default        # plain jax.jit (the package default is jit.compiler_options())

Runs unchanged on GPU (JAX picks the default backend; cv2 is always CPU).
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import os
import pathlib
import statistics
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.geometry.pnp import PnPOptions, pnp_ransac
from monst3r_jax.jit import OPTION_SETS, compiler_options


def option_sets(spec):
    """--xla value -> {name: options}; None = the package's own choice, reported under the name 'package'."""
    from monst3r_jax.jit import option_sets as parse

    if spec is None:
        opts = compiler_options()
        name = next((n for n, o in OPTION_SETS.items() if o == opts), "package")
        return {name: opts}
    return parse(spec)

REPO = pathlib.Path(__file__).resolve().parents[1]
BENCH = REPO.parent / "shared" / "bench"
SCENES = ("room_orbit", "street_walk", "room_handheld", "hall_walk64")


def _pred_sim():
    spec = importlib.util.spec_from_file_location("pred_sim", BENCH / "tools" / "pred_sim.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def build_problems(n_pairs: int, upsample: int, seed: int = 0):
    """-> pts (B, H, W, 3) f32, mask (B, H, W), focal (B,), gt_c2w (B, 4, 4) f64. n_pairs <= 0: every edge."""
    ps = _pred_sim()
    per = -(-n_pairs // len(SCENES)) if n_pairs > 0 else 10**9
    rng = np.random.default_rng(seed)
    pts_l, msk_l, f_l, gt_l = [], [], [], []
    for name in SCENES:
        gt = np.load(BENCH / "scenes" / name / "gt.npz")
        pr = np.load(BENCH / "scenes" / name / "pred.npz")
        rows = rng.choice(len(pr["edges"]), size=min(per, len(pr["edges"])), replace=False)
        f = float(pr["focal"])
        for r in rows:
            i, j = (int(v) for v in pr["edges"][r])
            pts, conf = ps.decode_view(
                gt["depth"][j], gt["dynamic_mask"][j], f, pr["G"][r, 1], pr["C"][r, 1], pr["sz"][r, 1],
                pr["sxy"][r, 1], pr["p_out"][r, 1], pr["A"][r, 1], pr["seed"][r, 1], pr["scale"][r], 2,
            )
            T = np.linalg.inv(gt["c2w"][i]) @ gt["c2w"][j]
            T[:3, 3] *= pr["scale"][r]
            pts_l.append(pts), msk_l.append(conf > 3), f_l.append(f), gt_l.append(T)
    n_pairs = n_pairs if n_pairs > 0 else len(pts_l)
    pts, msk = np.stack(pts_l)[:n_pairs], np.stack(msk_l)[:n_pairs]
    focal, gt = np.array(f_l)[:n_pairs], np.stack(gt_l)[:n_pairs]
    if upsample > 1:
        # sample the maps at u / s (pp = W/2 scales with the image), focal x s
        from scipy.ndimage import map_coordinates

        B, H, W = msk.shape
        yy, xx = np.mgrid[: H * upsample, : W * upsample] / upsample
        up = np.empty((B, H * upsample, W * upsample, 3), np.float32)
        for b in range(B):
            for c in range(3):
                up[b, ..., c] = map_coordinates(pts[b, ..., c], [yy, xx], order=1, mode="nearest")
        msk = np.repeat(np.repeat(msk, upsample, 1), upsample, 2)
        pts, focal = up, focal * upsample
    return pts, msk, focal, gt


def pose_errors(c2w, gt):
    """(B, 4, 4) x2 -> rotation error (deg), translation error (pointmap units)."""
    dR = np.einsum("bji,bjk->bik", c2w[:, :3, :3], gt[:, :3, :3])
    cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(cos)), np.linalg.norm(c2w[:, :3, 3] - gt[:, :3, 3], axis=-1)


def paired_ci(ours, ref, stat, n_boot: int = 2000, seed: int = 0):
    """stat(ours) - stat(ref) and its 95% paired-bootstrap interval (pairs resampled jointly)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(ours), (n_boot, len(ours)))
    d = np.array([stat(ours[i]) - stat(ref[i]) for i in idx])
    return stat(ours) - stat(ref), np.percentile(d, 2.5), np.percentile(d, 97.5)


def run_cv2(pts, msk, focal, iters):
    """One pass of the cv2 loop -> c2w (B, 4, 4), success (B,), seconds (deterministic: same result each pass)."""
    B, H, W = msk.shape
    yy, xx = np.mgrid[:H, :W]
    pix = np.stack([xx, yy], -1).astype(np.float32)
    out = np.tile(np.eye(4), (B, 1, 1))
    ok = np.zeros(B, bool)
    t0 = time.perf_counter()
    for b in range(B):
        m = msk[b]
        if m.sum() < 4:
            continue
        K = np.array([[focal[b], 0, W / 2], [0, focal[b], H / 2], [0, 0, 1]], np.float32)
        s, rv, tv, _ = cv2.solvePnPRansac(pts[b][m], pix[m], K, None, iterationsCount=iters,
                                          reprojectionError=5.0, flags=cv2.SOLVEPNP_SQPNP)
        if s:
            w2c = np.eye(4)
            w2c[:3, :3], w2c[:3, 3] = cv2.Rodrigues(rv)[0], tv[:, 0]
            out[b], ok[b] = np.linalg.inv(w2c), True
    return out, ok, time.perf_counter() - t0


def jax_solver(pts, msk, focal, iters, chunk, compiler_options=None, **kwargs):
    """-> run() that solves every pair in jitted vmapped chunks and returns (c2w (B, 4, 4) f64, success (B,))."""
    B, H, W = msk.shape
    yy, xx = np.mgrid[:H, :W]
    pix = jnp.asarray(np.stack([xx, yy], -1).reshape(-1, 2), jnp.float32)
    pp = jnp.array([W / 2, H / 2], jnp.float32)
    options = PnPOptions(num_hypotheses=iters, **kwargs)

    def solve(p, m, f, keys):
        fn = lambda p1, m1, f1, k1: pnp_ransac(p1, pix, m1, f1, pp, k1, options)
        r = jax.vmap(fn)(p, m, f, keys)
        return r.c2w, r.success

    solve = jax.jit(solve, compiler_options=compiler_options)
    keys = jax.random.split(jax.random.key(0), B)
    nb = -(-B // chunk)
    pad = nb * chunk - B  # pad with copies so every chunk has the same shape (one compile)
    P = jnp.asarray(np.concatenate([pts, pts[:pad]]).reshape(nb, chunk, H * W, 3))
    M = jnp.asarray(np.concatenate([msk, msk[:pad]]).reshape(nb, chunk, H * W))
    F = jnp.asarray(np.concatenate([focal, focal[:pad]]).reshape(nb, chunk), jnp.float32)
    K = jnp.concatenate([keys, keys[:pad]]).reshape(nb, chunk)

    def run():
        outs = jax.block_until_ready([solve(P[c], M[c], F[c], K[c]) for c in range(nb)])
        c2w = np.concatenate([np.asarray(o[0]) for o in outs])[:B].astype(np.float64)
        return c2w, np.concatenate([np.asarray(o[1]) for o in outs])[:B]

    def first():
        t0 = time.perf_counter()
        jax.block_until_ready(solve(P[0], M[0], F[0], K[0]))
        return time.perf_counter() - t0

    return run, first


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=600)
    ap.add_argument("--iters", default="10,100", help="comma-separated hypothesis counts")
    ap.add_argument("--upsample", type=int, default=1, help="2 -> 288x512")
    ap.add_argument("--seed", type=int, default=0, help="pair selection seed (another seed = a held-out set)")
    ap.add_argument("--chunk", type=int, default=20, help="pairs per jitted vmapped call")
    ap.add_argument("--repeats", type=int, default=3, help="timing = best of this many runs (both methods)")
    ap.add_argument("--kw", default="{}", help="PnPOptions fields (pnp_ransac's settings) as a Python dict literal")
    ap.add_argument("--xla", default=None, metavar="SETS",
                    help="XLA:CPU option sets (monst3r_jax.jit.OPTION_SETS) to compare side by side, e.g. "
                         "'default,tuned' (default: the package's choice, monst3r_jax.jit.compiler_options)")
    ap.add_argument("--xla-default", action="store_true", help="plain jax.jit (same as --xla default)")
    a = ap.parse_args()
    if a.xla_default:
        a.xla = "default"
    try:
        kw = ast.literal_eval(a.kw)
        option_sets(a.xla or "default")
    except (ValueError, SyntaxError) as e:
        ap.error(str(e))
    t0 = time.perf_counter()
    pts, msk, focal, gt = build_problems(a.pairs, a.upsample, a.seed)
    B, H, W = msk.shape
    print(f"{B} pairs at {H}x{W}, mask conf>3: median {np.median(msk.mean((1, 2))) * 100:.0f}% of pixels "
          f"(built in {time.perf_counter() - t0:.0f} s); JAX backend: {jax.default_backend()}\n")
    sets = option_sets(a.xla)
    print(f"JAX option sets: {sets}; timings = min / median of {a.repeats} rounds, cv2 and every JAX set "
          f"alternating within each round (side by side in this process)\n")
    rows, cmp_rows, ci_rows = [], [], []
    for it in (int(v) for v in a.iters.split(",")):
        solvers = {n: jax_solver(pts, msk, focal, it, min(a.chunk, B), o, **kw) for n, o in sets.items()}
        t_first = {n: first() for n, (_, first) in solvers.items()}
        times = {"cv2": [], **{n: [] for n in sets}}
        res = {}
        for _ in range(a.repeats):
            c_cv, ok_cv, t = run_cv2(pts, msk, focal, it)
            times["cv2"].append(t)
            for n, (run, _) in solvers.items():
                res[n], t = timed(run)
                times[n].append(t)
        res["cv2"] = (c_cv, ok_cv)
        t_cv = min(times["cv2"])
        err_cv = pose_errors(c_cv, gt)
        for name in sets:
            err = pose_errors(res[name][0], gt)
            for k, what in ((0, "rotation"), (1, "translation")):
                for sname, stat in (("median", np.median), ("p90", lambda v: np.percentile(v, 90)),
                                    ("mean", np.mean)):
                    ci_rows.append((it, name, what, sname) + paired_ci(err[k], err_cv[k], stat))
        for name in ("cv2", *sets):
            c, ok = res[name]
            r, t = pose_errors(c, gt)
            label = "cv2 SQPNP loop" if name == "cv2" else f"ours jit+vmap ({name})"
            tt = min(times[name])
            rows.append((it, label, ok.mean(), np.median(r), np.percentile(r, 90), np.median(t),
                         np.percentile(t, 90), tt, t_first.get(name), t_cv / tt))
            if name != "cv2":
                cmp_rows.append((it, name, tt, statistics.median(times[name]), statistics.median(times["cv2"]),
                                 float(np.abs(c - res[next(iter(sets))][0]).max())))
    print("| N hyp | method | success | rot med (deg) | rot p90 | trans med | trans p90 | time (s) | "
          "first call (s) | speed-up vs cv2 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for it, name, ok, rm, r9, tm, t9, tt, tf, sp in rows:
        tf_s = "" if tf is None else f"{tf:.2f}"
        print(f"| {it} | {name} | {ok * 100:.1f}% | {rm:.3f} | {r9:.3f} | {tm:.4f} | {t9:.4f} | {tt:.2f} | "
              f"{tf_s} | {sp:.2f}x |")
    print("\ntrans in pointmap units (pair scale applied to the GT); time = all pairs, best of "
          f"{a.repeats} rounds (JAX: steady state, chunks of {min(a.chunk, B)}; first call = compile + one chunk).")
    ref = next(iter(sets))
    print(f"\n| N hyp | JAX set | min (s) | median (s) | cv2 median / median | {ref} / set (median) | "
          f"max abs c2w diff vs {ref} |")
    print("|---|---|---|---|---|---|---|")
    for it, name, tmin, tmed, cvmed, diff in cmp_rows:
        ref_med = next(r[3] for r in cmp_rows if r[0] == it and r[1] == ref)
        print(f"| {it} | {name} | {tmin:.2f} | {tmed:.2f} | {cvmed / tmed:.2f}x | {ref_med / tmed:.2f}x | {diff:.1e} |")
    print(f"\nOurs minus cv2 on the same {B} pairs, 95% paired-bootstrap interval (2000 resamples); negative = "
          "ours more accurate:\n")
    print("| N hyp | JAX set | error | statistic | ours - cv2 | 95% interval |")
    print("|---|---|---|---|---|---|")
    for it, name, what, sname, d, lo, hi in ci_rows:
        print(f"| {it} | {name} | {what} | {sname} | {d:+.4f} | [{lo:+.4f}, {hi:+.4f}] |")
    print(f"\nload average at end {os.getloadavg()[0]:.1f}")

if __name__ == "__main__":
    main()
