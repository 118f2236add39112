"""Sizes of the learned flow networks, as frozen configs with named variants.

* :class:`SeaRaftConfig` - SEA-RAFT (MonST3R's ``RAFT2``): ``"sea_raft_m"`` is the spring-M release
  (``congif_spring_M.json``, weights ``Tartan-C-T-TSKH-spring540x960-M.pth``), ``"sea_raft_tiny"`` the
  fixture-sized net.
* :class:`RaftV1Config` - RAFT v1: ``"raft_v1"`` (basic: raft-things / raft-sintel), ``"raft_v1_small"``.

``flow_variant(name, **overrides)`` builds a variant; ``config_from_dict`` reads ``to_dict()`` back.
``iters`` is the default number of refinement iterations of ``model.apply`` (20: what MonST3R passes).
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["SeaRaftConfig", "RaftV1Config", "FlowConfig", "FLOW_VARIANTS", "flow_variant", "config_from_dict"]

_DTYPES = ("float32", "bfloat16")
MIN_SIDE = 128  # padded input side below which the 4th pyramid level has a side of 1 (README §2.2)


def _check_common(cfg) -> None:
    if cfg.dtype not in _DTYPES:
        raise ValueError(f"{type(cfg).__name__}: dtype must be one of {_DTYPES}, got {cfg.dtype!r}")
    if cfg.corr_levels < 1 or cfg.iters < 0:
        raise ValueError(f"{type(cfg).__name__}: corr_levels >= 1 and iters >= 0 needed, "
                         f"got {cfg.corr_levels}, {cfg.iters}")


@dataclasses.dataclass(frozen=True)
class SeaRaftConfig:
    """SEA-RAFT sizes (the official args ``dim``, ``initial_dim``, ``block_dims``, ``radius``, ``num_blocks``;
    ``block_counts`` = residual blocks per encoder stage: (3, 4, 6) for ``pretrain: resnet34``)."""

    dim: int = 128
    initial_dim: int = 64
    block_dims: tuple[int, int, int] = (64, 128, 256)
    block_counts: tuple[int, int, int] = (3, 4, 6)
    radius: int = 4
    num_blocks: int = 2
    corr_levels: int = 4
    iters: int = 20
    dtype: str = "float32"

    arch = "sea_raft"

    def __post_init__(self):
        object.__setattr__(self, "block_dims", tuple(int(d) for d in self.block_dims))
        object.__setattr__(self, "block_counts", tuple(int(d) for d in self.block_counts))
        _check_common(self)
        if len(self.block_dims) != 3 or len(self.block_counts) != 3 or min(self.block_counts) < 1:
            raise ValueError(f"SeaRaftConfig: 3 stages needed, got block_dims {self.block_dims}, "
                             f"block_counts {self.block_counts}")
        if self.dim % 2 or self.dim < 4 or self.radius < 0 or self.num_blocks < 1:
            raise ValueError(f"SeaRaftConfig: even dim >= 4, radius >= 0, num_blocks >= 1 needed, got "
                             f"dim {self.dim}, radius {self.radius}, num_blocks {self.num_blocks}")

    @property
    def corr_channels(self) -> int:
        return self.corr_levels * (2 * self.radius + 1) ** 2

    def replace(self, **kw: Any) -> SeaRaftConfig:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        return {"arch": self.arch, **{f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                                      for f in dataclasses.fields(self)}}


@dataclasses.dataclass(frozen=True)
class RaftV1Config:
    """RAFT v1 sizes. ``small=False``: BasicEncoder (64/96/128, 256 out), SepConvGRU, convex upsampling;
    ``small=True``: SmallEncoder (bottleneck blocks 32/64/96), ConvGRU 3x3, bilinear x8 upsampling."""

    small: bool = False
    hidden_dim: int = 128
    context_dim: int = 128
    corr_radius: int = 4
    corr_levels: int = 4
    iters: int = 20
    dtype: str = "float32"

    arch = "raft_v1"

    def __post_init__(self):
        _check_common(self)
        if self.corr_radius < 0 or self.hidden_dim < 1 or self.context_dim < 1:
            raise ValueError(f"RaftV1Config: invalid sizes hidden {self.hidden_dim}, context {self.context_dim}, "
                             f"radius {self.corr_radius}")

    @property
    def corr_channels(self) -> int:
        return self.corr_levels * (2 * self.corr_radius + 1) ** 2

    @property
    def fnet_dim(self) -> int:
        return 128 if self.small else 256

    def replace(self, **kw: Any) -> RaftV1Config:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        return {"arch": self.arch, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)}}


FlowConfig = SeaRaftConfig | RaftV1Config

FLOW_VARIANTS: dict[str, FlowConfig] = {
    "sea_raft_m": SeaRaftConfig(),
    "sea_raft_tiny": SeaRaftConfig(dim=32, initial_dim=16, block_dims=(16, 24, 32), radius=3),
    "raft_v1": RaftV1Config(),
    "raft_v1_small": RaftV1Config(small=True, hidden_dim=96, context_dim=64, corr_radius=3),
}


def flow_variant(name: str, **overrides: Any) -> FlowConfig:
    """A named variant (``sea_raft_m``, ``sea_raft_tiny``, ``raft_v1``, ``raft_v1_small``) with overrides."""
    if name not in FLOW_VARIANTS:
        raise ValueError(f"unknown flow variant {name!r}; known: {', '.join(FLOW_VARIANTS)}")
    return FLOW_VARIANTS[name].replace(**overrides)


def config_from_dict(d: dict[str, Any]) -> FlowConfig:
    """Inverse of ``to_dict()``; raises ValueError naming a bad field."""
    d = dict(d)
    arch = d.pop("arch", None)
    cls = {"sea_raft": SeaRaftConfig, "raft_v1": RaftV1Config}.get(arch)
    if cls is None:
        raise ValueError(f"flow config: 'arch' must be 'sea_raft' or 'raft_v1', got {arch!r}")
    names = {f.name for f in dataclasses.fields(cls)}
    extra = sorted(set(d) - names)
    if extra:
        raise ValueError(f"flow config: unknown field {extra[0]!r} for {arch}")
    return cls(**d)
