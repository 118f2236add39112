"""The paper's solver: Adam over (pw_poses, depths, poses, focals), the loop as jitted scans of equal chunks.

PIPELINE §5.10 / bench README §8.8: iteration ``it`` uses ``lr = lr_at(cfg, it)`` (linear or cosine in
t = it / niter), evaluates the objective at ``epoch = it`` (which switches the flow term on at
``cfg.flow_start_iter`` and gates it per iteration), then takes one torch-style Adam step
(betas 0.9/0.9, eps 1e-8, no weight decay, bias corrections as ``torch.optim.Adam``). The recorded loss of
an iteration is the one computed *before* its step, like the official curves.

The loop runs as chunks of at most `ADAM_CHUNK` iterations, one compiled program for all (the last chunk is
padded with masked steps): Python regains control between chunks, so Ctrl-C takes effect within a chunk and
the progress hook (`align.progress`) reports the objective there. The iterates equal one scan's exactly.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.align.config import AlignConfig, lr_at
from monst3r_jax.align.hold import Hold
from monst3r_jax.align.objective import AlignData, flow_enabled, objective
from monst3r_jax.align.params import AlignParams
from monst3r_jax.align.progress import report
from monst3r_jax.align.solution import AdamHistory, Problem, Solution, Stop


class AdamState(NamedTuple):
    m: AlignParams  # first moments (same shapes as the parameters)
    v: AlignParams  # second moments
    step: jnp.ndarray  # () int32, number of steps taken


def adam_init(params: AlignParams) -> AdamState:
    z = jax.tree.map(jnp.zeros_like, params)
    return AdamState(m=z, v=z, step=jnp.int32(0))


def adam_update(params: AlignParams, grads: AlignParams, state: AdamState, lr, cfg: AlignConfig,
                frozen: AlignParams | None = None) -> tuple[AlignParams, AdamState]:
    """One torch.optim.Adam step; entries marked in ``frozen`` (bool pytree, broadcastable) stay put."""
    b1, b2, eps = cfg.beta1, cfg.beta2, cfg.eps
    t = state.step + 1
    m = jax.tree.map(lambda m, g: m + (1 - b1) * (g - m), state.m, grads)  # torch: exp_avg.lerp_(g, 1-b1)
    v = jax.tree.map(lambda v, g: b2 * v + (1 - b2) * g * g, state.v, grads)
    tf = t.astype(jnp.float32)
    step_size = lr / (1 - b1**tf)
    bc2_sqrt = jnp.sqrt(1 - b2**tf)
    new = jax.tree.map(lambda p, m, v: p - step_size * m / (jnp.sqrt(v) / bc2_sqrt + eps), params, m, v)
    if frozen is not None:
        new = jax.tree.map(lambda n, p, f: jnp.where(f, p, n), new, params, frozen)
    return new, AdamState(m=m, v=v, step=t)


# a Ctrl-C took 1.5-2 min to act during a 300-iteration CPU solve (issue 21's run): 3-4 s per chunk of 10
ADAM_CHUNK = 10


def _loop(params, data, cfg, frozen, state, start, end, n_steps):
    """``n_steps`` iterations from ``start``; those at ``it >= end`` leave params and state unchanged."""
    vg = jax.value_and_grad(lambda p, it: objective(p, data, cfg, it), has_aux=True)

    def step(carry, it):
        p, st = carry
        lr = lr_at(cfg, it.astype(jnp.float32))
        (total, terms), g = vg(p, it)
        new = adam_update(p, g, st, lr, cfg, frozen)
        p, st = jax.tree.map(lambda a, b: jnp.where(it < end, a, b), new, (p, st))
        return (p, st), dict(total=total, lr=lr, **terms)

    its = start + jnp.arange(n_steps, dtype=jnp.int32)
    (params, state), hist = jax.lax.scan(step, (params, state), its)
    return params, state, hist


_loop_jit = jax.jit(_loop, static_argnames=("cfg", "n_steps"))


def chunk_size(n_steps: int, max_chunk: int = ADAM_CHUNK) -> int:
    """The chunk length for ``n_steps`` iterations: ceil(n / ceil(n / max_chunk)), so that the padding of the
    last chunk is below the number of chunks (300 -> 30 x 10, 299 -> 30 x 10 with one masked step)."""
    n_chunks = max(1, -(-n_steps // max_chunk))
    return max(1, -(-n_steps // n_chunks))


def adam_solve(params: AlignParams, data: AlignData, cfg: AlignConfig, frozen: AlignParams | None = None,
               state: AdamState | None = None, start_iter: int = 0, n_steps: int | None = None,
               max_chunk: int = ADAM_CHUNK):
    """Run Adam iterations ``start_iter .. start_iter + n_steps - 1`` (default: all ``cfg.niter``), as chunks
    of `chunk_size` iterations (module docstring; ``max_chunk >= n_steps``: one scan).

    Returns ``(params, adam_state, history)``; history maps total, align_i, align_j, temporal, flow_i,
    flow_j, flow_used, lr to (n_steps,) arrays (values before each step).
    """
    n_steps = cfg.niter - start_iter if n_steps is None else int(n_steps)
    if n_steps < 0:
        raise ValueError(f"adam_solve: n_steps must be >= 0, got {n_steps}")
    if state is None:
        state = adam_init(params)
    if frozen is not None:
        jax.tree.map(lambda f, p: jnp.broadcast_shapes(jnp.shape(f), jnp.shape(p)), frozen, params)
    size = chunk_size(n_steps, max_chunk)
    end = start_iter + n_steps
    hists = []
    for it in range(start_iter, max(end, start_iter + 1), size):
        params, state, hist = _loop_jit(params, data, cfg, frozen, state, jnp.int32(it), jnp.int32(end),
                                        n_steps=size)
        hists.append(hist)
        done = min(it + size, end)  # the wait here also lets Ctrl-C in between chunks
        report("iteration", solver="adam", iteration=done, of=cfg.niter,
               objective=float(hist["total"][max(done - it - 1, 0)]))
    hist = {k: jnp.concatenate([h[k] for h in hists])[:n_steps] for k in hists[0]}
    return params, state, hist


@dataclasses.dataclass(frozen=True)
class AdamSolver:
    """The paper's solver: ``AlignConfig.niter`` Adam iterations on its schedule (module docstring). Holds
    ``hold``'s values (not the gauge: the official optimiser moves every other coordinate)."""

    name = "adam"

    def solve(self, params0: AlignParams, problem: Problem, hold: Hold | None = None) -> Solution:
        data, cfg = problem.data, problem.cfg
        hold = Hold.frames(params0.poses.shape[0]) if hold is None else hold
        p, _, h = adam_solve(params0, data, cfg, frozen=hold.freeze_tree())
        h = {k: np.asarray(v) for k, v in h.items()}
        total, terms = objective(p, data, cfg, epoch=cfg.niter)  # the objective after the schedule
        finite = all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(p))
        return Solution(params=p, objective=float(total), terms={k: float(v) for k, v in terms.items()},
                        history=AdamHistory(total=h.pop("total"), lr=h.pop("lr"), terms=h),
                        stop=Stop.MAX_ITERS if finite else Stop.NON_FINITE, hold=hold,
                        with_flow=flow_enabled(data, cfg))
