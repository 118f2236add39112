"""`monst3r-jax convert SOURCE OUT`: an official checkpoint -> an orbax folder ``load_model`` restores.

SOURCE is a ``.pth`` file, a Hugging Face ``save_pretrained`` folder or a Hub repo id (``org/name[@rev]``).
By default the network is the one the official demo builds (``PatchEmbedDust3R``, ``landscape_only=False``);
``--eval-mode`` keeps the checkpoint's constructor string as saved (ManyAR patch embedding, landscape-only
heads: the official evaluation/training network).
"""

from __future__ import annotations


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
            sorted(p.name for p in out.iterdir()) != ["monst3r_config.json", "params"]:
        raise CheckpointError(f"out {out} is not a converted checkpoint folder (monst3r_config.json + params/); "
                              "--overwrite only replaces one of those")
    model, params = load_model(args.source, inference=not args.eval_mode)
    dest = save_model(out, model, params, overwrite=args.overwrite)
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    c = model.config
    print(f"converted {args.source} -> {dest}: {n:,} parameters, head {c.head_type}, "
          f"encoder {c.enc_embed_dim}x{c.enc_depth}, decoder {c.dec_embed_dim}x{c.dec_depth}, "
          f"patch_embed {c.patch_embed}, landscape_only={c.landscape_only}")
    return 0
