"""Shared pieces of the commands: option types that refuse bad values at parse time (one line naming the
flag, exit 2), the console feedback (start line, warnings, multi-line summary; ``--quiet`` / ``--log-json``)
and the run metadata written into the output folder and its report."""

from __future__ import annotations

import argparse
import datetime
import json
import shlex
import sys
import time


def _number(kind, lo, strict: bool, what: str):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if v != v or v in (float("inf"), float("-inf")) or (v <= lo if strict else v < lo):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    parse.__name__ = what  # argparse names the type in its messages
    return parse


positive_int = _number(int, 0, True, "an integer >= 1")
nonneg_int = _number(int, 0, False, "an integer >= 0")
positive_float = _number(float, 0.0, True, "a number > 0")
nonneg_float = _number(float, 0.0, False, "a number >= 0")


def ratio(text: str) -> float:
    v = nonneg_float(text)
    if v >= 1:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}")
    return v


def add_feedback_flags(p) -> None:
    p.add_argument("--quiet", action="store_true", help="print only warnings, errors and the output path")
    p.add_argument("--log-json", action="store_true",
                   help="print one JSON object per line (start, warning, summary, done) instead of text")


def command_line() -> str:
    return "monst3r-jax " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def now() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


class Console:
    """What a command tells the user: text lines (stdout; warnings on stderr) or JSON lines (stdout)."""

    def __init__(self, quiet: bool = False, log_json: bool = False):
        self.quiet, self.json = quiet, log_json

    @classmethod
    def of(cls, args) -> Console:
        return cls(getattr(args, "quiet", False), getattr(args, "log_json", False))

    @property
    def progress(self) -> bool:
        """Whether progress bars may be shown."""
        return not (self.quiet or self.json)

    def reporting(self):
        """A context for the alignment's progress events (`align.progress`): text lines, JSON lines, or none
        (``--quiet``)."""
        from monst3r_jax.align.progress import format_event, reporting

        if self.quiet and not self.json:
            return reporting(None)
        return reporting(lambda event, **f: self._emit(event, **f) if self.json else self.info(format_event(event, f)))

    def _emit(self, event: str, **fields) -> None:
        print(json.dumps({"event": event, **fields}, default=str), flush=True)

    def start(self, what: str, fields: dict) -> None:
        if self.json:
            self._emit("start", what=what, **fields)
        elif not self.quiet:
            print(f"{what}: " + ", ".join(f"{k} {v}" for k, v in fields.items()), flush=True)

    def info(self, text: str) -> None:
        if self.json:
            self._emit("info", message=text)
        elif not self.quiet:
            print(text, flush=True)

    def warn(self, text: str) -> None:
        if self.json:
            self._emit("warning", message=text)
        else:
            print(f"warning: {text}", file=sys.stderr, flush=True)

    def summary(self, title: str, fields: dict, warnings=()) -> None:
        if self.json:
            self._emit("summary", **fields, warnings=list(warnings))
        elif not self.quiet:
            width = max((len(str(k)) for k in fields), default=0)
            lines = [f"{title}:"] + [f"  {str(k):<{width}}  {v}" for k, v in fields.items()]
            lines += [f"  warning: {w}" for w in warnings]
            print("\n".join(lines), flush=True)

    def done(self, path) -> None:
        if self.json:
            self._emit("done", output=str(path))
        else:
            print(f"wrote {path}", flush=True)


def summary_fields(meta: dict) -> dict:
    """rec.meta as the summary shows it: the stage times labelled honestly."""
    out = {}
    for k, v in meta.items():
        if k in ("command", "warnings"):
            continue
        if k == "time flow_wait (s)":
            continue
        if k == "time flow (s)" and "time flow_wait (s)" in meta:
            v = f"{v} (on a thread beside the mask stage; waited {meta['time flow_wait (s)']} after it)"
        out[k] = v
    return out


def write_result(args, con, rec, info: dict, warnings: list, t0: float) -> None:
    """Warnings to the log, metadata + warnings into rec.meta (marker file, report), write, summary."""
    from monst3r_jax.outputs import write_output_folder

    for wmsg in warnings:
        con.warn(wmsg)
    rec.meta = {**info, **rec.meta, "warnings": list(warnings)}
    t = time.perf_counter()
    write_output_folder(args.output, rec, overwrite=args.overwrite, tum_standard=args.tum_standard)
    rec.meta["time write (s)"] = f"{time.perf_counter() - t:.2f}"
    rec.meta["total (s)"] = f"{time.perf_counter() - t0:.1f}"
    con.summary("summary", summary_fields(rec.meta), warnings)
    con.done(args.output)
