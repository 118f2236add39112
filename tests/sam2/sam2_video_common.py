"""Shared by the SAM2 video tests: the tiny fixture model with its checkpoint converted, and io.npz."""

import numpy as np


def tiny_model(tiny_dir):
    from monst3r_jax.io.torch_pickle import load_torch_file
    from monst3r_jax.sam2.config import sam2_config
    from monst3r_jax.sam2.keys_encoder import encoder_spec, to_flax
    from monst3r_jax.sam2.keys_video import video_spec
    from monst3r_jax.sam2.model import SAM2

    cfg = sam2_config("tiny")
    sd = load_torch_file(str(tiny_dir / "checkpoint.pt"))["model"]
    variables: dict = {}
    for key, (_shape, kind, path) in {**encoder_spec(cfg), **video_spec(cfg)}.items():
        node = variables
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = to_flax(kind, np.asarray(sd[key], np.float32))
    io = dict(np.load(tiny_dir / "io.npz"))
    return SAM2(cfg), variables, io
