"""The alignment's feedback: the flow's own time (not the wait for its thread) and the progress hook's events."""

import time

import numpy as np
from lm_synth import problem

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.progress import format_event, reporting
from monst3r_jax.align.stages import _finish_flow, _start_flow, prepare_flow_and_masks
from monst3r_jax.flow import DISFlow

FLOW_S = 0.2


def _slow_flow(self, images, edges):
    time.sleep(FLOW_S)
    z = np.zeros((len(edges), 2, *images.shape[1:3]), np.float32)
    return z, z


def test_threaded_flow_records_its_own_time(monkeypatch):
    """The flow thread runs beside a 0.4 s 'mask stage': 'flow' is the flow's 0.2 s, 'flow_wait' about 0."""
    monkeypatch.setattr(DISFlow, "__call__", _slow_flow)
    pairs, _, _ = problem(frames=(0, 3), stride=24, flow=False)
    job = _start_flow(pairs, False)
    time.sleep(2 * FLOW_S)
    timings = {}
    _finish_flow(pairs, job, None, False, timings)
    # lower bound: the sleep; upper: a loaded 2-core machine may delay the thread's start by tens of ms
    assert FLOW_S <= timings["flow"] < FLOW_S + 0.15
    assert timings["flow_wait"] < 0.1


def test_given_backend_flow_time_and_stage_events(monkeypatch):
    """A given (slow fake) backend: 'flow' is its time; the hook sees the stage start and end."""
    pairs, _, _ = problem(frames=(0, 3), stride=24, flow=False)
    events = []
    timings = {}
    with reporting(lambda event, **f: events.append((event, f))):
        prepare_flow_and_masks(pairs, AlignConfig(), True, np.zeros((pairs.n_frames, *pairs.hw), bool),
                               lambda images, edges: _slow_flow(None, images, edges), False, timings)
    assert FLOW_S <= timings["flow"] < FLOW_S + 0.15
    assert [(e, f["name"], f["state"]) for e, f in events] == [("stage", "flow", "start"), ("stage", "flow", "end")]
    assert format_event(*events[1]) == f"align: flow done in {timings['flow']:.1f}s"


def test_driver_reports_stages_in_order():
    """global_align (parity Adam, 11 iterations, given masks and flows) with a capturing hook: every stage's
    start and end in order, an iteration event per Adam chunk and the solve's count and objective."""
    from monst3r_jax.align.api import global_align

    pairs, _, _ = problem(frames=(0, 3, 6), stride=24)
    events = []
    with reporting(lambda event, **f: events.append((event, f))):
        res = global_align(pairs, AlignConfig(niter=11, flow_loss_start_epoch=0.4), solver="adam", parity=True,
                           progress=False)
    stages = [(f["name"], f["state"]) for e, f in events if e == "stage"]
    assert stages == [("init", "start"), ("init", "end"), ("solve", "start"), ("solve", "end"),
                      ("clean", "start"), ("clean", "end")]
    assert set(res.timings) == {"init", "solve", "clean"}
    solve = [f for e, f in events if e == "solve"]
    assert len(solve) == 1 and solve[0]["iterations"] == 11 and solve[0]["solver"] == "adam"
    assert np.isfinite(solve[0]["objective"])
    assert [f["iteration"] for e, f in events if e == "iteration"] == [6, 11]
    order = [f.get("name", e) if e == "stage" else e for e, f in events]
    assert order[2:7] == ["solve", "iteration", "iteration", "solve", "solve"]  # start, chunks, result, end
