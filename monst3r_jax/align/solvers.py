"""Solver objects by name (the CLI's ``--solver``) and the default choice."""

from __future__ import annotations

import dataclasses

from monst3r_jax.align.adam import AdamSolver
from monst3r_jax.align.lm import LMConfig, LMSolver

SOLVER_NAMES = ("adam", "lm")


def solver_from_name(name: str, lm_iters: int | None = None, lm: LMConfig | None = None):
    """'adam' -> `AdamSolver()`, 'lm' -> `LMSolver(lm, max_iters=lm_iters)`."""
    if name == "adam":
        return AdamSolver()
    if name == "lm":
        return LMSolver(lm or LMConfig(), max_iters=lm_iters)
    raise ValueError(f"solver must be one of {', '.join(SOLVER_NAMES)}, got {name!r}")


def resolve_solver(solver, parity: bool = False, lm_iters: int | None = None):
    """A solver object from an object, a name or None (Adam in parity mode, LM otherwise); ``lm_iters`` caps
    an LM solver's iterations."""
    if solver is None:
        solver = "adam" if parity else "lm"
    if isinstance(solver, str):
        return solver_from_name(solver, lm_iters)
    if not callable(getattr(solver, "solve", None)):
        raise TypeError(f"solver must be a solver object (with .solve) or one of {SOLVER_NAMES}, got {solver!r}")
    if lm_iters is not None and isinstance(solver, LMSolver):
        solver = dataclasses.replace(solver, max_iters=lm_iters)
    return solver
