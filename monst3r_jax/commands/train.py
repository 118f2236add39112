"""`monst3r-jax train`: train / fine-tune from a config file (python module with get_config()).

    monst3r-jax train --config configs/tiny_synthetic.py --workdir runs/tiny [--set optim.lr=1e-4 total_steps=10]
                      [--resume | --overwrite] [--coordinator HOST:PORT --num-processes N --process-id I]

--resume continues from the latest checkpoint in <workdir>/checkpoints (params, optimizer state, step, RNG
and data position: the continuation is exact; metric rows logged after that checkpoint are dropped, so
logs/metrics.jsonl holds each step once). A workdir with checkpoints is refused without --resume or
--overwrite (which deletes its checkpoints/, logs/ and config.json, nothing else). Multi-host: start one
process per host with the same flags and its own --process-id (or MONST3R_COORDINATOR /
MONST3R_NUM_PROCESSES / MONST3R_PROCESS_ID).
"""

from __future__ import annotations

import json

from monst3r_jax.commands.common import nonneg_int, positive_int


def add_parser(sub):
    import argparse

    p = sub.add_parser("train", help="train from a config (configs/*.py), resumable, multi-device/multi-host",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="python config file with get_config() (path[:arg])")
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="config overrides, e.g. optim.lr=1e-4 total_steps=10 data.batch_size=2")
    p.add_argument("--workdir", default=None,
                   help="run folder (checkpoints/, logs/, config.json); default: the config's")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --workdir")
    mode.add_argument("--overwrite", action="store_true",
                      help="start over in a --workdir that holds checkpoints (deletes checkpoints/ and logs/)")
    p.add_argument("--coordinator", default=None, help="multi-host: coordinator HOST:PORT")
    p.add_argument("--num-processes", type=positive_int, default=None, help="multi-host: number of processes")
    p.add_argument("--process-id", type=nonneg_int, default=None, help="multi-host: this process's index")
    p.add_argument("--quiet", action="store_true", help="no progress bar / stdout metrics")
    return p


def load_train_config(args):
    """The config with the --set overrides; errors name --config / --set."""
    from monst3r_jax.cli import UserError
    from monst3r_jax.train.train_config import apply_overrides, load_config

    try:
        cfg = load_config(args.config)
    except (ValueError, FileNotFoundError) as e:
        raise UserError(f"--config {args.config}: {str(e).removeprefix(str(args.config.partition(':')[0]) + ': ')}") \
            from None
    for item in args.set:
        try:
            cfg = apply_overrides(cfg, [item])
        except (ValueError, TypeError) as e:
            raise UserError(f"--set {item}: {e}") from None
    return cfg


def run(args) -> int:
    from monst3r_jax.train.sharding import init_distributed

    cfg = load_train_config(args)  # before any backend: a bad flag fails in a second
    from monst3r_jax.train.trainer import prepare_workdir

    prepare_workdir(args.workdir or cfg.workdir, resume=args.resume, overwrite=args.overwrite)
    # before anything creates a jax backend
    init_distributed(args.coordinator, args.num_processes, args.process_id)
    from monst3r_jax.train.trainer import Trainer

    trainer = Trainer(cfg, workdir=args.workdir, verbose=not args.quiet)
    hist = trainer.fit(resume=args.resume)
    trainer.close()
    if trainer.is_main:
        summary = {"step": trainer.step, "workdir": str(trainer.workdir),
                   "checkpoints": trainer.ckpt.all_steps(), "steps_per_s": round(hist["steps_per_s"], 4)}
        if hist["loss"]:
            summary["last_loss"] = hist["loss"][-1][1]
        if hist["eval"]:
            summary["eval"] = hist["eval"][-1][1]
        print(json.dumps(summary))
    return 0
