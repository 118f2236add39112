"""Flow network checkpoints: released ``.pth`` / Hugging Face folders in, orbax folders in and out.

``load_flow_model(source, dtype="float32", config=None) -> (model, variables)`` reads

* a released ``.pth`` (plain ``{key: tensor}``, with or without the ``module.`` prefix, alias keys such as
  ``bn3`` / ``downsample.1`` present), read torch-free by the restricted unpickler;
* a ``.safetensors`` file or a Hugging Face ``save_pretrained`` folder (``model.safetensors`` whose metadata
  lists the dropped aliases; ``config.json`` inside optional);
* an orbax folder written by :func:`save_flow_model` (``flow_config.json`` + ``variables/``).

The architecture (SEA-RAFT / RAFT v1 / small, widths, block counts, radius, refinement blocks) is inferred
from tensor shapes; an official args ``config.json`` (inside an HF folder, beside a ``.pth``, or passed as
``config``) is cross-checked against them. Torch names map mechanically to the Flax tree
(``layer1.0.conv1.weight`` <-> ``layer1_0/conv1/kernel``); every problem is one ``CheckpointError`` line.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from monst3r_jax.flow.flow_config import FlowConfig, RaftV1Config, SeaRaftConfig, config_from_dict
from monst3r_jax.flow.flow_params import (
    abstract_variables,
    build_flow_model,
    init_flow_model,
    torch_state_dict,
    variables_from_state_dict,
)
from monst3r_jax.io.orbax_tree import restore_checked
from monst3r_jax.io.torch_pickle import CheckpointError, load_torch_file, release_pages
from monst3r_jax.utils import release_memory, to_device_shared

__all__ = ["CheckpointError", "build_flow_model", "init_flow_model", "load_flow_model", "save_flow_model",
           "infer_flow_config", "is_flow_checkpoint", "read_flow_state_dict", "torch_state_dict",
           "variables_from_state_dict"]

CONFIG_FILE = "flow_config.json"
VARIABLES_DIR = "variables"


# ----------------------------------------------------------------------------------------------- reading
def _strip_prefix(sd: dict) -> dict:
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in sd.items()}


def read_flow_state_dict(path: str | os.PathLike, mmap: bool = False) -> dict[str, np.ndarray]:
    """A ``.pth`` / ``.safetensors`` file or an HF folder -> torch-named arrays, ``module.`` stripped.

    ``mmap=True``: a ``.pth``'s tensors are read-only views of a memory map of the file
    (``torch_pickle.load_torch_file``); drop their pages with ``torch_pickle.release_pages`` once copied."""
    from monst3r_jax.io import hf

    p = Path(path)
    if p.is_dir():
        if not (p / hf.WEIGHTS_NAME).is_file():
            raise CheckpointError(f"{p}: folder holds no {hf.WEIGHTS_NAME} (nor {CONFIG_FILE} + {VARIABLES_DIR}/)")
        return _strip_prefix(hf.read_safetensors(p / hf.WEIGHTS_NAME))
    if p.suffix == ".safetensors":
        return _strip_prefix(hf.read_safetensors(p))
    obj = load_torch_file(p, mmap=mmap)
    if isinstance(obj, dict) and len(obj) <= 8 and any(isinstance(obj.get(k), dict) for k in ("state_dict", "model")):
        obj = next(obj[k] for k in ("state_dict", "model") if isinstance(obj.get(k), dict))
    if not isinstance(obj, dict) or not obj:
        raise CheckpointError(f"{p}: expected a {{key: tensor}} state_dict, got {type(obj).__name__}")
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, np.ndarray)]
    if bad:
        raise CheckpointError(f"{p}: state_dict entry {bad[0]!r} is not a tensor ({type(obj[bad[0]]).__name__})")
    return _strip_prefix(obj)


def _shape(sd: dict, key: str, source: str) -> tuple:
    if key not in sd:
        raise CheckpointError(f"{source}: missing key '{key}' needed to infer the architecture")
    return tuple(np.shape(sd[key]))


def _radius(channels: int, levels: int, key: str, source: str) -> int:
    r = (math.isqrt(channels // levels) - 1) // 2
    if levels * (2 * r + 1) ** 2 != channels:
        raise CheckpointError(f"{source}: '{key}' has {channels} input channels, not {levels}*(2r+1)^2")
    return r


def infer_flow_config(sd: dict[str, np.ndarray], source: str = "state_dict") -> FlowConfig:
    """Architecture from tensor shapes; CheckpointError for a state_dict of another network."""
    if "update_block.refine.0.gamma" in sd or "init_conv.weight" in sd:
        dim = _shape(sd, "init_conv.weight", source)[0] // 2
        dims = tuple(_shape(sd, f"cnet.layer{s}.0.conv1.weight", source)[0] for s in (1, 2, 3))
        counts = tuple(sum(1 for i in range(64) if f"cnet.layer{s}.{i}.conv1.weight" in sd) for s in (1, 2, 3))
        nb = sum(1 for i in range(64) if f"update_block.refine.{i}.gamma" in sd)
        cin = _shape(sd, "update_block.encoder.convc1.weight", source)[1]
        return SeaRaftConfig(dim=dim, initial_dim=_shape(sd, "cnet.conv1.weight", source)[0], block_dims=dims,
                             block_counts=counts, radius=_radius(cin, 4, "update_block.encoder.convc1.weight",
                                                                 source), num_blocks=max(nb, 1))
    for small, gkey in ((False, "update_block.gru.convz1.weight"), (True, "update_block.gru.convz.weight")):
        if gkey in sd:
            hidden = _shape(sd, gkey, source)[0]
            cin = _shape(sd, "update_block.encoder.convc1.weight", source)[1]
            return RaftV1Config(small=small, hidden_dim=hidden,
                                context_dim=_shape(sd, "cnet.conv2.weight", source)[0] - hidden,
                                corr_radius=_radius(cin, 4, "update_block.encoder.convc1.weight", source))
    first = next(iter(sd), None)
    raise CheckpointError(f"{source}: not a SEA-RAFT or RAFT v1 checkpoint (no 'update_block.refine.*' or "
                          f"'update_block.gru.*' keys; first key {first!r})")


_ARGS_FIELDS = {"sea_raft": {"dim": "dim", "initial_dim": "initial_dim", "block_dims": "block_dims",
                             "radius": "radius", "num_blocks": "num_blocks"},
                "raft_v1": {"small": "small", "corr_radius": "corr_radius", "corr_levels": "corr_levels",
                            "hidden_dim": "hidden_dim", "context_dim": "context_dim"}}
_PRETRAIN_BLOCKS = {"resnet34": (3, 4, 6), "resnet18": (2, 2, 2)}


def _check_args(cfg: FlowConfig, args: dict, source: str) -> None:
    """Cross-check an official args dict (``congif_spring_M.json`` form or RAFT v1 args) against the shapes."""
    if not isinstance(args, dict):
        raise CheckpointError(f"{source}: config must be a JSON object, got {type(args).__name__}")
    if "arch" in args:
        try:
            want = config_from_dict(args)
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{source}: {e}") from None
        pairs = [(f, getattr(want, f), getattr(cfg, f)) for f in want.to_dict() if f not in ("iters", "dtype")]
    else:
        pairs = [(k, args[k], getattr(cfg, f)) for k, f in _ARGS_FIELDS[cfg.arch].items() if k in args]
        if cfg.arch == "sea_raft" and args.get("pretrain") in _PRETRAIN_BLOCKS:
            pairs.append(("pretrain", _PRETRAIN_BLOCKS[args["pretrain"]], cfg.block_counts))
    for k, said, got in pairs:
        said = tuple(said) if isinstance(said, list) else said
        if said != got:
            raise CheckpointError(f"{source}: config says {k}={said!r} but the tensors say {got!r}")


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: unreadable config ({type(e).__name__}: {e})") from None


def _sidecar_config(p: Path) -> tuple[dict | None, str]:
    cand = p / "config.json" if p.is_dir() else p.with_name("config.json")
    if cand.is_file():
        args = _read_json(cand)
        keys = set(_ARGS_FIELDS["sea_raft"]) | set(_ARGS_FIELDS["raft_v1"]) | {"arch"}
        if isinstance(args, dict) and keys & set(args):
            return args, str(cand)
    return None, ""


def load_flow_model(source: str | os.PathLike, dtype: str = "float32", config: Any = None) -> tuple[Any, dict]:
    """``(model, variables)`` from a ``.pth`` / ``.safetensors`` / HF folder / orbax folder (see module doc).

    ``dtype`` is the compute dtype ('float32' or 'bfloat16'; params stay float32). ``config``: optional
    args dict, ``config.json`` path or FlowConfig, cross-checked against the tensor shapes."""
    import jax

    p = Path(os.fspath(source))
    if not p.exists():
        raise CheckpointError(f"{p}: no such file or folder")
    if p.is_dir() and (p / CONFIG_FILE).is_file():
        model, variables = _load_orbax(p, dtype)
    else:
        sd = read_flow_state_dict(p, mmap=True)
        cfg = infer_flow_config(sd, str(p))
        args, where = _sidecar_config(p)
        if config is not None:
            if isinstance(config, (SeaRaftConfig, RaftV1Config)):
                args, where = config.to_dict(), "config"
            elif isinstance(config, dict):
                args, where = config, "config"
            else:
                args, where = _read_json(Path(config)), str(config)
        if args is not None:
            _check_args(cfg, args, where)
        try:
            model = build_flow_model(cfg.replace(dtype=dtype))
        except ValueError as e:
            raise CheckpointError(f"{p}: {e}") from None
        variables = variables_from_state_dict(model, sd, str(p))
        for a in sd.values():
            release_pages(a)
        del sd
        variables = jax.tree.map(to_device_shared, variables)  # on the CPU the device arrays are these buffers
    release_memory()  # the reader's and converter's freed buffers (~1x the weights) back to the OS
    return model, variables


# ----------------------------------------------------------------------------------------------- orbax
def _load_orbax(folder: Path, dtype: str) -> tuple[Any, dict]:
    try:
        cfg = config_from_dict(_read_json(folder / CONFIG_FILE)).replace(dtype=dtype)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{folder / CONFIG_FILE}: invalid flow config ({e})") from None
    model = build_flow_model(cfg)
    target = abstract_variables(model)
    return model, restore_checked((folder / VARIABLES_DIR).absolute(), target,
                                  f"{folder}: saved variables do not fit {CONFIG_FILE}", str(folder), "variables")


def save_flow_model(path: str | os.PathLike, model: Any, variables: dict, overwrite: bool = False) -> Path:
    """Write ``path/`` = ``flow_config.json`` + ``variables/`` (orbax), atomically; a non-empty ``path`` is
    refused unless ``overwrite``."""
    import jax
    import orbax.checkpoint as ocp

    from monst3r_jax.atomic import atomic_dir, refuse_non_empty

    dest = Path(path).absolute()
    refuse_non_empty(dest, overwrite, "checkpoint folder", "pass overwrite=True / --overwrite", CheckpointError)
    cfg = getattr(model, "config", None)
    if not isinstance(cfg, (SeaRaftConfig, RaftV1Config)):
        raise CheckpointError(f"save_flow_model needs a SEARAFT / RAFTv1 model, got {type(model).__name__}")
    arrays = jax.tree.map(lambda a: np.asarray(a, np.float32), dict(variables))
    ckptr = ocp.StandardCheckpointer()
    with atomic_dir(dest) as tmp:
        try:
            (tmp / CONFIG_FILE).write_text(json.dumps(cfg.replace(dtype="float32").to_dict(), indent=1) + "\n",
                                           encoding="utf-8")
            ckptr.save(tmp / VARIABLES_DIR, arrays)
            ckptr.wait_until_finished()
        except BaseException:
            try:
                ckptr.close()
            except Exception:  # noqa: BLE001 - the original error is the one to report
                pass
            raise
    ckptr.close()
    return dest


_FLOW_MARKERS = (b"update_block.refine.", b"update_block.gru.")


def is_flow_checkpoint(source: str | os.PathLike) -> bool:
    """Cheap sniff (no tensor is read): an orbax folder of :func:`save_flow_model`, or a ``.pth`` / safetensors /
    HF folder whose key names are those of SEA-RAFT or RAFT v1."""
    import zipfile

    p = Path(os.fspath(source))
    if p.is_dir():
        if (p / CONFIG_FILE).is_file():
            return True
        p = p / "model.safetensors"
    if not p.is_file():
        return False
    try:
        if zipfile.is_zipfile(p):
            with zipfile.ZipFile(p) as zf:
                pkl = [n for n in zf.namelist() if n.endswith("data.pkl")]
                head = zf.read(pkl[0]) if pkl else b""
        else:
            with open(p, "rb") as f:  # safetensors: 8-byte header length, then the JSON header with the names
                n = int.from_bytes(f.read(8), "little")
                head = f.read(min(n, 1 << 26))
    except (OSError, zipfile.BadZipFile, ValueError):
        return False
    return any(m in head for m in _FLOW_MARKERS)
