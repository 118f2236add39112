"""The CLI's self-description: help text on every option of every command, --version, and the feedback
modes (--quiet, --log-json) of the console."""

import argparse
import json

import pytest

from monst3r_jax.cli import build_parser, main


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return {}


def test_every_option_has_help():
    missing = [f"{name} {'/'.join(a.option_strings) or a.dest}"
               for name, sub in _subparsers(build_parser()).items() for a in sub._actions
               if not isinstance(a, argparse._HelpAction) and not a.help]
    assert missing == []


def test_eval_help_describes_the_benchmarks_without_pointing_at_itself(capsys):
    with pytest.raises(SystemExit):
        main(["eval", "-h"])
    out = capsys.readouterr().out
    assert "nyu_depth" in out and "DIR/_error_log.txt" in out and "monst3r-jax eval -h" not in out


def test_version(capsys):
    from monst3r_jax import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"monst3r-jax {__version__}"


def test_console_modes(capsys):
    from monst3r_jax.commands.common import Console

    def talk(con):
        con.start("reconstruct", {"frames": 4, "size": "64x96"})
        con.warn("focal implausible")
        con.summary("summary", {"time solve (s)": "1.00", "frames": 4}, ["focal implausible"])
        con.done("out")
        return capsys.readouterr()

    text = talk(Console())
    assert text.out.splitlines() == ["reconstruct: frames 4, size 64x96", "summary:", "  time solve (s)  1.00",
                                     "  frames          4", "  warning: focal implausible", "wrote out"]
    assert text.err == "warning: focal implausible\n"
    quiet = talk(Console(quiet=True))
    assert quiet.out == "wrote out\n" and quiet.err == "warning: focal implausible\n"
    rows = [json.loads(line) for line in talk(Console(log_json=True)).out.splitlines()]
    assert [r["event"] for r in rows] == ["start", "warning", "summary", "done"]
    assert rows[0]["frames"] == 4 and rows[2]["warnings"] == ["focal implausible"] and rows[3]["output"] == "out"
