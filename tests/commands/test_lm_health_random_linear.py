"""The LM on a random-weight linear-head checkpoint (issue 21: it diverged to NaN there and the GLB writer then
refused the point set): grayscale frames of mixed orientation at 224 through `reconstruct --solver lm`. The run
must complete with every output finite, the GLB written, and the solve's stop reason reported (with a health
warning when the stop was a non-finite one)."""

import json

import numpy as np
import PIL.Image
from conftest import shared_path

from monst3r_jax.cli import main
from monst3r_jax.outputs import MARKER


def test_random_linear_head_lm_run_is_finite_and_complete(tmp_path, capsys):
    weights = shared_path("fixtures", "model", "tiny_linear", "checkpoint.pth")  # random init (seed 0)
    clip = tmp_path / "clip"
    clip.mkdir()
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:96, 0:96]
    for i, (h, w) in enumerate([(64, 96), (96, 64), (64, 96)]):  # landscape, portrait, landscape
        g = 127 + 90 * np.sin(xx[:h, :w] / (6 + i) + i) * np.cos(yy[:h, :w] / 5) + rng.normal(0, 8, (h, w))
        PIL.Image.fromarray(np.clip(g, 0, 255).astype(np.uint8), mode="L").save(clip / f"{i:03d}.png")
        (tmp_path / "masks").mkdir(exist_ok=True)  # all static: no mask stages, one solve (the one under test)
        np.save(tmp_path / "masks" / f"{i:03d}.npy", np.zeros((h, w), bool))
    out = tmp_path / "out"
    argv = ["reconstruct", str(clip), "--weights", str(weights), "--output", str(out), "--size", "224",
            "--solver", "lm", "--log-json", "--masks", str(tmp_path / "masks")]
    assert main(argv) == 0
    events = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    solves = [e for e in events if e["event"] == "solve" and e["solver"] == "lm"]
    stops = {"converged", "max_iters", "damping_limit", "rejects", "non_finite"}
    assert solves and all(e["stop"] in stops and np.isfinite(e["objective"]) for e in solves), solves
    assert (out / "scene.glb").stat().st_size > 0
    traj, K = np.loadtxt(out / "pred_traj.txt"), np.loadtxt(out / "pred_intrinsics.txt")
    depth = np.stack([np.load(out / f"frame_{i:04d}.npy") for i in range(3)])
    assert traj.shape == (3, 8) and depth.shape == (3, 224, 224)
    assert all(np.isfinite(a).all() for a in (traj, K, depth))
    (summary,) = [e for e in events if e["event"] == "summary"]
    assert summary["solver stop"] == solves[-1]["stop"]
    # the warnings (summary and marker file) say what is wrong with this result: on these random weights the
    # focal collapses (18 LM iterations to 'converged', focal ~0 px: measured), and a non-finite stop would be named
    warnings = json.loads((out / MARKER).read_text()).get("warnings", [])
    assert summary.get("warnings", []) == warnings
    f = K.reshape(-1, 3, 3)[:, 0, 0]
    assert any("implausible focal" in w for w in warnings) == bool((f < 0.2 * np.hypot(224, 224)).any()
                                                                   or (f > 3 * np.hypot(224, 224)).any())
    assert any("stop: non_finite" in w for w in warnings) == (solves[-1]["stop"] == "non_finite"), warnings
