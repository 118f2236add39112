"""Ctrl-C latency during the Adam solve: SIGINT to a running `reconstruct --solver adam` and the seconds
until the process has exited (issue 21's target: within a few seconds; it was 1.5-2 min before the loop ran
as chunks, `align.adam.ADAM_CHUNK`).

A real process on a synthetic clip with the bundled small model at 224 (all-static masks given, so the
mask stages are skipped); `--log-json` gives one 'iteration'
event per Adam chunk on stdout, so the signal is sent a random fraction of a chunk after an event, i.e. in
the middle of a compiled chunk. Printed: each trial's latency, the median / max, the chunk period (time
between two events) and the load average. The exit must be 130 with one "interrupted" line.

    python benchmarks/interrupt.py [--trials 3] [--frames 4]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]


def _default_sigint() -> None:
    """In the child before exec: SIGINT to its default, so Python installs its KeyboardInterrupt handler even
    when this process was started with SIGINT ignored (a shell's background job)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def write_clip(folder: pathlib.Path, frames: int) -> None:
    import PIL.Image

    from monst3r_jax.data.synthetic import make_scene

    folder.mkdir(parents=True, exist_ok=True)
    for i, im in enumerate(make_scene("room_handheld", n_frames=frames, H=64, W=96, seed=0).rgb):
        PIL.Image.fromarray(im).save(folder / f"{i:03d}.png")
        (folder.parent / "masks").mkdir(exist_ok=True)
        np.save(folder.parent / "masks" / f"{i:03d}.npy", np.zeros((64, 96), bool))


def interrupt_once(clip: pathlib.Path, out: pathlib.Path, fraction: float = 0.5, niter: int = 100000,
                   start_timeout: float = 600.0, hang_s: float = 120.0) -> dict:
    """One run: wait for the second Adam 'iteration' event, sleep ``fraction`` of the time between the first
    two, SIGINT -> {'latency_s', 'chunk_s', 'returncode', 'stderr_last'}."""
    # faulthandler: a run still alive ``hang_s`` after the signal is sent SIGABRT, which prints every thread's stack
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONUNBUFFERED": "1", "PYTHONFAULTHANDLER": "1"}
    env.pop("MONST3R_DEBUG", None)
    cmd = [sys.executable, "-m", "monst3r_jax.cli", "reconstruct", str(clip), "--weights",
           str(REPO / "monst3r_jax" / "assets" / "small_model"), "--output", str(out), "--size", "224",
           "--solver", "adam", "--niter", str(niter), "--log-json", "--masks", str(clip.parent / "masks")]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)
    events, t0 = [], time.monotonic()
    for line in proc.stdout:  # blocks until the next event line
        try:
            ev = json.loads(line)
        except ValueError:
            continue
        if ev.get("event") == "iteration" and ev.get("solver") == "adam":
            events.append(time.monotonic())
            if len(events) == 2:  # the chunk program is compiled and running
                break
        if time.monotonic() - t0 > start_timeout:
            break
    if len(events) < 2:
        proc.kill()
        raise RuntimeError(f"the Adam solve was not observed: {proc.communicate()[1][-2000:]}")
    chunk = events[1] - events[0]
    time.sleep(fraction * chunk)
    t_sig = time.monotonic()
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=hang_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        _, err = proc.communicate(timeout=60)
        print(f"HANG: still running {hang_s:.0f} s after SIGINT; its stacks:\n{err[-6000:]}", flush=True)
    latency = time.monotonic() - t_sig
    lines = err.strip().splitlines()
    return {"latency_s": latency, "chunk_s": chunk, "returncode": proc.returncode,
            "stderr_last": lines[-1] if lines else ""}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--frames", type=int, default=4)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    res = []
    with tempfile.TemporaryDirectory() as td:
        td = pathlib.Path(td)
        write_clip(td / "clip", args.frames)
        for k in range(args.trials):
            r = interrupt_once(td / "clip", td / f"out{k}", fraction=float(rng.uniform(0, 1)))
            left = sorted(p.name for p in td.iterdir() if p.name not in ("clip", "masks"))
            print(f"trial {k}: latency {r['latency_s']:.2f} s (chunk {r['chunk_s']:.2f} s), exit {r['returncode']}, "
                  f"'{r['stderr_last']}', left: {left or 'nothing'}", flush=True)
            res.append(r["latency_s"])
    lat = np.array(res)
    print(f"latency: median {statistics.median(lat):.2f} s, max {lat.max():.2f} s over {len(lat)} trials; "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
