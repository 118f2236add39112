"""Training configuration as code (big_vision style): frozen dataclasses, python config files with a
`get_config()`, and `key.sub=value` overrides from the command line.

    cfg = load_config("configs/tiny_synthetic.py", ["optim.lr=1e-4", "total_steps=10"])

Lengths are in loader micro-steps ("steps"); one optimizer update happens every optim.accum_iter steps.
`optim.iters_per_epoch` is filled in by the trainer from the loader length.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.machinery
import importlib.util
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from monst3r_jax.train.optim import OptimConfig


@dataclass(frozen=True)
class DataConfig:
    kind: str = "synthetic"  # 'synthetic' (procedural scenes) | 'paper' (train_mixture / eval_mixtures)
    batch_size: int = 4  # pairs per device per micro-step (the official per-GPU batch)
    resolutions: tuple = ((96, 64),)  # (W, H), landscape; one drawn per batch
    aug_focal: float | None = 0.9
    aug_crop: int = 16
    jitter: bool = True
    z_far: float = 80.0
    num_workers: int = 2
    prefetch: int = 2
    # kind='paper'
    roots: dict = field(default_factory=dict)  # dataset name -> folder (see data.mixtures)
    sizes: dict = field(default_factory=dict)  # per-epoch sizes overriding TRAIN_SIZES
    eval_size: int = 1000  # pairs per held-out set
    # kind='synthetic': scenes rendered at synth_hw, pairs strides 1..synth_max_stride
    synth_kinds: tuple = ("room_orbit",)
    synth_scenes: int = 8
    synth_frames: int = 12
    synth_hw: tuple = (64, 96)
    synth_max_stride: int = 3
    synth_seed: int = 0
    synth_epoch_size: int = 256  # pairs per epoch
    eval_scenes: int = 2  # held-out scenes (seeds synth_seed + 10_000 + i)
    eval_batch_size: int = 4  # pairs per device for evaluation

    def __post_init__(self):
        if self.kind not in ("synthetic", "paper"):
            raise ValueError(f"data.kind={self.kind!r}; expected 'synthetic' or 'paper'")
        if self.batch_size < 1:
            raise ValueError(f"data.batch_size must be >= 1, got {self.batch_size}")


@dataclass(frozen=True)
class CheckpointConfig:
    every_steps: int = 0  # save interval in micro-steps; 0: every_epochs · iters_per_epoch
    every_epochs: float = 1.0
    keep_every_steps: int = 0  # keep_period in micro-steps; 0: keep_every_epochs · iters_per_epoch (0: none)
    keep_every_epochs: float = 0.0


@dataclass(frozen=True)
class TrainConfig:
    model: str = "tiny_linear"  # a config.model_config variant name
    model_overrides: dict = field(default_factory=dict)  # ModelConfig field overrides
    init: str | None = None  # checkpoint for load_model (official .pth, HF id, orbax folder); None: random
    dtype: str = "float32"  # compute dtype ('bfloat16' for mixed precision); params stay float32
    remat: bool = False
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(accum_iter=1))
    total_steps: int = 0  # stop after this many micro-steps; 0: optim.epochs full epochs
    alpha: float = 0.2  # ConfLoss alpha
    eval_every_steps: int = 0  # 0: eval_every_epochs
    eval_every_epochs: float = 1.0  # 0: never
    ckpt: CheckpointConfig = field(default_factory=CheckpointConfig)
    log_every: int = 10
    seed: int = 0
    workdir: str = "runs/default"

    def __post_init__(self):
        for name in ("total_steps", "eval_every_steps", "seed"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.log_every < 1:
            raise ValueError(f"log_every must be >= 1, got {self.log_every}")
        if self.eval_every_epochs < 0:
            raise ValueError(f"eval_every_epochs must be >= 0, got {self.eval_every_epochs}")


# --------------------------------------------------------------------------------------- overrides
def _coerce(value: str, current: Any, hint: Any) -> Any:
    """Parse a command-line value like the field it replaces (literal_eval, else the raw string)."""
    try:
        v = ast.literal_eval(value)
    except (ValueError, SyntaxError):
        v = value
    if isinstance(current, bool) and isinstance(v, str):
        v = v.lower() in ("1", "true", "yes", "on")
    elif isinstance(current, float) and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    elif isinstance(current, tuple) and isinstance(v, list):
        v = tuple(v)
    elif v == "None":
        v = None
    if isinstance(v, list):
        v = tuple(v)
    return v


def override(cfg: Any, key: str, value: str) -> Any:
    """cfg with the dotted `key` set from the string `value` (nested dataclasses and dicts)."""
    head, _, rest = key.partition(".")
    if isinstance(cfg, dict):
        cur = cfg.get(head)
        new = override(cur, rest, value) if rest else _coerce(value, cur, None)
        return {**cfg, head: new}
    if not dataclasses.is_dataclass(cfg):
        raise ValueError(f"cannot set {key!r}: parent is a {type(cfg).__name__}, not a config")
    names = {f.name for f in dataclasses.fields(cfg)}
    if head not in names:
        raise ValueError(f"unknown config field {head!r} in {type(cfg).__name__}; known: {sorted(names)}")
    cur = getattr(cfg, head)
    if rest:
        return dataclasses.replace(cfg, **{head: override(cur, rest, value)})
    hint = typing.get_type_hints(type(cfg)).get(head)
    new = _coerce(value, cur, hint)
    _check_type(head, value, new, cur)
    return dataclasses.replace(cfg, **{head: new})


def _check_type(name: str, text: str, new: Any, cur: Any) -> None:
    """A value of another kind than the field's current one (an int field given 'abc') is refused."""
    if cur is None or new is None:
        return
    kinds = {bool: (bool,), int: (int,), float: (int, float), str: (str,), tuple: (tuple,)}
    for kind, ok in kinds.items():
        if type(cur) is kind:
            if not isinstance(new, ok) or (kind is not bool and isinstance(new, bool)):
                raise ValueError(f"{name} expects {'a number' if kind is float else kind.__name__}, got {text!r}")
            return


def apply_overrides(cfg: TrainConfig, items: list[str] | None) -> TrainConfig:
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
        k, v = item.split("=", 1)
        cfg = override(cfg, k.strip(), v.strip())
    return cfg


def load_config(path: str | Path, overrides: list[str] | None = None) -> TrainConfig:
    """Import a config file and call its get_config() (optionally `path:arg` -> get_config(arg))."""
    spath, _, arg = str(path).partition(":")
    p = Path(spath)
    if not p.is_file():
        raise FileNotFoundError(f"config file {p} not found")
    # an explicit source loader: any file name is read as Python (spec_from_file_location wants '.py')
    loader = importlib.machinery.SourceFileLoader(f"_monst3r_cfg_{p.stem}", str(p))
    spec = importlib.util.spec_from_loader(loader.name, loader)
    mod = importlib.util.module_from_spec(spec)
    try:
        loader.exec_module(mod)
    except (SyntaxError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: not a Python config file ({type(e).__name__}: {e})") from None
    except Exception as e:  # the config's own code failed: one line, not its traceback
        raise ValueError(f"{p}: running the config failed ({type(e).__name__}: {e})") from None
    if not hasattr(mod, "get_config"):
        raise ValueError(f"{p}: defines no get_config()")
    cfg = mod.get_config(arg) if arg else mod.get_config()
    if not isinstance(cfg, TrainConfig):
        raise ValueError(f"{p}: get_config() returned {type(cfg).__name__}, expected TrainConfig")
    return apply_overrides(cfg, overrides)


def to_dict(cfg: TrainConfig) -> dict:
    """JSON-able dict (for checkpoint meta and the run folder)."""
    def conv(x):
        if dataclasses.is_dataclass(x):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, dict):
            return {str(k): conv(v) for k, v in x.items()}
        if isinstance(x, (tuple, list)):
            return [conv(v) for v in x]
        if isinstance(x, float) and x in (float("inf"), float("-inf")):
            return repr(x)
        return x
    return conv(cfg)
