"""Flow backends by name, as the CLI and `PipelineConfig` select them (``--flow NAME --flow-weights PATH``).

* ``dis`` (default): OpenCV DIS, no weights, no download (``DISFlow``).
* ``sea-raft``: SEA-RAFT, MonST3R's default flow (released ``Tartan-C-T-TSKH-spring540x960-M.pth``).
* ``raft``: RAFT v1, the official Sintel protocol's flow (``raft-sintel.pth``) and the two-frame viewer's
  (``raft-things.pth``).

The learned ones need ``--flow-weights`` (a released ``.pth``, a Hugging Face folder or an orbax folder written
by ``save_flow_model``) and run as ``RAFTFlow`` with the official 20 iterations.
"""

from __future__ import annotations

import os

__all__ = ["FLOW_NAMES", "DEFAULT_FLOW", "check_flow_choice", "make_flow_backend", "describe_flow"]

FLOW_NAMES = ("dis", "sea-raft", "raft")
DEFAULT_FLOW = "dis"
FLOW_ITERS = 20  # PIPELINE §5.5: get_flow always passes iters=20
FLOW_BATCH = 12  # the official get_flow chunk (pairs per call)


def check_flow_choice(name: str, weights: str | os.PathLike | None) -> None:
    """One-line ValueError for an unknown name, learned flow without weights, or weights given to DIS."""
    if name not in FLOW_NAMES:
        raise ValueError(f"flow must be one of {', '.join(FLOW_NAMES)}; got {name!r}")
    if name == "dis" and weights is not None:
        raise ValueError("--flow-weights needs --flow sea-raft or --flow raft (DIS has no weights)")
    if name != "dis":
        if weights is None:
            raise ValueError(f"--flow {name} needs --flow-weights PATH (a released .pth, a Hugging Face folder or "
                             f"an orbax folder from monst3r_jax.flow.save_flow_model)")
        if not os.path.exists(weights):
            raise ValueError(f"--flow-weights {weights}: does not exist")


def describe_flow(name: str, weights=None) -> str:
    """What the output folder records about the flow (report / meta)."""
    if name == "dis":
        return "dis (OpenCV DIS medium)"
    return f"{name} ({weights}, {FLOW_ITERS} iters)"


_ARCH = {"sea-raft": "sea_raft", "raft": "raft_v1"}


def _check_kind(name: str, model, weights) -> None:
    # the loaded architecture must be the one asked for (a RAFT v1 file given to --flow sea-raft is a user error)
    arch = getattr(getattr(model, "config", None), "arch", None)
    if arch is not None and arch != _ARCH[name]:
        raise ValueError(f"--flow-weights {weights}: holds a {arch} network, not {name} "
                         f"(pass --flow {'raft' if arch == 'raft_v1' else 'sea-raft'})")


def make_flow_backend(name: str, weights=None, batch_size: int = FLOW_BATCH, progress: bool = True,
                      dtype: str = "float32", float16: bool = True):
    """The backend for ``--flow NAME``: None for ``dis`` (the alignment's own DIS path, run beside the
    PairViewer), else a ``RAFTFlow`` over the network loaded from ``weights``.

    float16: store the flows rounded to float16, as the DIS path does (65 frames at 512x288: 0.7 instead of
    1.4 GB for both directions of 600 edges); the rounding, <= 2^-11 of |flow| (0.03 px at 64 px), is far below
    the flow loss threshold (20-25 px) and the networks' own error."""
    check_flow_choice(name, weights)
    if name == "dis":
        return None
    from monst3r_jax.flow import load_flow_model
    from monst3r_jax.flow.raft_backend import RAFTFlow

    model, variables = load_flow_model(os.fspath(weights), dtype=dtype)
    _check_kind(name, model, weights)
    return RAFTFlow(model, variables, iters=FLOW_ITERS, batch_size=batch_size, float16=float16, progress=progress,
                    name=name)
