"""The bundled small model (monst3r_jax/assets/small_model, configs/small_synthetic.py): it loads, fits the
size budget, and on a held-out synthetic pair its pointmaps are far closer to the ground truth than the
untrained network's (same config, random init) — both computed here, float64 numpy metrics."""

import glob
import json

import jax
import numpy as np
import pytest

from monst3r_jax.commands.demo import BUNDLED
from monst3r_jax.data.synthetic import make_scene
from monst3r_jax.io.checkpoint import load_model
from monst3r_jax.model.croco import AsymmetricCroCo3DStereo

# Held-out clip: training used seeds 1000..1119 (eval 11000..11003), the demo seed 0.
SEED, PAIR = 40_000, (2, 7)
# Bounds: the bundled model measured 0.166 / 0.160 on this pair (0.306 / 0.216 mean over 600 held-out pairs,
# BENCHMARKS.md "Bundled small model"), so ~1.3-1.5x margin; the untrained network (1.00 / >100) and a
# constant-depth plane must miss them (asserted below, not assumed).
PTS_REL_BOUND = 0.25  # mean ||s P - P_gt|| / ||P_gt||, both views, least-squares scale
ABS_REL_BOUND = 0.20  # view-1 depth AbsRel after median scaling


def _gt_in_cam1(depth2, K, c2w1, c2w2):
    """(H, W) depth of view 2 -> (H, W, 3) float64 points in view 1's camera."""
    H, W = depth2.shape
    u, v = np.meshgrid(np.arange(W) + 0.0, np.arange(H) + 0.0)
    z = depth2.astype(np.float64)
    pc = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
    T = np.linalg.inv(c2w1) @ c2w2
    return pc @ T[:3, :3].T + T[:3, 3]


def _metrics(pts1, pts2, gt1, gt2, d1):
    """pts_rel (scale-invariant pointmap error of the pair) and view-1 depth AbsRel (median scaling)."""
    P = np.concatenate([pts1.reshape(-1, 3), pts2.reshape(-1, 3)]).astype(np.float64)
    G = np.concatenate([gt1.reshape(-1, 3), gt2.reshape(-1, 3)])
    ok = np.linalg.norm(G, axis=1) > 0
    s = np.sum(P[ok] * G[ok]) / np.sum(P[ok] ** 2)
    pts_rel = np.mean(np.linalg.norm(s * P[ok] - G[ok], axis=1) / np.linalg.norm(G[ok], axis=1))
    v = d1 > 0
    z, g = np.asarray(pts1[..., 2], np.float64)[v], d1.astype(np.float64)[v]
    zs = z * np.median(g) / np.median(z)
    return float(pts_rel), float(np.mean(np.abs(zs - g) / g))


@pytest.fixture(scope="module")
def bundled():
    if not BUNDLED.is_dir():
        pytest.fail(f"{BUNDLED} is missing: the package must ship the small model")
    return load_model(BUNDLED)


@pytest.fixture(scope="module")
def clip():
    return make_scene("room_handheld", 10, 64, 96, seed=SEED)


def test_metric_helpers_on_exact_geometry(clip):
    i, j = PAIR
    gt1 = _gt_in_cam1(clip.depth[i], clip.K, clip.c2w[i], clip.c2w[i])
    gt2 = _gt_in_cam1(clip.depth[j], clip.K, clip.c2w[i], clip.c2w[j])
    # view 1's points project back onto its own pixel grid (pinhole, 1e-9 px)
    uv = gt1[..., :2] / gt1[..., 2:] * np.diag(clip.K)[:2] + clip.K[:2, 2]
    u, v = np.meshgrid(np.arange(96.0), np.arange(64.0))
    np.testing.assert_allclose(uv, np.stack([u, v], -1), atol=1e-9)
    # ground truth at any scale scores zero (scale invariance); a 10 % depth bias of view 1 does not
    assert _metrics(2.5 * gt1, 2.5 * gt2, gt1, gt2, clip.depth[i]) == pytest.approx((0.0, 0.0), abs=1e-9)
    bent = gt1 * np.where(np.arange(96) < 48, 1.0, 1.1)[None, :, None]
    assert _metrics(bent, gt2, gt1, gt2, clip.depth[i])[1] > 0.02


def test_package_data_ships_every_bundled_file():
    """`pip install .` (non-editable) copies package-data globs only: each bundled file must match one."""
    tomllib = pytest.importorskip("tomllib")  # python >= 3.11
    root = BUNDLED.parents[1]
    cfg = tomllib.loads((root.parent / "pyproject.toml").read_text())
    globs = cfg["tool"]["setuptools"]["package-data"]["monst3r_jax"]
    shipped = {p for g in globs for p in glob.glob(str(root / g), recursive=True)}
    files = [str(f) for f in BUNDLED.rglob("*") if f.is_file()]
    assert files and not [f for f in files if f not in shipped], globs


def test_bundled_model_beats_untrained(bundled, clip):
    model, params = bundled
    size = sum(f.stat().st_size for f in BUNDLED.rglob("*") if f.is_file())
    assert size <= 10e6, f"bundled model is {size / 1e6:.1f} MB (budget 10 MB)"
    info = json.loads((BUNDLED / "training.json").read_text())
    assert tuple(info["resolution_hw"]) == (64, 96)
    assert SEED not in range(*info["train_seeds"])

    # both orders of the pair in one batch, one compiled forward for both parameter sets
    edges = [PAIR, PAIR[::-1]]
    img = (clip.rgb.astype(np.float32) / 255.0 - 0.5) / 0.5
    ts = np.array([[64, 96]] * 2, np.int32)
    v1, v2 = (np.stack([img[e[k]] for e in edges]) for k in (0, 1))
    fwd = jax.jit(lambda prm: model.apply({"params": prm}, v1, v2, ts, ts))
    gts = [(_gt_in_cam1(clip.depth[a], clip.K, clip.c2w[a], clip.c2w[a]),
            _gt_in_cam1(clip.depth[b], clip.K, clip.c2w[a], clip.c2w[b]), clip.depth[a]) for a, b in edges]

    p = model.config.patch_size
    z, tp = np.zeros((1, p, p, 3), np.float32), np.array([[p, p]], np.int32)
    net = AsymmetricCroCo3DStereo(model.config)
    # jitted: eager flax init of the scanned stacks dispatches thousands of small ops (~5x slower)
    untrained = jax.jit(lambda k: net.init(k, z, z, tp, tp))(jax.random.PRNGKey(0))["params"]
    scores = {}
    for name, prm in (("trained", params), ("untrained", untrained)):
        pred1, pred2 = fwd(prm)
        pts1, pts2 = np.asarray(pred1["pts3d"]), np.asarray(pred2["pts3d_in_other_view"])
        assert pts1.shape == (2, 64, 96, 3) and np.isfinite(pts1).all() and np.isfinite(pts2).all()
        scores[name] = np.mean([_metrics(pts1[k], pts2[k], *gts[k]) for k in range(2)], axis=0)  # (pts_rel, abs_rel)
    tr, un = scores["trained"], scores["untrained"]
    # no-information baseline: view 1 as a fronto-parallel plane (AbsRel = spread of its depth around the median)
    d = clip.depth[PAIR[0]].astype(np.float64)
    flat = np.mean(np.abs(np.median(d) - d) / d)
    assert tr[1] < ABS_REL_BOUND <= flat, f"abs_rel trained {tr[1]:.3f} constant depth {flat:.3f}"
    assert tr[0] < PTS_REL_BOUND <= un[0], f"pts_rel trained {tr[0]:.3f} untrained {un[0]:.3f}"
    assert tr[1] < ABS_REL_BOUND <= un[1], f"abs_rel trained {tr[1]:.3f} untrained {un[1]:.3f}"
