"""`monst3r-jax demo` end to end on a small synthetic clip, scored against its exact ground truth."""

import numpy as np
import pytest

from monst3r_jax.cli import main
from monst3r_jax.commands.demo import BUNDLED

pytestmark = pytest.mark.slow


def test_demo_runs_and_is_accurate(tmp_path, capsys):
    out = tmp_path / "demo"
    # --simulate: the thresholds below are for simulated predictions, not for the bundled small model
    assert main(["demo", "--output", str(out), "--simulate"]) == 0
    text = capsys.readouterr().out
    assert "accuracy vs ground truth" in text and "SIMULATED predictions" in text
    meta = dict(line.split(": ", 1) for line in (out / "demo.txt").read_text().splitlines())
    # simulated predictions carry ~1% depth noise and a few percent distortion. Measured on this default
    # configuration (room_handheld, 10 frames, 64x96): ATE 0.042 after the MST init -> 0.015 after alignment
    # (trajectory span 0.15 m), RPE rot 0.43 deg, AbsRel 0.0073. Thresholds: about 2x those values.
    assert float(meta["ATE"]) < 0.03
    assert float(meta["RPE rot (deg)"]) < 1.0
    assert float(meta["AbsRel (median scale)"]) < 0.015
    assert (out / "report.html").exists() and np.loadtxt(out / "pred_traj.txt").shape == (10, 8)
    # a second run may replace its own previous output, but never a foreign folder
    assert main(["demo", "--output", str(out), "--frames", "4", "--solver", "adam"]) == 0
    if BUNDLED.exists():  # without --simulate the bundled network runs, and the demo says so
        assert "REAL network predictions from the bundled small model" in capsys.readouterr().out
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x.txt").write_text("keep me")
    assert main(["demo", "--output", str(foreign)]) == 2
    assert (foreign / "x.txt").read_text() == "keep me"
