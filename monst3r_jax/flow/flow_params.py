"""Flow network parameters: building a model from its config, random init, and torch names <-> Flax tree.

Flax submodule names mirror the torch state_dict, so the mapping is mechanical: a trailing ``_<n>`` is a
list index (``layer1_0/conv1/kernel`` <-> ``layer1.0.conv1.weight``), kernels transpose (HWIO <-> OIHW, Dense
(in, out) <-> Linear (out, in)), BatchNorm ``scale/bias`` + ``batch_stats/{mean,var}`` <-> ``weight/bias/
running_mean/running_var``. Torch also saves every BatchNorm's ``num_batches_tracked`` (unused in eval) and the
shortcut norm twice (``bn3``/``norm3`` and ``downsample.1``): both are written and accepted here.
"""

from __future__ import annotations

import functools
import re
from typing import Any

import numpy as np

from monst3r_jax.flow.flow_config import FlowConfig, RaftV1Config, SeaRaftConfig
from monst3r_jax.io.torch_pickle import CheckpointError
from monst3r_jax.utils import aligned_empty

__all__ = ["abstract_variables", "build_flow_model", "init_flow_model", "torch_spec", "torch_state_dict",
           "variables_from_state_dict"]

_LEAF_TO_TORCH = {("params", "kernel"): "weight", ("params", "scale"): "weight", ("params", "bias"): "bias",
                  ("params", "gamma"): "gamma", ("batch_stats", "mean"): "running_mean",
                  ("batch_stats", "var"): "running_var"}
_ALIAS = re.compile(r"^(.*)\.(bn3|norm3)\.(\w+)$")


# ----------------------------------------------------------------------------------------------- model
def build_flow_model(config: FlowConfig):
    """The Flax module of a config (``SEARAFT`` or ``RAFTv1``)."""
    if isinstance(config, SeaRaftConfig):
        from monst3r_jax.flow.sea_raft import SEARAFT

        return SEARAFT(config)
    if isinstance(config, RaftV1Config):
        from monst3r_jax.flow.raft_v1 import RAFTv1

        return RAFTv1(config)
    raise TypeError(f"build_flow_model needs a SeaRaftConfig or RaftV1Config, got {type(config).__name__}")


def _init_args():
    import jax.numpy as jnp

    img = jnp.zeros((1, 128, 128, 3), jnp.float32)
    return img, img


def abstract_variables(model) -> dict:
    """Shapes of ``model.init`` (ShapeDtypeStructs), nothing computed; cached per config (tracing takes seconds)."""
    return _abstract_variables(model.config)


@functools.lru_cache(maxsize=16)
def _abstract_variables(config: FlowConfig) -> dict:
    import jax

    model = build_flow_model(config)
    return jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), *_init_args(), iters=1))


def init_flow_model(config: FlowConfig, seed: int = 0) -> tuple[Any, dict]:
    """``(model, variables)`` with random weights (nothing is traced or compiled): conv/linear kernels
    N(0, 2/fan_in), biases 0, norm scales 1, running stats (0, 1), layer scale 1e-6. For tests/benchmarks."""
    import jax

    model = build_flow_model(config)
    rng = np.random.default_rng(seed)
    variables: dict = {}
    for (coll, *path), leaf in _flatten(abstract_variables(model)).items():
        shape, name = tuple(leaf.shape), path[-1]
        if name == "kernel":
            w = rng.standard_normal(shape) * np.sqrt(2.0 / max(1, int(np.prod(shape[:-1]))))
        elif name in ("scale", "var"):
            w = np.ones(shape)
        elif name == "gamma":
            w = np.full(shape, 1e-6)
        else:
            w = np.zeros(shape)
        node = variables.setdefault(coll, {})
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[name] = w.astype(np.float32)
    return model, jax.device_put(variables)


# ----------------------------------------------------------------------------------------------- names
def _flatten(tree: Any, prefix: tuple = ()) -> dict[tuple, Any]:
    if hasattr(tree, "items"):
        out: dict[tuple, Any] = {}
        for k, v in tree.items():
            out.update(_flatten(v, prefix + (k,)))
        return out
    return {prefix: tree}


def _torch_name(collection: str, path: tuple) -> str:
    parts = [re.sub(r"^(.*)_(\d+)$", r"\1.\2", p) for p in path[:-1]]
    return ".".join(parts + [_LEAF_TO_TORCH[(collection, path[-1])]])


def _to_torch(w: np.ndarray) -> np.ndarray:
    return w.transpose(3, 2, 0, 1) if w.ndim == 4 else (w.T if w.ndim == 2 else w)


def _to_flax(w: np.ndarray) -> np.ndarray:
    return w.transpose(2, 3, 1, 0) if w.ndim == 4 else (w.T if w.ndim == 2 else w)


def torch_spec(model) -> dict[str, tuple[tuple, tuple]]:
    """torch name -> ((collection, *flax path), torch shape) of every tensor the model needs."""
    spec = {}
    for (coll, *path), leaf in _flatten(abstract_variables(model)).items():
        shape = tuple(leaf.shape)
        tshape = (shape[3], shape[2], shape[0], shape[1]) if len(shape) == 4 else shape[::-1]
        spec[_torch_name(coll, tuple(path))] = ((coll, *path), tshape)
    return spec


def _aliases(spec: dict) -> dict[str, str]:
    """alias -> canonical: the shortcut norm registered as ``downsample.1`` too (and its counters)."""
    out = {}
    for name in spec:
        m = _ALIAS.match(name)
        if m and f"{m.group(1)}.downsample.0.weight" in spec:
            out[f"{m.group(1)}.downsample.1.{m.group(3)}"] = name
    return out


def _bn_counters(spec: dict) -> set[str]:
    return {n[: -len("running_mean")] + "num_batches_tracked" for n in spec if n.endswith(".running_mean")}


def torch_state_dict(model, variables: dict, aliases: bool = True) -> dict[str, np.ndarray]:
    """Flax variables -> official torch-named state_dict (with alias keys and BN counters when ``aliases``)."""
    flat = {k: np.asarray(v, np.float32) for k, v in _flatten(variables).items()}
    out: dict[str, np.ndarray] = {}
    for name, (key, _) in torch_spec(model).items():
        out[name] = np.ascontiguousarray(_to_torch(flat[key]))
    if aliases:
        for n in sorted(_bn_counters(out)):
            out[n] = np.array(0, np.int64)
        spec_aliases = _aliases(out)
        for n in sorted(_bn_counters(spec_aliases)):
            out[n] = np.array(0, np.int64)
        for alias, canon in spec_aliases.items():
            out[alias] = out[canon]
    return out


def variables_from_state_dict(model, state_dict: dict[str, np.ndarray], source: str = "state_dict") -> dict:
    """torch-named arrays -> Flax variables {'params', 'batch_stats'} (float32 numpy); strict like ``strict=True``
    except that alias names, ``num_batches_tracked`` counters and a missing alias twin are accepted."""
    spec = torch_spec(model)
    aliases = _aliases(spec)
    counters = _bn_counters(spec) | _bn_counters(aliases)
    sd = dict(state_dict)
    for alias, canon in aliases.items():
        if alias in sd:
            a = sd.pop(alias)
            if canon not in sd:
                sd[canon] = a
            elif np.shape(a) != np.shape(sd[canon]):
                raise CheckpointError(f"{source}: alias '{alias}' has shape {tuple(np.shape(a))} but "
                                      f"'{canon}' has {tuple(np.shape(sd[canon]))}")
    for n in counters:
        sd.pop(n, None)
    unknown = sorted(set(sd) - set(spec))
    if unknown:
        raise CheckpointError(f"{source}: unexpected key '{unknown[0]}' {tuple(np.shape(sd[unknown[0]]))} for the "
                              f"inferred architecture ({len(unknown)} unexpected keys)")
    missing = [n for n in spec if n not in sd]
    if missing:
        raise CheckpointError(f"{source}: missing key '{missing[0]}' (expected shape {spec[missing[0]][1]}; "
                              f"{len(missing)} missing keys)")
    variables: dict = {}
    for name, ((coll, *path), tshape) in spec.items():
        w = np.asarray(sd[name])
        if tuple(w.shape) != tshape:
            raise CheckpointError(f"{source}: key '{name}' has shape {tuple(w.shape)}, the model needs {tshape}")
        if not np.issubdtype(w.dtype, np.floating) and w.dtype.name != "bfloat16":
            raise CheckpointError(f"{source}: key '{name}' has non-float dtype {w.dtype}")
        node = variables.setdefault(coll, {})
        for p in path[:-1]:
            node = node.setdefault(p, {})
        leaf = aligned_empty(_to_flax(w).shape, np.float32)  # one copy, in Flax layout (see utils.aligned_empty)
        leaf[...] = _to_flax(w)
        node[path[-1]] = leaf
    return variables
