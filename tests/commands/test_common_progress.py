"""The console's side of the alignment feedback: progress events as text or JSON lines, silent with --quiet,
and the flow time labelled in the summary."""

import json

from monst3r_jax.align.progress import report
from monst3r_jax.commands.common import Console, summary_fields


def _events(capsys, **kw):
    with Console(**kw).reporting():
        report("stage", name="init", state="start")
        report("stage", name="init", state="end", seconds=1.25)
        report("iteration", solver="adam", iteration=25, of=300, objective=0.5)
    return capsys.readouterr().out.splitlines()


def test_progress_lines_text_json_quiet(capsys):
    assert _events(capsys) == ["align: init ...", "align: init done in 1.2s",
                               "align: adam iteration 25/300, objective 0.5"]
    rows = [json.loads(x) for x in _events(capsys, log_json=True)]
    assert [r["event"] for r in rows] == ["stage", "stage", "iteration"] and rows[1]["seconds"] == 1.25
    assert _events(capsys, quiet=True) == []
    report("stage", name="outside", state="start")  # no hook outside the block
    assert capsys.readouterr().out == ""


def test_summary_labels_the_flow_time():
    out = summary_fields({"time flow (s)": "3.10", "time flow_wait (s)": "0.20", "time dynamic_masks (s)": "9.00"})
    assert out == {"time flow (s)": "3.10 (on a thread beside the mask stage; waited 0.20 after it)",
                   "time dynamic_masks (s)": "9.00"}
