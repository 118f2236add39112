"""SAM2.1 checkpoints: the released ``.pt`` (torch-free, restricted unpickler) and orbax folders.

``load_sam2(source, config)`` -> ``(SAM2(cfg), variables)``. A ``.pt`` is ``{'model': state_dict}`` (a bare
state_dict is accepted too); every key must be in the merged spec of ``keys_encoder.encoder_spec`` and
``keys_video.video_spec`` with its exact shape, as the official loader is strict. An orbax folder from
``save_sam2`` holds ``sam2_config.json`` and ``variables/`` and carries its own config. Every problem is a
one-line ``CheckpointError`` naming the file and the key (with both shapes for a wrong shape).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from monst3r_jax.atomic import atomic_dir, refuse_non_empty
from monst3r_jax.io.orbax_tree import check_tree_shapes, restore_checked
from monst3r_jax.io.torch_pickle import CheckpointError, load_torch_file
from monst3r_jax.sam2.config import SAM2Config
from monst3r_jax.sam2.keys_encoder import Spec, encoder_spec, to_flax, to_torch
from monst3r_jax.sam2.yaml_config import sam2_config

__all__ = ["CONFIG_FILE", "CheckpointError", "full_spec", "load_sam2", "sam2_model", "save_sam2",
           "state_dict_to_variables", "variables_to_state_dict"]

CONFIG_FILE = "sam2_config.json"
VARIABLES_DIR = "variables"


def full_spec(cfg: SAM2Config) -> Spec:
    """encoder_spec ∪ video_spec: every key of the released state_dict."""
    from monst3r_jax.sam2.keys_video import video_spec

    enc, vid = encoder_spec(cfg), video_spec(cfg)
    both = sorted(set(enc) & set(vid))
    if both:
        raise RuntimeError(f"SAM2 specs overlap on {both[:3]}")
    return {**enc, **vid}


def _preview(keys: list[str], n: int = 3) -> str:
    return ", ".join(keys[:n]) + (f", ... ({len(keys)} in all)" if len(keys) > n else "")


def _set(tree: dict, path: tuple[str, ...], value: Any) -> None:
    for p in path[:-1]:
        tree = tree.setdefault(p, {})
    tree[path[-1]] = value


def _get(tree: Any, path: tuple[str, ...]) -> Any:
    for p in path:
        tree = tree[p]
    return tree


def state_dict_to_variables(sd: dict[str, Any], spec: Spec, source: str = "state_dict",
                            prefix: str = "", consume: bool = False) -> dict:
    """torch names -> nested flax variables (float32 numpy). ``prefix`` restricts the check to keys starting
    with it (e.g. 'image_encoder.' to convert the encoder alone); raises CheckpointError (one line).
    ``consume``: entries are removed from ``sd`` as they are converted and each leaf becomes a jax array at
    once, so the checkpoint is not held twice (hiera-l: 0.9 GB)."""
    keys = {k for k in sd if k.startswith(prefix)}
    _require_sam2(keys, source)
    for name in (n for n in spec if n in keys):  # a wrong size first: it names the config to pass
        shape = tuple(np.shape(sd[name]))
        if shape != tuple(spec[name][0]):
            raise CheckpointError(f"{source}: {name} has shape {shape}, the config needs {tuple(spec[name][0])} "
                                  "(a checkpoint of another SAM2 size? pass its config)")
    unknown, missing = sorted(keys - set(spec)), sorted(set(spec) - keys)
    if unknown:
        raise CheckpointError(f"{source}: unexpected key {unknown[0]} for this SAM2 config "
                              f"({len(unknown)} unexpected: {_preview(unknown)})")
    if missing:
        raise CheckpointError(f"{source}: missing key {missing[0]} ({len(missing)} missing: {_preview(missing)})")
    out: dict = {}
    bad = [n for n in spec if not isinstance(sd[n], np.ndarray)
           or not (sd[n].dtype.kind == "f" or sd[n].dtype.name == "bfloat16")]
    if bad:
        w = sd[bad[0]]
        raise CheckpointError(f"{source}: {bad[0]} is not a float tensor ({type(w).__name__} "
                              f"{getattr(w, 'dtype', '')})")
    if consume:
        import jax.numpy as jnp
    for name, (_shape, kind, path) in spec.items():
        w = to_flax(kind, np.asarray(sd.pop(name) if consume else sd[name], np.float32))
        _set(out, path, jnp.asarray(w) if consume else w)
    return out


def _require_sam2(keys: set[str], source: str) -> None:
    if not any(k.startswith("image_encoder.trunk.") for k in keys):
        raise CheckpointError(f"{source}: not a SAM2 checkpoint (no 'image_encoder.trunk.*' keys; "
                              f"{len(keys)} keys{' such as ' + _preview(sorted(keys)) if keys else ''})")


def variables_to_state_dict(variables: Any, spec: Spec) -> dict[str, np.ndarray]:
    """Inverse of ``state_dict_to_variables`` (released names and layouts, float32)."""
    out = {}
    for name, (shape, kind, path) in spec.items():
        try:
            w = np.asarray(_get(variables, path), np.float32)
        except (KeyError, TypeError):
            raise CheckpointError(f"variables lack {'/'.join(path)} (torch {name})") from None
        out[name] = to_torch(kind, w)
        if out[name].shape != tuple(shape):
            raise CheckpointError(f"{name}: variables give shape {out[name].shape}, expected {tuple(shape)}")
    return out


def _flatten(tree: Any, prefix: tuple = ()) -> dict[tuple, Any]:
    if hasattr(tree, "items"):
        out: dict = {}
        for k, v in tree.items():
            out.update(_flatten(v, prefix + (k,)))
        return out
    return {prefix: tree}


def abstract_variables(model: Any) -> dict:
    """Shapes of ``model.init`` (jax.eval_shape: nothing is computed or allocated)."""
    import jax

    from monst3r_jax.sam2.model import init_args

    return jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), *init_args(model.cfg)))


def _check_against(variables: dict, abstract: dict, source: str) -> None:
    check_tree_shapes(variables, abstract, f"{source}: variables do not fit the SAM2 model")


def sam2_model(cfg: SAM2Config):
    """`SAM2(cfg)`, the linen module of the whole model (monst3r_jax.sam2.model)."""
    from monst3r_jax.sam2.model import SAM2

    return SAM2(cfg)


def _state_dict_of(obj: Any, source: str) -> dict:
    if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        obj = obj["model"]
    if not isinstance(obj, dict) or not all(isinstance(k, str) for k in obj):
        raise CheckpointError(f"{source}: expected {{'model': state_dict}} or a state_dict, got "
                              f"{type(obj).__name__}")
    _require_sam2(set(obj), source)
    return obj


def load_sam2(checkpoint: str | os.PathLike, config: str | os.PathLike | SAM2Config = "sam2.1_hiera_l",
              dtype: str | None = None) -> tuple[Any, dict]:
    """``(SAM2(cfg), variables)`` from a released ``.pt`` (``config``: a variant name, a yaml path or a
    ``SAM2Config``) or from an orbax folder written by ``save_sam2`` (its own config; ``config`` ignored).
    ``dtype`` overrides the compute dtype (parameters stay float32)."""
    src = os.fspath(checkpoint)
    p = Path(src)
    if p.is_dir():
        cfg, variables = _read_orbax(p, dtype)
        return sam2_model(cfg), variables
    try:
        cfg = sam2_config(config)
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    if dtype is not None:
        cfg = cfg.replace(dtype=dtype)
    sd = _state_dict_of(load_torch_file(src), src)
    variables = state_dict_to_variables(sd, full_spec(cfg), src, consume=True)
    model = sam2_model(cfg)
    _check_against(variables, abstract_variables(model), src)
    return model, variables


def _read_orbax(folder: Path, dtype: str | None) -> tuple[SAM2Config, dict]:

    cfg_file, vdir = folder / CONFIG_FILE, (folder / VARIABLES_DIR).absolute()
    if not cfg_file.is_file() or not vdir.is_dir():
        raise CheckpointError(f"{folder}: not a SAM2 orbax folder ({CONFIG_FILE} + {VARIABLES_DIR}/ expected)")
    try:
        cfg = SAM2Config.from_dict(json.loads(cfg_file.read_text(encoding="utf-8"))).validate()
    except (OSError, ValueError, TypeError) as e:
        raise CheckpointError(f"{cfg_file}: invalid SAM2 config ({str(e).splitlines()[0]})") from None
    if dtype is not None:
        cfg = cfg.replace(dtype=dtype)
    abstract = abstract_variables(sam2_model(cfg))
    return cfg, restore_checked(vdir, abstract, f"{folder}: variables do not fit the SAM2 model", str(folder),
                                "SAM2 variables")


def save_sam2(path: str | os.PathLike, model: Any, variables: dict, overwrite: bool = False) -> Path:
    """Write ``path/`` = ``sam2_config.json`` + ``variables/`` (orbax), atomically; a non-empty ``path`` is
    refused unless ``overwrite``."""
    import jax
    import orbax.checkpoint as ocp

    dest = Path(path).absolute()
    refuse_non_empty(dest, overwrite, "SAM2 checkpoint folder", "pass overwrite=True", CheckpointError)
    cfg = getattr(model, "cfg", None)
    if not isinstance(cfg, SAM2Config):
        raise CheckpointError(f"save_sam2 needs a SAM2 model (with a SAM2Config .cfg), got {type(model).__name__}")
    arrays = jax.tree.map(np.asarray, variables)
    _check_against(arrays, abstract_variables(model), "save_sam2")
    ckptr = ocp.StandardCheckpointer()
    with atomic_dir(dest) as tmp:
        try:
            (tmp / CONFIG_FILE).write_text(json.dumps(cfg.to_dict(), indent=1) + "\n", encoding="utf-8")
            ckptr.save(tmp / VARIABLES_DIR, arrays)
            ckptr.wait_until_finished()
        finally:
            ckptr.close()
    return dest
