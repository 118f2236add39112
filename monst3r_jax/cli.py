"""`monst3r-jax` command line: one subcommand per module in `monst3r_jax.commands`.

Each command module exposes ``add_parser(subparsers)`` (registering its own sub-parser) and
``run(args) -> int``. Modules are imported lazily so that ``monst3r-jax --help`` stays fast and a
broken optional dependency of one command does not break the others.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# subcommand names = module names under monst3r_jax.commands
COMMANDS = ("reconstruct", "align", "demo", "convert", "train", "eval", "view")


class UserError(Exception):
    """An error caused by the user's input: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="monst3r-jax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in COMMANDS:
        try:
            module = importlib.import_module(f"monst3r_jax.commands.{mod}")
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("monst3r_jax.commands"):
                continue  # command not available in this build
            raise
        p = module.add_parser(sub)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 1
    from monst3r_jax.jit import enable_compilation_cache
    from monst3r_jax.utils import tune_malloc

    enable_compilation_cache()
    tune_malloc()
    try:
        return int(args._run(args) or 0)
    except (UserError, FileNotFoundError, FileExistsError, ValueError) as e:
        if os.environ.get("MONST3R_DEBUG"):
            raise
        print(f"monst3r-jax {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
