"""Read an official SAM2 (hydra) model yaml into a ``SAM2Config``; ``sam2_config`` resolves a variant name, an
alias or a yaml path.

Only the ``model:`` section is read. Every key there must be one this port understands: an unknown key, a
``_target_`` naming another class, or a value the port does not implement (e.g. ``normalize: false``) raises
a one-line ``ValueError`` naming the file and the key, so a yaml of a different network is refused instead
of silently half-read. Training-only keys (dropout, compile flags) are accepted and ignored.
"""

from __future__ import annotations

import os
import typing
from typing import Any

from monst3r_jax.sam2.config import (
    VARIANTS,
    FuserConfig,
    HieraConfig,
    MaskDownSamplerConfig,
    MemoryAttentionConfig,
    MemoryEncoderConfig,
    NeckConfig,
    RoPEAttentionConfig,
    SAM2Config,
)

__all__ = ["config_from_yaml", "sam2_config"]

_ALIASES = {"hiera_l": "sam2.1_hiera_l", "sam2.1_hiera_large": "sam2.1_hiera_l", "large": "sam2.1_hiera_l"}

# the classes each section must build (the part of `_target_` after the last '.')
_TARGETS = {
    "model": ("SAM2Base", "SAM2VideoPredictor", "SAM2Train"), "image_encoder": ("ImageEncoder",),
    "trunk": ("Hiera",), "neck": ("FpnNeck",), "position_encoding": ("PositionEmbeddingSine",),
    "memory_attention": ("MemoryAttention",), "layer": ("MemoryAttentionLayer", "CXBlock"),
    "self_attention": ("RoPEAttention",), "cross_attention": ("RoPEAttention",),
    "memory_encoder": ("MemoryEncoder",), "mask_downsampler": ("MaskDownSampler",), "fuser": ("Fuser",),
}
_IGNORED = {"dropout", "compile_image_encoder", "drop_path_rate", "freeze_image_encoder"}


class _Section:
    """A yaml mapping whose keys are consumed one by one; leftovers are reported as unknown."""

    def __init__(self, d: Any, where: str, path: str) -> None:
        if not isinstance(d, dict):
            raise ValueError(f"{path}: '{where}' is not a mapping")
        self.d, self.where, self.path = dict(d), where, path
        target = self.d.pop("_target_", None)
        name = where.rsplit(".", 1)[-1]
        if target is not None and name in _TARGETS and str(target).rsplit(".", 1)[-1] not in _TARGETS[name]:
            raise ValueError(f"{path}: {where}._target_ is {target!r}, expected one of {_TARGETS[name]}")
        for k in _IGNORED & set(self.d):
            self.d.pop(k)

    def sub(self, key: str, required: bool = False) -> _Section:
        if required and key not in self.d:
            raise ValueError(f"{self.path}: missing section {self.where}.{key}")
        return _Section(self.d.pop(key, {}), f"{self.where}.{key}", self.path)

    def take(self, out: dict, names: tuple[str, ...]) -> dict:
        for n in names:
            if n in self.d:
                v = self.d.pop(n)
                out[n] = tuple(v) if isinstance(v, list) else v
        return out

    def expect(self, key: str, value: Any) -> None:
        if key in self.d and self.d.pop(key) != value:
            raise ValueError(f"{self.path}: {self.where}.{key} must be {value!r} (the only value this port supports)")

    def done(self) -> None:
        if self.d:
            raise ValueError(f"{self.path}: unknown key {self.where}.{sorted(self.d)[0]}")


def _make(cls: type, kw: dict, path: str):
    """``cls(**kw)`` with yaml scalars coerced to the field types (PyYAML reads '1e-6' as a string and 10000
    as an int; hydra's OmegaConf reads both as numbers)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for k, v in kw.items():
        want = hints[k]
        try:
            if want is float:
                v = float(v)
            elif want is int or want == (int | None) and v is not None:
                if isinstance(v, bool) or float(v) != int(float(v)):
                    raise ValueError
                v = int(float(v))
            elif want is bool and not isinstance(v, bool):
                raise ValueError
        except (TypeError, ValueError):
            tname = getattr(want, "__name__", want)
            raise ValueError(f"{path}: {cls.__name__}.{k} = {v!r} is not of type {tname}") from None
        out[k] = v
    return cls(**out)


def _position_encoding(sec: _Section) -> dict:
    pe = sec.sub("position_encoding")
    out = pe.take({}, ("num_pos_feats", "temperature"))
    pe.expect("normalize", True)
    pe.expect("scale", None)
    pe.done()
    return out


def _fields(cls: type) -> tuple[str, ...]:
    return tuple(cls.__dataclass_fields__)


def _image_encoder(m: _Section, kw: dict) -> None:
    ie = m.sub("image_encoder", required=True)
    kw.update(ie.take({}, ("scalp",)))
    trunk = ie.sub("trunk", required=True)
    kw["trunk"] = _make(HieraConfig, trunk.take({}, _fields(HieraConfig)), m.path)
    trunk.expect("return_interm_layers", True)
    trunk.done()
    neck = ie.sub("neck", required=True)
    nkw = _position_encoding(neck)
    kw["neck"] = _make(NeckConfig, neck.take(nkw, _fields(NeckConfig)), m.path)
    neck.done()
    ie.done()


def _rope(sec: _Section, key: str) -> RoPEAttentionConfig:
    a = sec.sub(key)
    out = _make(RoPEAttentionConfig, a.take({}, _fields(RoPEAttentionConfig)), sec.path)
    a.done()
    return out


def _memory_attention(m: _Section, kw: dict) -> None:
    ma = m.sub("memory_attention", required=True)
    akw = ma.take({}, ("d_model", "pos_enc_at_input", "num_layers"))
    layer = ma.sub("layer")
    d_layer = layer.d.pop("d_model", akw.get("d_model"))
    if d_layer != akw.get("d_model", d_layer):
        raise ValueError(f"{m.path}: memory_attention.layer.d_model {d_layer} != memory_attention.d_model")
    layer.take(akw, ("activation", "dim_feedforward", "pos_enc_at_attn", "pos_enc_at_cross_attn_keys",
                     "pos_enc_at_cross_attn_queries"))
    akw["self_attention"] = _rope(layer, "self_attention")
    akw["cross_attention"] = _rope(layer, "cross_attention")
    layer.done()
    ma.done()
    kw["memory_attention"] = _make(MemoryAttentionConfig, akw, m.path)


def _memory_encoder(m: _Section, kw: dict) -> None:
    me = m.sub("memory_encoder", required=True)
    ekw = _position_encoding(me)
    me.take(ekw, ("out_dim", "in_dim"))
    md = me.sub("mask_downsampler")
    ekw["mask_downsampler"] = _make(MaskDownSamplerConfig, md.take({}, _fields(MaskDownSamplerConfig)), m.path)
    md.done()
    fu = me.sub("fuser")
    layer = fu.sub("layer")
    fkw = layer.take(fu.take({}, ("num_layers",)), _fields(FuserConfig))
    layer.done()
    fu.done()
    ekw["fuser"] = _make(FuserConfig, fkw, m.path)
    me.done()
    kw["memory_encoder"] = _make(MemoryEncoderConfig, ekw, m.path)


def config_from_yaml(path: str | os.PathLike) -> SAM2Config:
    """``SAM2Config`` of an official-style yaml's ``model:`` section (validated)."""
    import yaml

    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except OSError as e:
        raise ValueError(f"{path}: cannot read SAM2 config ({e.strerror or e})") from None
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: invalid yaml ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict) or "model" not in doc:
        raise ValueError(f"{path}: no 'model:' section (not a SAM2 model config)")
    m = _Section(doc["model"], "model", path)
    kw: dict[str, Any] = {}
    _image_encoder(m, kw)
    _memory_attention(m, kw)
    _memory_encoder(m, kw)
    scalars = tuple(f for f in _fields(SAM2Config)
                    if f not in ("trunk", "neck", "memory_attention", "memory_encoder", "sam_heads", "scalp"))
    m.take(kw, scalars)
    m.d.pop("sam_mask_decoder_extra_args", None)  # the builder's overrides are SAMHeadsConfig's defaults
    m.done()
    try:
        return _make(SAM2Config, kw, path).validate()
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def sam2_config(name_or_path: str | os.PathLike | SAM2Config = "sam2.1_hiera_l") -> SAM2Config:
    """A named variant ('sam2.1_hiera_l', 'tiny'), a yaml file path, or a SAM2Config (returned validated)."""
    if isinstance(name_or_path, SAM2Config):
        return name_or_path.validate()
    s = os.fspath(name_or_path)
    key = _ALIASES.get(s, s)
    if key in VARIANTS:
        return VARIANTS[key]
    if s.endswith((".yaml", ".yml")) or os.path.isfile(s):
        return config_from_yaml(s)
    raise ValueError(f"unknown SAM2 config {s!r}: not a variant ({', '.join(sorted(VARIANTS))}) nor a yaml file")
