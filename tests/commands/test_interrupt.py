"""Ctrl-C while `reconstruct` writes its output folder (a real process, the bundled small model, a 2-frame
synthetic clip): one "interrupted" line, exit 130, the previous output or the new one complete, and no
temporary folder left behind (the writer threads must not re-create it after the clean-up)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import PIL.Image

from monst3r_jax.outputs import MARKER, Reconstruction, write_output_folder

REPO = Path(__file__).resolve().parents[2]


def _default_sigint() -> None:
    """In the child before exec: SIGINT to its default, so Python installs its KeyboardInterrupt handler even
    when this process was started with SIGINT ignored (a shell's background job)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _previous_output(out: Path) -> None:
    n, h, w = 3, 16, 16
    k = np.tile(np.array([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]), (n, 1, 1))
    ones = np.ones((n, h, w))
    write_output_folder(out, Reconstruction(images=np.zeros((n, h, w, 3), np.uint8), c2w=np.tile(np.eye(4), (n, 1, 1)),
                                            intrinsics=k, depths=ones, conf=2 * ones, init_conf=2 * ones,
                                            dynamic_masks=ones > 1, meta={"frames": n}),
                        glb=False, colmap=False, report=False)


def test_sigint_while_writing_leaves_a_complete_folder_and_no_temporary(tmp_path):
    from monst3r_jax.data.synthetic import make_scene

    clip = tmp_path / "clip"
    clip.mkdir()
    for i, im in enumerate(make_scene("room_handheld", n_frames=2, H=64, W=96, seed=0).rgb):
        PIL.Image.fromarray(im).save(clip / f"{i:03d}.png")
    out = tmp_path / "out"
    _previous_output(out)
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "MONST3R_JAX_CACHE": "off"}
    env.pop("MONST3R_DEBUG", None)
    cmd = [sys.executable, "-m", "monst3r_jax.cli", "reconstruct", str(clip), "--weights",
           str(REPO / "monst3r_jax" / "assets" / "small_model"), "--output", str(out), "--size", "224",
           "--overwrite", "--quiet"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)
    seen = False
    t0 = time.monotonic()
    while proc.poll() is None and time.monotonic() - t0 < 300:
        if any(p.name.startswith(".out.tmp-") for p in tmp_path.iterdir()):
            proc.send_signal(signal.SIGINT)  # the writers are running on the temporary folder
            seen = True
            break
        time.sleep(0.002)
    _, err = proc.communicate(timeout=120)
    assert seen, f"the run ended before writing was observed: {err[-2000:]}"
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "monst3r-jax reconstruct: interrupted", err
    time.sleep(0.5)  # any stray writer would have re-created the folder by now
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip", "out"]  # no .out.tmp-* / .out.old-*
    frames = json.loads((out / MARKER).read_text())["frames"]
    assert frames in (2, 3)  # the new folder (2 frames) or the previous one (3), complete either way
    assert np.loadtxt(out / "pred_traj.txt").shape == (frames, 8)


def test_sigint_during_the_adam_solve_exits_130_and_leaves_nothing(tmp_path):
    """SIGINT in the middle of an Adam chunk (after the second 'iteration' event of --log-json): exit 130, one
    "interrupted" line, no output and no temporary folder. The 60 s bound only guards against a hang (the
    latency itself: benchmarks/interrupt.py)."""
    from monst3r_jax.data.synthetic import make_scene

    clip = tmp_path / "clip"
    clip.mkdir()
    for i, im in enumerate(make_scene("room_handheld", n_frames=3, H=64, W=96, seed=0).rgb):
        PIL.Image.fromarray(im).save(clip / f"{i:03d}.png")
        (tmp_path / "masks").mkdir(exist_ok=True)
        np.save(tmp_path / "masks" / f"{i:03d}.npy", np.zeros((64, 96), bool))  # given masks: no mask stages
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONUNBUFFERED": "1"}
    env.pop("MONST3R_DEBUG", None)
    cmd = [sys.executable, "-m", "monst3r_jax.cli", "reconstruct", str(clip), "--weights",
           str(REPO / "monst3r_jax" / "assets" / "small_model"), "--output", str(tmp_path / "out"), "--size", "224",
           "--solver", "adam", "--niter", "100000", "--log-json", "--masks", str(tmp_path / "masks")]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)
    try:
        seen = []
        for line in proc.stdout:
            if '"event": "iteration"' in line and '"adam"' in line:
                seen.append(time.monotonic())
                if len(seen) == 2:
                    break
        assert len(seen) == 2, proc.communicate()[1][-2000:]
        time.sleep((seen[1] - seen[0]) / 2)
        t = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        latency = time.monotonic() - t
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "monst3r-jax reconstruct: interrupted", err
    assert "Traceback" not in err and latency < 60
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip", "masks"]  # no output, no .out.tmp-*
