"""`monst3r-jax convert SOURCE OUT`: an official checkpoint -> an orbax folder ``load_model`` restores.

SOURCE is a ``.pth`` file, a Hugging Face ``save_pretrained`` folder or a Hub repo id (``org/name[@rev]``).
Optical-flow checkpoints (SEA-RAFT, e.g. ``Tartan-C-T-TSKH-spring540x960-M.pth``, or RAFT v1, e.g.
``raft-sintel.pth``; also their safetensors / HF folders) are recognised by their key names and written as a
flow orbax folder that ``load_flow_model`` and ``--flow-weights`` read.
By default the network is the one the official demo builds (``PatchEmbedDust3R``, ``landscape_only=False``);
``--eval-mode`` keeps the checkpoint's constructor string as saved (ManyAR patch embedding, landscape-only
heads: the official evaluation/training network).
"""

from __future__ import annotations

# the folder layouts --overwrite may replace: save_model's and save_flow_model's
_CONVERTED_LAYOUTS = (["monst3r_config.json", "params"], ["flow_config.json", "variables"])


def add_parser(sub):
    p = sub.add_parser("convert", help="convert a .pth / Hugging Face checkpoint to an orbax folder",
                       description=__doc__.replace("``", ""))
    p.add_argument("source", help=".pth file, Hugging Face folder, or Hub repo id org/name[@revision]")
    p.add_argument("out", help="output folder (created; must not exist or be empty unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    p.add_argument("--eval-mode", action="store_true",
                   help="keep the constructor string as saved instead of the demo's inference rewriting")
    return p


def run(args) -> int:
    from pathlib import Path

    import jax
    import numpy as np

    from monst3r_jax.atomic import refuse_non_empty
    from monst3r_jax.io.checkpoint import CheckpointError, load_model, save_model
    from monst3r_jax.outputs import check_writable_parent, refuse_overlap

    out = Path(args.out)
    # fail before the (slow) conversion when the destination is taken
    refuse_overlap(out, [("source", args.source)], flag="out")
    check_writable_parent(out, flag="out")
    refuse_non_empty(out, args.overwrite, "checkpoint folder", "pass --overwrite", CheckpointError)
    if args.overwrite and out.is_dir() and any(out.iterdir()) and \
            sorted(p.name for p in out.iterdir()) not in _CONVERTED_LAYOUTS:
        raise CheckpointError(f"out {out} is not a converted checkpoint folder (monst3r_config.json + params/, or "
                              "flow_config.json + variables/); --overwrite only replaces one of those")
    from monst3r_jax.flow.flow_load import is_flow_checkpoint

    if is_flow_checkpoint(args.source):
        return _run_flow(args, out)
    model, params = load_model(args.source, inference=not args.eval_mode)
    dest = save_model(out, model, params, overwrite=args.overwrite)
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    c = model.config
    print(f"converted {args.source} -> {dest}: {n:,} parameters, head {c.head_type}, "
          f"encoder {c.enc_embed_dim}x{c.enc_depth}, decoder {c.dec_embed_dim}x{c.dec_depth}, "
          f"patch_embed {c.patch_embed}, landscape_only={c.landscape_only}")
    return 0


def _run_flow(args, out) -> int:
    import jax
    import numpy as np

    from monst3r_jax.flow.flow_load import load_flow_model, save_flow_model

    model, variables = load_flow_model(args.source)
    dest = save_flow_model(out, model, variables, overwrite=args.overwrite)
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"]))
    c = model.config
    print(f"converted {args.source} -> {dest}: flow network {c.arch}, {n:,} parameters, "
          + ", ".join(f"{k}={v}" for k, v in c.to_dict().items() if k not in ("arch", "dtype", "iters")))
    return 0
