"""The solver contract: ``solver.solve(params0, problem, hold) -> Solution``.

`Problem` is what is minimised (the data of `objective.make_align_data` and the `AlignConfig`), `hold.Hold`
which coordinates stay put, `Solution` what a solver returns: the parameters, the official objective and its
terms at them, a typed history and why it stopped (a `Stop` constant).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import numpy as np

from monst3r_jax.align.config import AlignConfig
from monst3r_jax.align.hold import Hold
from monst3r_jax.align.objective import AlignData
from monst3r_jax.align.params import AlignParams


class Stop:
    """Stop reasons (plain strings, so they print and serialise as they are)."""

    CONVERGED = "converged"  # relative decrease below the tolerance
    MAX_ITERS = "max_iters"  # iteration budget used up (Adam: its schedule)
    DAMPING = "damping_limit"  # LM: no descent step found below the largest damping
    REJECTS = "rejects"  # LM: too many consecutive rejected steps (round-off floor)
    NON_FINITE = "non_finite"  # non-finite objective at the start, or only non-finite trials


@dataclasses.dataclass(frozen=True)
class Problem:
    data: AlignData
    cfg: AlignConfig


class LMHistory(NamedTuple):
    """Per LM iteration (arrays of the iteration count), plus the start objective."""

    objective: np.ndarray  # held-gate objective after the iteration
    objective_official: np.ndarray  # the official objective at the accepted iterate
    damping: np.ndarray  # lambda used
    accepted: np.ndarray  # bool
    rho: np.ndarray  # actual / predicted decrease
    step_cam: np.ndarray  # ||dc||
    step_depth: np.ndarray  # max |dl|
    pred: np.ndarray  # model decrease
    time: np.ndarray  # s since the start
    non_finite: np.ndarray  # bool: the trial had non-finite parameters or objective
    init_objective: float
    n_cams: int  # K = 6N + 1 + 7E


class AdamHistory(NamedTuple):
    """Per Adam iteration (values before each step, like the official curves)."""

    total: np.ndarray
    lr: np.ndarray
    terms: dict  # term name -> (n_steps,) array (align_i, align_j, temporal, flow_i, flow_j, flow_used, ...)


class OptxHistory(NamedTuple):
    objective: np.ndarray  # official objective after every accepted outer iteration, the start first
    inner_steps: np.ndarray
    inner_results: list


@dataclasses.dataclass(frozen=True)
class Solution:
    params: AlignParams
    objective: float  # the official objective at ``params`` (epoch after the flow switch-on when with_flow)
    terms: dict  # its terms (floats)
    history: Any  # LMHistory | AdamHistory | OptxHistory
    stop: str  # a `Stop` constant
    hold: Hold  # the hold the solve used (gauge included for the second-order solvers)
    with_flow: bool  # whether the minimised objective had the flow term

    @property
    def finite(self) -> bool:
        return bool(np.isfinite(self.objective))
