#!/usr/bin/env python3
"""Global alignment (objective + Adam) on the bench scenes, against the official runs.

For each scene: export the saved-pairs file with ``shared/bench/tools/export_pairs.py --flow`` (cached),
take the official MST init (``official/full.npz``: init_c2w, init_focals, init_depth_f16) and the official
self dynamic masks (``final_dynamic_mask``; our motion masks live elsewhere), fit the pair poses to that
init by weighted Procrustes (the last step of the official ``init_from_pts3d``), then run the Adam solver
with the demo settings. Prints the init/final loss next to the official ``curve_total``, ATE (Sim(3)
Umeyama of camera centres, RMSE, same code for both) and focal next to the official final state, and times.

Deviations from the official run: the init depth is the stored float16 copy, so the initial loss differs
from the official one by the float16 rounding; everything after the init is the official algorithm.

With ``--init mst`` the bench scenes start from our own MST init (``align.mst``) instead; ``--niter 0``
evaluates the init only. ``focal`` is the mean optimised focal (the init focal when niter is 0).

Usage: python benchmarks/align.py [--scenes fixture8,room_orbit,...] [--niter 300] [--chunk 8]
                                  [--init official|mst] [--cache DIR]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.adam import _loop_jit, adam_init  # AOT-compile the solver loop for timing
from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.mst import mst_init
from monst3r_jax.align.objective import make_align_data, objective
from monst3r_jax.align.pairs_io import load_pairs
from monst3r_jax.align.params import cam_to_world, encode_params, focal_values, from_official
from monst3r_jax.geometry.camera import depth_to_points, transform_points
from monst3r_jax.geometry.procrustes import rigid_points_registration

REPO = pathlib.Path(__file__).resolve().parents[1]
BENCH = pathlib.Path(os.environ.get("MONST3R_SHARED", REPO.parent / "shared")) / "bench"


def ate(est_c2w, gt_c2w) -> float:
    """RMSE of camera centres after a Sim(3) Umeyama alignment (evo APE translation, correct_scale)."""
    x, y = est_c2w[:, :3, 3].astype(np.float64), gt_c2w[:, :3, 3].astype(np.float64)
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    U, S, Vt = np.linalg.svd(yc.T @ xc / len(x))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (xc**2).sum(1).mean()
    err = y - (s * x @ R.T + (my - s * R @ mx))
    return float(np.sqrt((err**2).sum(1).mean()))


def export(scene: str, cache: pathlib.Path, frames: int = 0) -> pathlib.Path:
    out = cache / f"{scene}_flow{f'_N{frames}' if frames else ''}.npz"
    if not out.exists():
        cache.mkdir(parents=True, exist_ok=True)
        extra = ["--frames", str(frames)] if frames else []
        subprocess.run([sys.executable, str(BENCH / "tools" / "export_pairs.py"), str(BENCH / "scenes" / scene),
                        str(out), "--flow", *extra], check=True)
    return out


def init_params(pairs, off, cfg):
    """Official init poses/focals/depths + pair poses fitted by conf-weighted Procrustes (pred_i -> X_i)."""
    c2w, f = jnp.asarray(off["init_c2w"]), jnp.asarray(off["init_focals"])
    depth = jnp.asarray(off["init_depth_f16"].astype(np.float32))
    n, h, w = depth.shape
    pp = jnp.broadcast_to(jnp.array([w / 2.0, h / 2.0]), (n, 2))
    world = transform_points(c2w, depth_to_points(depth, f, pp)).reshape(n, h * w, 3)
    ei = pairs.edges[:, 0]
    s, R, T = jax.jit(jax.vmap(rigid_points_registration))(
        jnp.asarray(pairs.pts1.reshape(len(ei), h * w, 3)), world[ei], jnp.asarray(pairs.conf1.reshape(len(ei), -1)))
    return encode_params(c2w, f, depth, (R, T, s), shared_focal=cfg.shared_focal)


def _solve(p0, data, cfg):
    # loss before the first step (niter 0 would otherwise switch the flow term on at epoch 0)
    c0 = cfg.replace(niter=max(cfg.niter, 1))
    loss0 = float(jax.jit(objective, static_argnums=(2, 3))(p0, data, c0, 0)[0])
    if cfg.niter == 0:
        return dict(params=p0, loss0=loss0, lossN=loss0, compile_s=0.0, s_per_iter=float("nan"), flow_iters=0)
    # ahead-of-time compile of adam_solve's loop as one chunk of all iterations, so compile and run times are separate
    t0 = time.perf_counter()
    st, start, end = adam_init(p0), jnp.int32(0), jnp.int32(cfg.niter)
    run = _loop_jit.lower(p0, data, cfg, None, st, start, end, n_steps=cfg.niter).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    p, _, hist = run(p0, data, None, st, start, end)
    jax.block_until_ready(p)
    t_run = time.perf_counter() - t0
    return dict(params=p, loss0=loss0, lossN=float(hist["total"][-1]), compile_s=t_compile,
                s_per_iter=t_run / max(cfg.niter, 1), flow_iters=int((np.asarray(hist["flow_used"]) > 0).sum()))


def run_fixture(args):
    """The 8-frame objective-fixture problem (room_orbit frames 0-7), from the official state0: compare with
    sensitivity.json (official 300 iterations: ATE 0.02560 / 0.02563, focal 189.65)."""
    cfg = AlignConfig(niter=args.niter, chunk_size=args.chunk)
    fx = np.load(BENCH / "fixtures" / "objective_fixture.npz")
    t0 = time.perf_counter()
    pairs = load_pairs(export("room_orbit", pathlib.Path(args.cache), frames=8))
    order = [{tuple(e): k for k, e in enumerate(pairs.edges.tolist())}[tuple(e)] for e in fx["edges"].tolist()]
    for k in ("edges", "pts1", "conf1", "pts2", "conf2", "flow_ij", "flow_ji"):
        setattr(pairs, k, getattr(pairs, k)[order])  # the fixture's edge order (pw_poses rows follow it)
    assert np.array_equal(pairs.flow_ij, fx["flow_ij_f16"].astype(np.float32)), "flows differ from the fixture"
    data = make_align_data(pairs, cfg, dynamic_masks=fx["dynamic_masks"])
    keys = ("im_depthmaps", "im_poses", "im_focals", "pw_poses")
    p0 = from_official({k: fx[f"state0_{k}"] for k in keys}, pairs.hw)
    t_load = time.perf_counter() - t0
    gt = np.load(BENCH / "scenes" / "room_orbit" / "gt.npz")
    r = _solve(p0, data, cfg)
    p = r.pop("params")
    return dict(**r, scene="fixture8", E=pairs.n_edges, load_s=t_load, init_s=0.0,
                ate_init_off=ate(np.asarray(cam_to_world(p0)), gt["c2w"][:8]), loss0_off=float(fx["curve_total"][0]),
                lossN_off=float("nan"), ate_init=ate(np.asarray(cam_to_world(p0)), gt["c2w"][:8]),
                ate=ate(np.asarray(cam_to_world(p)), gt["c2w"][:8]), ate_off=0.025596,
                focal=float(np.mean(focal_values(p))), focal_off=189.6495, focal_gt=float(gt["K"][0, 0]),
                flow_iters_off=-1)


def run_scene(scene, args):
    cfg = AlignConfig(niter=args.niter, chunk_size=args.chunk)
    t0 = time.perf_counter()
    pairs = load_pairs(export(scene, pathlib.Path(args.cache)))
    off = np.load(BENCH / "scenes" / scene / "official" / "full.npz")
    gt = np.load(BENCH / "scenes" / scene / "gt.npz")
    data = make_align_data(pairs, cfg, dynamic_masks=off["final_dynamic_mask"])
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    if args.init == "mst":
        m = mst_init(pairs, cfg)
        p0, init_c2w = m.params, np.asarray(cam_to_world(m.params))
    else:
        p0, init_c2w = init_params(pairs, off, cfg), off["init_c2w"]
    t_init = time.perf_counter() - t0
    r = _solve(p0, data, cfg)
    p = r.pop("params")
    full = cfg.niter == len(off["curve_total"])  # official curves are for niter 300
    return dict(**r, scene=scene, E=pairs.n_edges, load_s=t_load, loss0_off=float(off["curve_total"][0]),
                lossN_off=float(off["curve_total"][-1]) if full else float("nan"),
                init_s=t_init, ate_init=ate(init_c2w, gt["c2w"]), ate_init_off=ate(off["init_c2w"], gt["c2w"]),
                ate=ate(np.asarray(cam_to_world(p)), gt["c2w"]),
                ate_off=ate(off["final_c2w"], gt["c2w"]), focal=float(np.mean(focal_values(p))),
                focal_off=float(np.mean(off["final_focals"])), focal_gt=float(gt["K"][0, 0]),
                flow_iters_off=int((off["curve_flow_returned"] > 0).sum()) if full else -1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="fixture8,room_orbit,street_walk,room_handheld",
                    help="comma list; 'fixture8' = the 8-frame objective-fixture problem from its state0")
    ap.add_argument("--niter", type=int, default=300, help="schedule length (official curves need 300)")
    ap.add_argument("--chunk", type=int, default=8, help="edges per objective chunk")
    ap.add_argument("--init", choices=("official", "mst"), default="official",
                    help="bench scenes: start from the official MST init state or from our mst_init")
    ap.add_argument("--cache", default="/tmp/monst3r_align_bench", help="where exported pairs files go")
    args = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; niter {args.niter}, chunk {args.chunk}, "
          f"init {args.init}")
    cols = ("scene", "E", "loss0", "loss0_off", "lossN", "lossN_off", "ate_init", "ate_init_off", "ate",
            "ate_off", "focal", "focal_off", "focal_gt", "flow_iters", "flow_iters_off", "load_s", "init_s",
            "compile_s", "s_per_iter")
    print(" | ".join(cols))
    for scene in args.scenes.split(","):
        r = run_fixture(args) if scene == "fixture8" else run_scene(scene, args)
        print(" | ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols), flush=True)


if __name__ == "__main__":
    main()
