"""`monst3r-jax eval --benchmark synthetic` on the first 8 frames of one bench scene: saved pairs exported by
the bench's export_pairs.py (no --flow), our global alignment (a few iterations: the numbers are not the
point), and the ours-vs-official table whose rows must equal the metrics recomputed from the written folder."""

import json

import numpy as np
import pytest
from conftest import shared_path

from monst3r_jax.cli import main
from monst3r_jax.eval.runner import SYNTHETIC_DEPTH, evaluate_output, load_synthetic_gt

pytestmark = pytest.mark.slow

SCENE, N = "room_orbit", 8


@pytest.mark.parametrize("solver", ["adam"])
def test_synthetic_8_frames_table_matches_outputs(tmp_path, solver):
    scenes = shared_path("bench", "scenes")
    shared_path("bench", "tools", "export_pairs.py")
    out = tmp_path / "out"
    argv = ["eval", "--benchmark", "synthetic", "--data", str(scenes), "--output", str(out), "--seq", SCENE,
            "--frames", str(N), "--solver", solver, "--niter", "4"]
    assert main(argv) == 0
    with np.load(out / "_pairs" / f"{SCENE}_N{N}.npz") as p:
        assert p["images"].shape[0] == N and "flow_ij" not in p.files  # our own DIS flow is computed
    seq_out = out / SCENE
    assert np.loadtxt(seq_out / "pred_traj.txt").shape == (N, 8)
    c2w, depth = load_synthetic_gt(scenes / SCENE)
    ref = evaluate_output(seq_out, c2w[:N], depth[:N], SYNTHETIC_DEPTH)
    run = json.loads((seq_out / "run.json").read_text())
    assert run["solver"] == solver and run["frames"] == N and run["edges"] == 32  # bench README §6: E = 32
    tj = json.loads((out / "table_synthetic_vs_official.json").read_text())
    ours = tj["ours"][SCENE]
    expect = {"ate": ref["pose"]["ate"], "rpe_trans": ref["pose"]["rpe_trans"], "rpe_rot": ref["pose"]["rpe_rot"],
              "abs_rel_ss": ref["depth"]["lad2"]["abs_rel"], "abs_rel_s": ref["depth"]["median"]["abs_rel"]}
    assert {k: ours[k] for k in expect} == pytest.approx(expect, rel=1e-9)
    assert ours["wall_s"] == run["wall_s"] and ours["peak_rss_mb"] == run["peak_rss_mb"] > 0
    # the official row is the stored full run (24 frames), flagged as not comparable
    summary = json.loads(shared_path("bench", "results_summary.json").read_text())
    off = next(r for r in summary if (r["scene"], r["run"], r["state"]) == (SCENE, "full", "final"))
    assert tj["official"][SCENE]["ate"] == off["ATE"] and tj["official"][SCENE]["abs_rel_s"] == off["AbsRel_s"]
    md = (out / "table_synthetic_vs_official.md").read_text()
    assert f"| {SCENE} | ours ({solver}, 4 it) | {expect['ate']:.4f} | {expect['rpe_trans']:.4f} |" in md
    assert f"| {SCENE} | official (Adam 300) | {off['ATE']:.4f} |" in md
    assert "first 8 frames" in tj["note"]
