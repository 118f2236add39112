"""The run folder: a workdir with checkpoints needs --resume or --overwrite (which deletes only the run's own
items), and a resume leaves each step's metric row once."""

import json

import pytest

from monst3r_jax.train.trainer import drop_metrics_after, prepare_workdir


def test_prepare_workdir(tmp_path):
    w = tmp_path / "run"
    prepare_workdir(w)  # new: fine
    (w / "checkpoints" / "6").mkdir(parents=True)
    (w / "logs").mkdir()
    (w / "config.json").write_text("{}")
    (w / "notes.md").write_text("mine")
    with pytest.raises(FileExistsError, match="holds checkpoints \\(steps 6\\): pass --resume"):
        prepare_workdir(w)
    prepare_workdir(w, resume=True)
    assert (w / "checkpoints" / "6").is_dir()
    prepare_workdir(w, overwrite=True)
    assert sorted(p.name for p in w.iterdir()) == ["notes.md"]
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="is not a folder"):
        prepare_workdir(tmp_path / "f")


def test_drop_metrics_after(tmp_path):
    p = tmp_path / "metrics.jsonl"
    rows = [{"step": s, "split": sp, "loss": s / 10} for s in (1, 2, 3, 4, 5) for sp in ("train",)]
    rows.insert(3, {"step": 3, "split": "eval", "loss": 0.0})
    p.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert drop_metrics_after(p, 3) == 2  # steps 4 and 5 were logged after the step-3 checkpoint
    assert [(r["step"], r["split"]) for r in map(json.loads, p.read_text().splitlines())] == \
        [(1, "train"), (2, "train"), (3, "train"), (3, "eval")]
    assert drop_metrics_after(tmp_path / "none.jsonl", 0) == 0
