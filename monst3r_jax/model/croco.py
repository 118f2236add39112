"""AsymmetricCroCo3DStereo: the DUSt3R / MonST3R network (CroCo ViT encoder, two-branch decoder, heads).

Call contract::

    pred1, pred2 = model.apply({'params': params}, img1, img2, true_shape1, true_shape2)

img (B, H, W, 3) float32 in [-1, 1], NHWC; true_shape (B, 2) int (height, width).
pred1 = {'pts3d': (B, H, W, 3), 'conf': (B, H, W)}, pred2 = {'pts3d_in_other_view', 'conf'}.

Orientation handling with static shapes (jit): per-row orientation (ManyAR patch embedding,
landscape-only heads) is a data-dependent choice. When `true_shape` is concrete (numpy, or a
closure constant under jit) the orientations present are known on the host and only those
are computed. When it is traced, both orientations are computed and selected per row with
`jnp.where`: correct for any batch, at twice the patch-embed / head cost. A host-side split
would need concrete shapes anyway, so the `where` route is the only one that works traced.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from monst3r_jax.config import ModelConfig
from monst3r_jax.model.attention import dense
from monst3r_jax.model.blocks import DecoderStep, EncoderBlock, layer_norm, run_stack
from monst3r_jax.model.heads import portrait_flags, run_heads, select_rows
from monst3r_jax.model.patch_embed import PatchEmbed, grid_positions
from monst3r_jax.model.postprocess import postprocess


def _interleave(a, b, axis: int = 0):
    """[a0, b0, a1, b1, ...] along `axis` (None passes through)."""
    if a is None:
        return None
    s = jnp.stack([a, b], axis=axis + 1)
    return s.reshape(a.shape[:axis] + (2 * a.shape[axis],) + a.shape[axis + 1:])


def _split(t, n: int, axis: int = 0):
    """First n / the rest along `axis` (None passes through)."""
    if t is None:
        return None, None
    return jax.lax.slice_in_dim(t, 0, n, axis=axis), jax.lax.slice_in_dim(t, n, t.shape[axis], axis=axis)


class Encoder(nn.Module):
    """Patch embedding + ViT blocks + enc_norm. Params: patch_embed, enc_blocks (stacked), enc_norm."""

    config: ModelConfig

    @nn.compact
    def __call__(self, img, true_shape, collect: bool = False):
        cfg = self.config
        dt = jnp.dtype(cfg.dtype)
        p = cfg.patch_size
        b, h, w, _ = img.shape
        ht, wt = h // p, w // p
        pe = PatchEmbed(cfg.enc_embed_dim, p, dt, name="patch_embed")
        pos_l = jnp.broadcast_to(jnp.asarray(grid_positions(ht, wt)), (b, ht * wt, 2))
        if cfg.patch_embed == "ManyAR_PatchEmbed":
            # landscape tensor; portrait rows are stored transposed: transpose back before the conv
            # and use the portrait grid's positions
            flags = portrait_flags(true_shape)
            pos_p = jnp.broadcast_to(jnp.asarray(grid_positions(wt, ht)), (b, ht * wt, 2))
            if isinstance(flags, np.ndarray) and not flags.any():
                x, pos = pe(img), pos_l
            elif isinstance(flags, np.ndarray) and flags.all():
                x, pos = pe(jnp.swapaxes(img, 1, 2)), pos_p
            else:
                x = select_rows(flags, pe(img), pe(jnp.swapaxes(img, 1, 2)))
                pos = select_rows(flags, pos_l, pos_p)
        else:
            x, pos = pe(img), pos_l
        block_kw = dict(dim=cfg.enc_embed_dim, num_heads=cfg.enc_num_heads, mlp_ratio=cfg.mlp_ratio,
                        eps=cfg.norm_eps, freq=cfg.rope_freq, f0=cfg.rope_f0, dtype=dt, collect=collect)
        tokens = x
        x, per_block = run_stack(self, EncoderBlock, block_kw, "enc_blocks", cfg.enc_depth, x, pos,
                                 scan=cfg.scan, remat=cfg.remat)
        out = layer_norm("enc_norm", cfg.norm_eps, dt)(x).astype(jnp.float32)
        return out, pos, {"patch_tokens": tokens, "enc_blocks": per_block}


def _as_true_shape(ts, name: str, batch: int):
    """Concrete true_shape -> numpy (the model then plans orientations on the host); traced passes."""
    if not isinstance(ts, jax.Array | jax.core.Tracer):
        ts = np.asarray(ts)
    if tuple(ts.shape) != (batch, 2):
        raise ValueError(f"{name}: expected shape ({batch}, 2), got {tuple(ts.shape)}")
    return ts


def _check_image(cfg: ModelConfig, name: str, shape) -> None:
    p = cfg.patch_size
    if len(shape) != 4 or shape[-1] != 3 or shape[1] % p or shape[2] % p:
        raise ValueError(f"{name}: expected (B, H, W, 3) with H, W multiples of {p}, got {tuple(shape)}")
    if cfg.patch_embed == "ManyAR_PatchEmbed" and shape[2] < shape[1]:
        raise ValueError(f"{name}: ManyAR_PatchEmbed needs landscape tensors (W >= H; portrait images stored "
                         f"transposed), got image shape {tuple(shape)}")


def _decode_heads(mdl: nn.Module, cfg: ModelConfig, feat1, feat2, pos1, pos2, ts1, ts2, hw1, hw2, want: bool):
    """decoder_embed + both decoders + dec_norm + heads + postprocess (called inside `mdl`'s compact method).

    feat (B, T, enc_dim) float32 enc_norm output; pos (B, T, 2) int32; hw the image tensors' (H, W).
    Returns (pred1, pred2, inter or None).
    """
    dt = jnp.dtype(cfg.dtype)
    embed = dense(cfg.dec_embed_dim, "decoder_embed", dt)
    f1, f2 = embed(feat1).astype(jnp.float32), embed(feat2).astype(jnp.float32)
    step_kw = dict(dim=cfg.dec_embed_dim, num_heads=cfg.dec_num_heads, mlp_ratio=cfg.mlp_ratio,
                   eps=cfg.norm_eps, freq=cfg.rope_freq, f0=cfg.rope_f0, dtype=dt)
    _, (ys1, ys2) = run_stack(mdl, DecoderStep, step_kw, "decoder", cfg.dec_depth, (f1, f2), pos1, pos2,
                              scan=cfg.scan, remat=cfg.remat)
    dec_norm = layer_norm("dec_norm", cfg.norm_eps, dt)
    L = cfg.dec_depth
    list1 = [feat1] + [ys1[i] for i in range(L - 1)] + [dec_norm(ys1[L - 1]).astype(jnp.float32)]
    list2 = [feat2] + [ys2[i] for i in range(L - 1)] + [dec_norm(ys2[L - 1]).astype(jnp.float32)]

    inter = {} if want else None
    raw1, raw2 = run_heads(mdl, cfg, (list1, list2), (ts1, ts2), (hw1, hw2), inter)
    pred1 = postprocess(raw1, cfg.depth_mode, cfg.conf_mode)
    res2 = postprocess(raw2, cfg.depth_mode, cfg.conf_mode)
    pred2 = {"pts3d_in_other_view": res2.pop("pts3d"), **res2}
    if want:
        inter["dec1/embed"], inter["dec2/embed"] = f1, f2
        for k in range(L + 1):
            inter[f"dec1/{k:02d}"], inter[f"dec2/{k:02d}"] = list1[k], list2[k]
    return pred1, pred2, inter


class AsymmetricCroCo3DStereo(nn.Module):
    """Params: encoder{patch_embed, enc_blocks, enc_norm}, decoder_embed,
    decoder{dec_blocks, dec_blocks2} (stacked over dec_depth), dec_norm, head1, head2.

    Entry points (all share one parameter tree; use ``model.apply(..., method=...)`` for the
    split ones). The joint forward is built from the same two stages, so ``decode(encode(a),
    encode(b))`` is the joint forward up to float32 reassociation from different batch sizes:

    * ``__call__(img1, img2, true_shape1, true_shape2, symmetrized=False, return_intermediates=False)``
      -> (pred1, pred2[, inter]) (the call contract of the module docstring);
    * ``encode(img, true_shape, return_intermediates=False)`` -> feat (B, T, enc_dim) float32 (the
      enc_norm output), pos (B, T, 2) int32 (token grid positions, orientation-aware)[, inter];
    * ``decode(feat1, pos1, feat2, pos2, true_shape1, true_shape2, hw1, hw2=None,
      return_intermediates=False)`` -> (pred1, pred2[, inter]); hw = the image tensors' static
      (H, W) (the heads' output size; T must be (H/p) * (W/p)), hw2 defaults to hw1.
    """

    config: ModelConfig

    def __call__(self, img1, img2, true_shape1, true_shape2, symmetrized: bool = False,
                 return_intermediates: bool = False):
        return self._stage("pair", img1, img2, true_shape1, true_shape2, symmetrized, return_intermediates)

    def encode(self, img, true_shape, return_intermediates: bool = False):
        return self._stage("encode", img, true_shape, return_intermediates)

    def decode(self, feat1, pos1, feat2, pos2, true_shape1, true_shape2, hw1, hw2=None,
               return_intermediates: bool = False):
        return self._stage("decode", feat1, pos1, feat2, pos2, true_shape1, true_shape2, tuple(hw1),
                           tuple(hw1 if hw2 is None else hw2), return_intermediates)

    @nn.compact
    def _stage(self, stage: str, *args):
        # one compact method for every entry point: Flax allows one per module, and the
        # submodule names (the param tree) must be the same whichever entry point runs
        cfg = self.config
        if stage == "encode":
            img, ts, want = args
            _check_image(cfg, "img", img.shape)
            ts = _as_true_shape(ts, "true_shape", img.shape[0])
            feat, pos, it = Encoder(cfg, name="encoder")(img, ts, want)
            if not want:
                return feat, pos
            inter = {"patch_tokens": it["patch_tokens"], "patch_pos": pos, "enc_out": feat}
            for k in range(cfg.enc_depth):
                inter[f"enc_block_{k:02d}"] = it["enc_blocks"][k]
            return feat, pos, inter
        if stage == "decode":
            feat1, pos1, feat2, pos2, ts1, ts2, hw1, hw2, want = args
            p = cfg.patch_size
            b = feat1.shape[0]
            for v, f, q, hw in ((1, feat1, pos1, hw1), (2, feat2, pos2, hw2)):
                _check_image(cfg, f"hw{v}", (b, *hw, 3))
                t = (hw[0] // p) * (hw[1] // p)
                if tuple(f.shape) != (b, t, cfg.enc_embed_dim):
                    raise ValueError(f"feat{v}: expected ({b}, {t}, {cfg.enc_embed_dim}) for image (H, W) = {hw}, "
                                     f"got {tuple(f.shape)}")
                if tuple(q.shape) != (b, t, 2):
                    raise ValueError(f"pos{v}: expected ({b}, {t}, 2), got {tuple(q.shape)}")
            ts1 = _as_true_shape(ts1, "true_shape1", b)
            ts2 = _as_true_shape(ts2, "true_shape2", b)
            pred1, pred2, inter = _decode_heads(self, cfg, feat1, feat2, pos1, pos2, ts1, ts2, hw1, hw2, want)
            return (pred1, pred2, inter) if want else (pred1, pred2)
        if stage != "pair":
            raise ValueError(f"unknown stage {stage!r}")
        img1, img2, true_shape1, true_shape2, symmetrized, return_intermediates = args
        _check_image(cfg, "img1", img1.shape)
        _check_image(cfg, "img2", img2.shape)
        if img1.shape[0] != img2.shape[0]:
            raise ValueError(f"img1/img2 batch sizes differ: {img1.shape} vs {img2.shape}")
        true_shape1 = _as_true_shape(true_shape1, "true_shape1", img1.shape[0])
        true_shape2 = _as_true_shape(true_shape2, "true_shape2", img2.shape[0])
        b = img1.shape[0]
        want = return_intermediates
        encoder = Encoder(cfg, name="encoder")
        def encode_pair(i1, i2, s1, s2):
            """Encode both views; one encoder batch when the tensors have the same shape."""
            if i1.shape != i2.shape:
                return encoder(i1, s1, want), encoder(i2, s2, want)
            n = i1.shape[0]
            concrete = not isinstance(s1, jax.core.Tracer) and not isinstance(s2, jax.core.Tracer)
            ts = np.concatenate([np.asarray(s1), np.asarray(s2)]) if concrete else jnp.concatenate([s1, s2])
            out, pos, it = encoder(jnp.concatenate([i1, i2]), ts, want)
            halves = [_split(t, n, ax) for t, ax in
                      ((out, 0), (pos, 0), (it["patch_tokens"], 0), (it["enc_blocks"], 1))]
            return tuple((h[0][k], h[1][k], {"patch_tokens": h[2][k], "enc_blocks": h[3][k]})
                         for k in (0, 1) for h in [halves])

        if symmetrized:
            if b % 2:
                raise ValueError(f"symmetrized=True needs an even batch ([A, B, C, D] / [B, A, D, C]), got B={b}")
            (o1, q1, it1), (o2, q2, it2) = encode_pair(img1[::2], img2[::2], true_shape1[::2], true_shape2[::2])
            feat1, feat2 = _interleave(o1, o2), _interleave(o2, o1)
            pos1, pos2 = _interleave(q1, q2), _interleave(q2, q1)
            it1, it2 = ({"patch_tokens": _interleave(x["patch_tokens"], y["patch_tokens"]),
                         "enc_blocks": _interleave(x["enc_blocks"], y["enc_blocks"], axis=1)}
                        for x, y in ((it1, it2), (it2, it1)))
        else:
            (feat1, pos1, it1), (feat2, pos2, it2) = encode_pair(img1, img2, true_shape1, true_shape2)

        pred1, pred2, inter = _decode_heads(self, cfg, feat1, feat2, pos1, pos2, true_shape1, true_shape2,
                                            img1.shape[1:3], img2.shape[1:3], want)
        if not want:
            return pred1, pred2
        for v, pos, it, out in ((1, pos1, it1, feat1), (2, pos2, it2, feat2)):
            inter[f"view{v}/patch_tokens"] = it["patch_tokens"]
            inter[f"view{v}/patch_pos"] = pos
            for k in range(cfg.enc_depth):
                inter[f"view{v}/enc_block_{k:02d}"] = it["enc_blocks"][k]
            inter[f"view{v}/enc_out"] = out
        return pred1, pred2, inter
