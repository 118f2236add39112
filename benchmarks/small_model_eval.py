"""Held-out accuracy of the bundled small model (or any orbax model folder) on unseen synthetic clips.

    python benchmarks/small_model_eval.py [--model monst3r_jax/assets/small_model] [--scenes 12] [--seed0 30000]

Clips: `make_scene(kind, 10 frames, 64x96, seed=seed0 + i)`, kinds cycling room_handheld / room_orbit /
street_walk (training used seeds 1000..1119, its held-out eval 11000..11003). Pairs: every (i, j) with
j - i in {1, 3, 5, 7, 9} (the demo's swinstride-5 gaps), both orders. Per pair, float64 numpy:
- depth AbsRel / delta<1.25 of view 1's predicted z (its own camera) after per-image median scaling;
- pointmap rel. error: mean ||s P - P_gt|| / ||P_gt|| over both views' pixels in view 1's camera, with the
  least-squares scale s shared by the pair (the network's scale is arbitrary).
The same numbers for the untrained network (same config, init seed 0) show what training bought.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
KINDS = ("room_handheld", "room_orbit", "street_walk")


def gt_points_in_cam1(depth2: np.ndarray, K: np.ndarray, c2w1: np.ndarray, c2w2: np.ndarray) -> np.ndarray:
    """(H, W) depth of view 2 -> (H, W, 3) its points in view 1's camera frame (float64)."""
    H, W = depth2.shape
    u, v = np.meshgrid(np.arange(W) + 0.0, np.arange(H) + 0.0)
    z = depth2.astype(np.float64)
    pc = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
    T = np.linalg.inv(c2w1) @ c2w2
    return pc @ T[:3, :3].T + T[:3, 3]


def pair_metrics(pts1, pts2, gt1, gt2, d1) -> dict:
    """pts*/gt*: (H, W, 3) in view 1's camera; d1: (H, W) view 1 GT depth (0 = invalid)."""
    v1 = d1 > 0
    z, g = pts1[..., 2].astype(np.float64)[v1], d1.astype(np.float64)[v1]
    zs = z * np.median(g) / max(np.median(z), 1e-12)
    absrel = float(np.mean(np.abs(zs - g) / g))
    delta = float(np.mean(np.maximum(zs / g, g / np.maximum(zs, 1e-12)) < 1.25))
    P = np.concatenate([pts1.reshape(-1, 3), pts2.reshape(-1, 3)]).astype(np.float64)
    G = np.concatenate([gt1.reshape(-1, 3), gt2.reshape(-1, 3)])
    ok = np.isfinite(G).all(1) & (np.linalg.norm(G, axis=1) > 0)
    s = np.sum(P[ok] * G[ok]) / max(np.sum(P[ok] ** 2), 1e-12)
    rel = float(np.mean(np.linalg.norm(s * P[ok] - G[ok], axis=1) / np.linalg.norm(G[ok], axis=1)))
    return {"abs_rel": absrel, "delta_1_25": delta, "pts_rel": rel}


def constant_depth(sc, i):
    """Baseline: view 1 as a fronto-parallel plane at depth 1 (AbsRel of 'no depth information')."""
    K, (H, W) = sc.K, sc.depth.shape[1:]
    u, v = np.meshgrid(np.arange(W) + 0.0, np.arange(H) + 0.0)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)


def evaluate(model, params, scenes, gaps=(1, 3, 5, 7, 9)) -> dict:
    """model=None: the constant-depth baseline (view 2 taken as view 1's plane too)."""
    from monst3r_jax.inference import pairwise_inference

    rows = []
    for sc in scenes:
        n = len(sc.rgb)
        edges = np.array([(i, i + g) for g in gaps for i in range(n - g)], np.int32)
        edges = np.concatenate([edges, edges[:, ::-1]])
        img = (sc.rgb.astype(np.float32) / 255.0 - 0.5) / 0.5
        out = pairwise_inference(model, params, img, edges, progress=False) if model is not None else None
        for k, (i, j) in enumerate(edges):
            gt1 = gt_points_in_cam1(sc.depth[i], sc.K, sc.c2w[i], sc.c2w[i])
            gt2 = gt_points_in_cam1(sc.depth[j], sc.K, sc.c2w[i], sc.c2w[j])
            p1, p2 = (out["pts1"][k], out["pts2"][k]) if out is not None else (constant_depth(sc, i),) * 2
            rows.append(pair_metrics(p1, p2, gt1, gt2, sc.depth[i]))
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} | {"pairs": len(rows)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(ROOT / "monst3r_jax" / "assets" / "small_model"))
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--seed0", type=int, default=30_000)
    ap.add_argument("--no-untrained", action="store_true")
    a = ap.parse_args(argv)

    import jax

    from monst3r_jax.data.synthetic import make_scene
    from monst3r_jax.io.checkpoint import load_model
    from monst3r_jax.model.croco import AsymmetricCroCo3DStereo

    scenes = [make_scene(KINDS[i % 3], 10, 64, 96, seed=a.seed0 + i) for i in range(a.scenes)]
    model, params = load_model(a.model)
    t = time.perf_counter()
    res = {"trained": evaluate(model, params, scenes)}
    res["seconds"] = round(time.perf_counter() - t, 1)
    if not a.no_untrained:
        p = model.config.patch_size
        img = np.zeros((1, 2 * p, 2 * p, 3), np.float32)
        ts = np.array([[2 * p, 2 * p]], np.int32)
        init = AsymmetricCroCo3DStereo(model.config).init(jax.random.PRNGKey(0), img, img, ts, ts)["params"]
        res["untrained"] = evaluate(model, init, scenes)
    res["constant_depth"] = evaluate(None, None, scenes)
    n = sum(x.size for x in jax.tree.leaves(params))
    res["params"] = int(n)
    res["scenes"] = f"{a.scenes} clips, seeds {a.seed0}..{a.seed0 + a.scenes - 1}"
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
