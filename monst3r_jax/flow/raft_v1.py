"""RAFT v1 (basic and small) in Flax linen, inference only (facts: ../shared/fixtures/flow/README.md §2.3-2.8).

``RAFTv1(config)``: ``model.apply(variables, image1, image2, iters=20)`` with images (B, H, W, 3) float RGB in
[0, 255], any H, W -> flow (B, H, W, 2) float32, channel 0 = dx. The official class needs H, W multiples of 8;
here the pair is replicate-padded outside the network exactly as RAFT's demo does (InputPadder 'sintel') and
the flow cropped back, so a multiple-of-8 input runs the official computation unchanged.
``return_intermediates=True`` returns a dict (NHWC versions of the fixture keys; ``flow_up``/``flow_low`` on
the padded size).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from monst3r_jax.flow.corr import coords_grid, corr_pyramid_pooled, lookup
from monst3r_jax.flow.flow_config import RaftV1Config
from monst3r_jax.flow.layers import BottleneckBlock, ResidualBlock, compute_dtype, conv, map_batch, norm_layer
from monst3r_jax.flow.upsample import bilinear_upsample8, check_pair, convex_upsample, pad_sintel, sintel_pad, unpad

__all__ = ["RAFTv1", "BasicEncoder", "SmallEncoder"]


class BasicEncoder(nn.Module):
    """7x7/2 conv (64) + norm + ReLU, 2 residual blocks per stage (64, 96, 128; strides 1, 2, 2), 1x1 conv2."""

    output_dim: int
    norm: str
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        dt = self.dtype
        x = nn.relu(norm_layer(self.norm, "norm1", dt)(conv(64, 7, 2, 3, name="conv1", dtype=dt)(x)))
        for s, (dim, stride) in enumerate(((64, 1), (96, 2), (128, 2))):
            x = ResidualBlock(dim, stride, self.norm, "norm", shortcut=stride != 1, dtype=dt, name=f"layer{s + 1}_0")(x)
            x = ResidualBlock(dim, 1, self.norm, "norm", dtype=dt, name=f"layer{s + 1}_1")(x)
        return conv(self.output_dim, 1, pad=0, name="conv2", dtype=dt)(x)


class SmallEncoder(nn.Module):
    """7x7/2 conv (32) + norm + ReLU, 2 bottleneck blocks per stage (32, 64, 96; strides 1, 2, 2), 1x1 conv2."""

    output_dim: int
    norm: str
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        dt = self.dtype
        x = nn.relu(norm_layer(self.norm, "norm1", dt)(conv(32, 7, 2, 3, name="conv1", dtype=dt)(x)))
        for s, (dim, stride) in enumerate(((32, 1), (64, 2), (96, 2))):
            x = BottleneckBlock(dim, stride, self.norm, dtype=dt, name=f"layer{s + 1}_0")(x)
            x = BottleneckBlock(dim, 1, self.norm, dtype=dt, name=f"layer{s + 1}_1")(x)
        return conv(self.output_dim, 1, pad=0, name="conv2", dtype=dt)(x)


class MotionEncoder(nn.Module):
    """Basic: corr -> 1x1 256 -> 3x3 192, flow -> 7x7 128 -> 3x3 64, -> 3x3 126 ++ flow (128).
    Small: corr -> 1x1 96, flow -> 7x7 64 -> 3x3 32, -> 3x3 80 ++ flow (82)."""

    small: bool
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, flow, corr):
        dt = self.dtype
        cor = nn.relu(conv(96 if self.small else 256, 1, pad=0, name="convc1", dtype=dt)(corr))
        if not self.small:
            cor = nn.relu(conv(192, 3, name="convc2", dtype=dt)(cor))
        flo = nn.relu(conv(64 if self.small else 128, 7, name="convf1", dtype=dt)(flow))
        flo = nn.relu(conv(32 if self.small else 64, 3, name="convf2", dtype=dt)(flo))
        out = nn.relu(conv(80 if self.small else 126, 3, name="conv", dtype=dt)(jnp.concatenate([cor, flo], -1)))
        return jnp.concatenate([out, flow.astype(out.dtype)], -1)


def _gru_pass(mdl_convs, h, x):
    z_conv, r_conv, q_conv = mdl_convs
    hx = jnp.concatenate([h, x], -1)
    z = nn.sigmoid(z_conv(hx))
    r = nn.sigmoid(r_conv(hx))
    q = nn.tanh(q_conv(jnp.concatenate([r * h, x], -1)))
    return (1 - z) * h + z * q


class GRU(nn.Module):
    """Basic: SepConvGRU (1x5 pass, then 5x1 pass). Small: ConvGRU 3x3."""

    hidden: int
    small: bool
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, h, x):
        hd, dt = self.hidden, self.dtype
        if self.small:
            return _gru_pass([conv(hd, 3, name=f"conv{g}", dtype=dt) for g in "zrq"], h, x)
        h = _gru_pass([conv(hd, (1, 5), pad=(0, 2), name=f"conv{g}1", dtype=dt) for g in "zrq"], h, x)
        return _gru_pass([conv(hd, (5, 1), pad=(2, 0), name=f"conv{g}2", dtype=dt) for g in "zrq"], h, x)


class FlowHead(nn.Module):
    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        y = nn.relu(conv(self.hidden, 3, name="conv1", dtype=self.dtype)(x))
        return conv(2, 3, name="conv2", dtype=self.dtype)(y).astype(jnp.float32)


class UpdateBlock(nn.Module):
    config: RaftV1Config
    dtype: Any = jnp.float32

    def setup(self):
        c, dt = self.config, self.dtype
        self.encoder = MotionEncoder(c.small, dt)
        self.gru = GRU(c.hidden_dim, c.small, dt)
        self.flow_head = FlowHead(128 if c.small else 256, dt)
        if not c.small:
            self.mask_0 = conv(256, 3, dtype=dt)
            self.mask_2 = conv(576, 1, pad=0, dtype=dt)

    def __call__(self, net, inp, corr, flow):
        """-> (net, delta_flow (..., 2) float32)."""
        motion = self.encoder(flow, corr)
        net = self.gru(net, jnp.concatenate([inp, motion], -1))
        return net, self.flow_head(net)

    def mask(self, net):
        return 0.25 * self.mask_2(nn.relu(self.mask_0(net))).astype(jnp.float32)


class RAFTv1(nn.Module):
    """RAFT v1; see the module docstring for the call."""

    config: RaftV1Config

    def setup(self):
        c = self.config
        dt = compute_dtype(c.dtype)
        enc = SmallEncoder if c.small else BasicEncoder
        self.fnet = enc(c.fnet_dim, "instance", dt)
        self.cnet = enc(c.hidden_dim + c.context_dim, "none" if c.small else "batch", dt)
        self.update_block = UpdateBlock(c, dt)

    def __call__(self, image1, image2, iters: int | None = None, return_intermediates: bool = False):
        c = self.config
        iters = c.iters if iters is None else iters
        check_pair(image1, image2, iters, 1)
        iters = int(iters)
        B, H, W, _ = image1.shape
        pad = sintel_pad(H, W)
        p1 = pad_sintel(jnp.asarray(image1, jnp.float32), pad)
        p2 = pad_sintel(jnp.asarray(image2, jnp.float32), pad)
        x1, x2 = 2.0 * (p1 / 255.0) - 1.0, 2.0 * (p2 / 255.0) - 1.0
        # image by image (`layers.map_batch`): batched, XLA overlaps the images' 1/2-resolution activations
        fmaps = map_batch(lambda mdl, x: mdl.fnet(x), self, jnp.concatenate([x1, x2], 0)).astype(jnp.float32)
        fmap1, fmap2 = fmaps[:B], fmaps[B:]
        pyramid = corr_pyramid_pooled(fmap1, fmap2, c.corr_levels)
        cnet_out = map_batch(lambda mdl, x: mdl.cnet(x), self, x1)
        net, inp = cnet_out[..., :c.hidden_dim], cnet_out[..., c.hidden_dim:]
        net, inp = jnp.tanh(net), nn.relu(inp)
        h, w = fmap1.shape[1:3]
        grid = coords_grid(h, w)
        coords1 = jnp.broadcast_to(grid, (B, h, w, 2))

        def body(mdl, carry, pyr, ctx):
            net, coords1 = carry
            corr = lookup(pyr, coords1, c.corr_radius)
            net, delta = mdl.update_block(net, ctx, corr, coords1 - grid)
            coords1 = coords1 + delta
            ys = {"flow8": coords1 - grid, "net": net, "corr": corr, "delta": delta} if return_intermediates else None
            return (net, coords1), ys

        scan = nn.scan(body, variable_broadcast=["params", "batch_stats"], split_rngs={"params": False},
                       in_axes=(nn.broadcast, nn.broadcast), length=iters)
        (net, coords1), ys = scan(self, (net, coords1), pyramid, inp)
        flow_low = coords1 - grid
        if c.small:
            mask = None
            flow_up = bilinear_upsample8(flow_low)
        else:
            mask = self.update_block.mask(net)
            flow_up = convex_upsample(flow_low, mask)
        flow = unpad(flow_up, pad)
        if not return_intermediates:
            return flow
        out = {"flow_final": flow, "flow_up": flow_up, "flow_low": flow_low, "pad_image1": p1, "pad_image2": p2,
               "fmap1": fmap1, "fmap2": fmap2, "cnet_out": cnet_out, "net_last": net,
               "flow8_all": jnp.concatenate([jnp.zeros_like(flow_low)[None], ys["flow8"]], 0),
               "corr_lookup_it1": ys["corr"][0], "net_it1": ys["net"][0], "delta_flow_it1": ys["delta"][0]}
        out.update({f"corr_pyr_{k}": p for k, p in enumerate(pyramid)})
        if mask is not None:
            out["up_mask_last"] = mask
        return out
