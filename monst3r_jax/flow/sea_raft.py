"""SEA-RAFT (MonST3R's ``RAFT2``) in Flax linen, inference only (facts: ../shared/fixtures/flow/README.md §2.2-2.8).

``SEARAFT(config)``: ``model.apply(variables, image1, image2, iters=20)`` with images (B, H, W, 3) float RGB in
[0, 255], any H, W (replicate-padded to a multiple of 8 inside, cropped back) -> flow (B, H, W, 2) float32,
channel 0 = dx. ``return_intermediates=True`` returns a dict (NHWC versions of the fixture keys).
``variables`` = {'params', 'batch_stats'} (BatchNorm running statistics, eval mode).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from monst3r_jax.flow.corr import coords_grid, corr_pyramid_halved, lookup
from monst3r_jax.flow.flow_config import SeaRaftConfig
from monst3r_jax.flow.layers import DepthwiseConv, ResidualBlock, compute_dtype, conv, map_batch
from monst3r_jax.flow.upsample import check_pair, convex_upsample, pad_sintel, sintel_pad, unpad

__all__ = ["SEARAFT", "ResNetFPN"]

_HI = jax.lax.Precision.HIGHEST


class ResNetFPN(nn.Module):
    """7x7/2 conv + BN + ReLU, three stages of residual blocks (strides 1, 2, 2), 1x1 ``final_conv``."""

    config: SeaRaftConfig
    output_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        c, dt = self.config, self.dtype
        x = conv(c.initial_dim, 7, 2, 3, name="conv1", dtype=dt)(x)
        x = nn.relu(nn.BatchNorm(use_running_average=True, epsilon=1e-5, dtype=dt, name="bn1")(x))
        cin = c.initial_dim
        for s, (dim, n, stride) in enumerate(zip(c.block_dims, c.block_counts, (1, 2, 2), strict=True)):
            for i in range(n):
                st = stride if i == 0 else 1
                x = ResidualBlock(dim, st, "batch", "bn", shortcut=(st != 1 or cin != dim), dtype=dt,
                                  name=f"layer{s + 1}_{i}")(x)
                cin = dim
        return conv(self.output_dim, 1, pad=0, name="final_conv", dtype=dt)(x)


class LayerNorm(nn.Module):
    """LayerNorm over channels, two-pass variance (as torch), affine ``scale``/``bias``."""

    eps: float = 1e-6
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (d,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (d,), jnp.float32)
        xf = x.astype(jnp.float32)
        # channel means as products with a 1/d column: XLA:CPU fuses the depthwise conv before it into a plain
        # reduction and runs that ~10x slower (ConvNeXt block at 4x36x64x384: 830 ms vs ~110 ms, load ~19)
        avg = jnp.full((d, 1), 1.0 / d, jnp.float32)
        mean = jnp.dot(xf, avg, precision=_HI)
        xc = xf - mean
        var = jnp.dot(xc * xc, avg, precision=_HI)
        return (xc * jax.lax.rsqrt(var + self.eps) * scale + bias).astype(self.dtype)


class ConvNextBlock(nn.Module):
    """dw 7x7 -> LayerNorm(1e-6) -> Linear(4*out) -> GELU(erf) -> Linear(D) -> * gamma -> + input -> 1x1 to out."""

    output_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        D, dt = x.shape[-1], self.dtype
        gamma = self.param("gamma", nn.initializers.constant(1e-6), (D,), jnp.float32)
        y = DepthwiseConv(7, dt, name="dwconv")(x)
        y = LayerNorm(1e-6, dt, name="norm")(y)
        y = nn.Dense(4 * self.output_dim, precision=_HI, dtype=dt, name="pwconv1")(y)
        y = jax.nn.gelu(y, approximate=False)
        y = nn.Dense(D, precision=_HI, dtype=dt, name="pwconv2")(y)
        y = x + gamma.astype(dt) * y
        return conv(self.output_dim, 1, pad=0, name="final", dtype=dt)(y)


class MotionEncoder(nn.Module):
    """corr -> 1x1 (2 dim) -> 3x3 (1.5 dim); flow -> 7x7 (dim) -> 3x3 (dim/2); both -> 3x3 (dim-2) ++ flow."""

    dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, flow, corr):
        d, dt = self.dim, self.dtype
        cor = nn.relu(conv(2 * d, 1, pad=0, name="convc1", dtype=dt)(corr))
        cor = nn.relu(conv(d + d // 2, 3, name="convc2", dtype=dt)(cor))
        flo = nn.relu(conv(d, 7, name="convf1", dtype=dt)(flow))
        flo = nn.relu(conv(d // 2, 3, name="convf2", dtype=dt)(flo))
        out = nn.relu(conv(d - 2, 3, name="conv", dtype=dt)(jnp.concatenate([cor, flo], -1)))
        return jnp.concatenate([out, flow.astype(out.dtype)], -1)


class UpdateBlock(nn.Module):
    """BasicUpdateBlock2: motion features, then ``num_blocks`` ConvNeXt blocks on [net, context, motion]."""

    config: SeaRaftConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, net, context, corr, flow):
        c = self.config
        motion = MotionEncoder(c.dim, self.dtype, name="encoder")(flow, corr)
        inp = jnp.concatenate([context, motion], -1)
        for i in range(c.num_blocks):
            net = ConvNextBlock(c.dim, self.dtype, name=f"refine_{i}")(jnp.concatenate([net, inp], -1))
        return net


class SEARAFT(nn.Module):
    """SEA-RAFT; see the module docstring for the call."""

    config: SeaRaftConfig

    def setup(self):
        c = self.config
        dt = compute_dtype(c.dtype)
        self.cnet = ResNetFPN(c, 2 * c.dim, dt)
        self.fnet = ResNetFPN(c, 2 * c.dim, dt)
        self.init_conv = conv(2 * c.dim, 3, dtype=dt)
        self.flow_head_0 = conv(2 * c.dim, 3, dtype=dt)
        self.flow_head_2 = conv(6, 3, dtype=dt)
        self.upsample_weight_0 = conv(2 * c.dim, 3, dtype=dt)
        self.upsample_weight_2 = conv(576, 1, pad=0, dtype=dt)
        self.update_block = UpdateBlock(c, dt)

    def flow_head(self, net):
        return self.flow_head_2(nn.relu(self.flow_head_0(net))).astype(jnp.float32)

    def upsample_mask(self, net):
        return 0.25 * self.upsample_weight_2(nn.relu(self.upsample_weight_0(net))).astype(jnp.float32)

    def encode(self, x1, x2):
        """Normalised padded images (B, H, W, 3) -> cnet output, net, context (B, h, w, .) and fmap1, fmap2.

        Both encoders run image by image (`layers.map_batch`): batched, XLA keeps the 1/2-resolution
        activations of every image alive at once (peak temporaries at 288x512, one pair: 128 MiB -> 77 MiB;
        ``jax.jit(...).lower(...).compile().memory_analysis()``)."""
        B = x1.shape[0]
        fmaps = map_batch(lambda mdl, x: mdl.fnet(x), self, jnp.concatenate([x1, x2], 0))
        cnet_out = map_batch(lambda mdl, a, b: mdl.cnet(jnp.concatenate([a, b], -1)), self, x1, x2)
        fmap1, fmap2 = fmaps[:B], fmaps[B:]
        net, context = jnp.split(self.init_conv(cnet_out), 2, axis=-1)
        return {"cnet_out": cnet_out, "net_init": net, "context": context, "fmap1": fmap1, "fmap2": fmap2}

    def __call__(self, image1, image2, iters: int | None = None, return_intermediates: bool = False):
        c = self.config
        iters = c.iters if iters is None else iters
        B, H, W = check_pair(image1, image2, iters, 0)
        iters = int(iters)
        pad = sintel_pad(H, W)
        x1 = pad_sintel(2.0 * (jnp.asarray(image1, jnp.float32) / 255.0) - 1.0, pad)
        x2 = pad_sintel(2.0 * (jnp.asarray(image2, jnp.float32) / 255.0) - 1.0, pad)
        enc = self.encode(x1, x2)
        upd0 = self.flow_head(enc["net_init"])
        pyramid = corr_pyramid_halved(enc["fmap1"], enc["fmap2"], c.corr_levels)
        grid = coords_grid(*upd0.shape[1:3])

        def body(mdl, carry, pyr, ctx):
            net, flow8, _ = carry
            coords = grid + flow8
            corr = lookup(pyr, coords, c.radius)
            net = mdl.update_block(net, ctx, corr, flow8)
            upd = mdl.flow_head(net)
            flow8 = flow8 + upd[..., :2]
            ys = None
            if return_intermediates:
                ys = {"flow8": flow8, "info8": upd[..., 2:], "net": net, "coords": coords, "corr": corr,
                      "flow_up": unpad(convex_upsample(flow8, mdl.upsample_mask(net)), pad)}
            return (net, flow8, upd[..., 2:]), ys

        scan = nn.scan(body, variable_broadcast=["params", "batch_stats"], split_rngs={"params": False},
                       in_axes=(nn.broadcast, nn.broadcast), length=iters)
        (net, flow8, info8), ys = scan(self, (enc["net_init"], upd0[..., :2], upd0[..., 2:]), pyramid,
                                       enc["context"])
        # only the last prediction is returned, so the upsampling weights are computed once, after the loop
        mask = self.upsample_mask(net)
        flow_up = convex_upsample(flow8, mask)
        flow = unpad(flow_up, pad)
        if not return_intermediates:
            return flow
        out = {**enc, "flow_final": flow, "pad_image1": x1, "pad_image2": x2, "net_last": net, "up_mask_last": mask,
               "flow_up_padded_last": flow_up, "info_final": unpad(convex_upsample(info8, mask, scale=1.0), pad),
               **{f"corr_pyr_{k}": p for k, p in enumerate(pyramid)}}
        step0 = {"flow8": upd0[..., :2], "info8": upd0[..., 2:],
                 "flow_up": unpad(convex_upsample(upd0[..., :2], self.upsample_mask(enc["net_init"])), pad)}
        for k, name in (("flow8", "flow8_all"), ("info8", "info8_all"), ("flow_up", "flow_up_all")):
            out[name] = jnp.concatenate([step0[k][None]] + ([ys[k]] if iters else []), 0)
        if iters:
            out.update({"coords2_it1": ys["coords"][0], "corr_lookup_it1": ys["corr"][0], "net_it1": ys["net"][0],
                        "corr_lookup_last": ys["corr"][-1]})
        return out
