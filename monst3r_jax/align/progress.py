"""The alignment's progress hook: stage starts and ends, solver iterations and objectives, reported to one
callable ``hook(event: str, **fields)`` set for the duration of a driver call (`reporting`); silent when none.

Events: ``stage`` (name, state 'start' / 'end', seconds at the end), ``iteration`` (solver, iteration, of,
objective; Adam between its chunks) and ``solve`` (solver, iterations, objective, stop at the end of a solve).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import sys
from collections.abc import Callable

Hook = Callable[..., None]

_UNSET = object()  # no caller chose: the driver's ``progress`` flag decides (`reports_progress`)
_HOOK: contextvars.ContextVar = contextvars.ContextVar("monst3r_jax_align_progress", default=_UNSET)


def report(event: str, **fields) -> None:
    """Passes the event to the current hook (none: nothing)."""
    hook = _HOOK.get()
    if hook is not None and hook is not _UNSET:
        hook(event, **fields)


def format_event(event: str, fields: dict) -> str:
    """One human line for an event."""
    if event == "stage":
        if fields.get("state") == "end":
            return f"align: {fields['name']} done in {fields.get('seconds', 0.0):.1f}s"
        return f"align: {fields['name']} ..."
    if event == "iteration":
        return (f"align: {fields['solver']} iteration {fields['iteration']}/{fields['of']}, "
                f"objective {fields['objective']:.6g}")
    if event == "solve":
        return (f"align: {fields['solver']} solve: {fields['iterations']} iterations, objective "
                f"{fields['objective']:.6g} ({fields['stop']})")
    return f"align: {event} " + ", ".join(f"{k} {v}" for k, v in fields.items())


def print_hook(event: str, **fields) -> None:
    """The default hook: a line on stderr (progress bars draw there too)."""
    print(format_event(event, fields), file=sys.stderr, flush=True)


@contextlib.contextmanager
def reporting(hook: Hook | None):
    """Sets ``hook`` for the block (None: silent)."""
    token = _HOOK.set(hook)
    try:
        yield
    finally:
        _HOOK.reset(token)


def reports_progress(fn):
    """For a driver with a ``progress: bool`` keyword: a hook set by the caller (`reporting`) stays; otherwise
    ``progress=True`` (the default) prints the events (`print_hook`), ``progress=False`` silences them."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if _HOOK.get() is not _UNSET:
            return fn(*args, **kwargs)
        with reporting(print_hook if kwargs.get("progress", True) else None):
            return fn(*args, **kwargs)

    return wrapper
