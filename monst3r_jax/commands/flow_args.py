"""The ``--flow`` / ``--flow-weights`` options shared by `reconstruct`, `align` and `eval` (no heavy imports)."""

from __future__ import annotations

FLOW_CHOICES = ("dis", "sea-raft", "raft")  # = monst3r_jax.flow.choice.FLOW_NAMES (a test checks they agree)


def add_flow_arguments(p, when: str = "", default: str | None = "dis") -> None:
    suffix = f" ({when})" if when else ""
    p.add_argument("--flow", choices=FLOW_CHOICES, default=default,
                   help=f"optical flow for the flow loss and the motion masks{suffix}: dis (OpenCV, default, no "
                        "weights), sea-raft (MonST3R's default network) or raft (RAFT v1); the last two need "
                        "--flow-weights")
    p.add_argument("--flow-weights", default=None,
                   help="flow checkpoint: released .pth (Tartan-C-T-TSKH-spring540x960-M.pth, raft-sintel.pth), "
                        "Hugging Face folder, or orbax folder from monst3r_jax.flow.save_flow_model")


def check_flow_arguments(args) -> None:
    """One-line ValueError for a bad --flow / --flow-weights combination (before anything heavy loads)."""
    from monst3r_jax.flow.choice import check_flow_choice

    check_flow_choice(args.flow, args.flow_weights)


def flow_for_pairs(args, has_flows: bool, flow_term: bool):
    """(backend or None = the alignment's DIS, what the output folder records) for `align` on a pairs file."""
    from monst3r_jax.flow.choice import describe_flow, make_flow_backend

    if has_flows and args.flow != "dis":
        raise ValueError(f"--flow {args.flow}: {args.pairs} already holds flows; drop --flow to use them")
    if not flow_term:
        return None, "none (no flow term)"
    if has_flows:
        return None, "from the pairs"
    return make_flow_backend(args.flow, args.flow_weights), describe_flow(args.flow, args.flow_weights)
