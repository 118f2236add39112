"""Pick the best checkpoint of a small_synthetic run by held-out loss and write it as the bundled model.

    python benchmarks/bundle_small_model.py --config configs/small_synthetic.py --workdir /tmp/small_model_run/run
        [--metric loss_med] [--dest monst3r_jax/assets/small_model]

Reads <workdir>/logs/metrics.jsonl (the trainer's eval rows), restores that step's params from
<workdir>/checkpoints, saves them with `save_model` (atomic, orbax) and writes training.json next to them
(what the demo prints and the test checks: resolution, training seeds, step, held-out metrics).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]


def eval_rows(workdir: pathlib.Path) -> list[dict]:
    f = workdir / "logs" / "metrics.jsonl"
    if not f.is_file():
        raise FileNotFoundError(f"{f}: no metrics log (is --workdir a training run folder?)")
    rows = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
    return [r for r in rows if r.get("split") == "eval"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, help="the config the run was trained with")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--metric", default="loss_med", help="held-out metric to minimise")
    ap.add_argument("--dest", default=str(ROOT / "monst3r_jax" / "assets" / "small_model"))
    ap.add_argument("--wall-s", type=float, default=None, help="training wall time to record")
    a = ap.parse_args(argv)
    workdir = pathlib.Path(a.workdir)

    from monst3r_jax.io.checkpoint import save_model
    from monst3r_jax.train.train_config import load_config
    from monst3r_jax.train.trainer import Trainer

    rows = eval_rows(workdir)
    if not rows:
        raise ValueError(f"{workdir}/logs/metrics.jsonl has no eval rows")
    if a.metric not in rows[0]:
        raise ValueError(f"eval rows have no {a.metric!r}; known: {sorted(rows[0])}")
    best = min(rows, key=lambda r: r[a.metric])
    cfg = load_config(a.config)
    trainer = Trainer(cfg, workdir=workdir, verbose=False)
    avail = trainer.ckpt.all_steps()
    if int(best["step"]) not in avail:
        raise ValueError(f"best eval step {best['step']} has no checkpoint (kept: {avail})")
    trainer.restore(int(best["step"]))
    params = trainer.host_params()
    dest = save_model(a.dest, trainer.model, params, overwrite=True)
    d = cfg.data
    kinds = ", ".join(sorted(set(d.synth_kinds)))
    info = {"trained_on": f"procedural synthetic {d.synth_hw[0]}x{d.synth_hw[1]} clips ({kinds})",
            "resolution_hw": list(d.synth_hw), "frames_per_clip": d.synth_frames,
            "train_seeds": [d.synth_seed, d.synth_seed + d.synth_scenes],
            "eval_seeds": [d.synth_seed + 10_000, d.synth_seed + 10_000 + d.eval_scenes],
            "step": int(best["step"]), "selected_by": f"min held-out {a.metric}",
            "held_out": {k: v for k, v in best.items() if k not in ("step", "split")},
            "config": a.config, "wall_s": a.wall_s}
    fd, tmp = tempfile.mkstemp(dir=dest, prefix=".training.json.")
    with os.fdopen(fd, "w") as fh:
        fh.write(json.dumps(info, indent=1) + "\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, dest / "training.json")
    trainer.close()
    print(json.dumps({"dest": str(dest), **info}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
