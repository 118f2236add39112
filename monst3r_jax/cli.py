"""`monst3r-jax` command line: one subcommand per module in `monst3r_jax.commands`.

Each command module exposes ``add_parser(subparsers)`` (registering its own sub-parser) and
``run(args) -> int``. Modules are imported lazily so that ``monst3r-jax --help`` stays fast and a
broken optional dependency of one command does not break the others.

Exit codes: 0 done, 1 failed (an I/O error such as a full disk), 2 bad input (a one-line error naming the
option or file), 130 interrupted (Ctrl-C). ``MONST3R_DEBUG=1`` shows the traceback instead.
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


class OneLineParser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage is one `-h` away) and exit code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} -h)\n")


def build_parser() -> argparse.ArgumentParser:
    from monst3r_jax import __version__

    parser = OneLineParser(prog="monst3r-jax", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"monst3r-jax {__version__}")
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


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    if isinstance(e, OSError) and not isinstance(e, (FileNotFoundError, FileExistsError)) and e.filename:
        text = f"{e.strerror or text}: {e.filename}"
    return text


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
    debug = bool(os.environ.get("MONST3R_DEBUG"))
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"monst3r-jax {args.command}: interrupted", file=sys.stderr)
        return 130
    except (UserError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError,
            ValueError) as e:
        if debug:
            raise
        print(f"monst3r-jax {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:  # disk full, permission denied half-way, ...
        if debug:
            raise
        print(f"monst3r-jax {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
