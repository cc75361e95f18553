"""EfficientNet-B0 (efficientnet_pytorch 0.7.1 as NoMaD builds it) with GroupNorm instead of BatchNorm.

NHWC. Parameter names mirror the PyTorch module (`_conv_stem`, `_blocks_3._bn1`, ...), so the weight
import is a rename. Differences from torchvision's EfficientNet that matter for parity: TF-"SAME"
padding (the reference's static 224-px padding equals it at 96 px), GroupNorm(C // 16, eps 1e-5), the
squeeze width from the block *input* channels, drop-connect 0.2 * i / 16.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from nomad_jax.models.layers import DepthwiseConv2D, MatmulConv2D, group_count, swish

# (repeats, kernel, stride, expand, in, out) of the seven B0 stages; SE ratio 0.25 everywhere.
B0_STAGES = (
    (1, 3, 1, 1, 32, 16),
    (2, 3, 2, 6, 16, 24),
    (2, 5, 2, 6, 24, 40),
    (3, 3, 2, 6, 40, 80),
    (3, 5, 1, 6, 80, 112),
    (4, 5, 2, 6, 112, 192),
    (1, 3, 1, 6, 192, 320),
)
STEM_CHANNELS = 32
HEAD_CHANNELS = 1280


@dataclasses.dataclass(frozen=True)
class BlockSpec:
    in_ch: int
    out_ch: int
    expand: int
    kernel: int
    stride: int
    drop_rate: float

    @property
    def expanded(self) -> int:
        return self.in_ch * self.expand

    @property
    def squeeze(self) -> int:
        return max(1, int(self.in_ch * 0.25))

    @property
    def skip(self) -> bool:
        return self.stride == 1 and self.in_ch == self.out_ch


def round_filters(filters: int, width: float, divisor: int = 8) -> int:
    """EfficientNet's channel rounding (efficientnet_pytorch.utils.round_filters)."""
    if width == 1.0:
        return filters
    filters *= width
    new = max(divisor, int(filters + divisor / 2) // divisor * divisor)
    if new < 0.9 * filters:
        new += divisor
    return int(new)


def block_specs(width: float = 1.0, depth: float = 1.0, drop_connect_rate: float = 0.2) -> list[BlockSpec]:
    """The flat list of MBConv blocks with their drop-connect rates (0.2 * i / num_blocks)."""
    raw = []
    for repeats, k, s, e, cin, cout in B0_STAGES:
        cin, cout = round_filters(cin, width), round_filters(cout, width)
        for r in range(int(math.ceil(depth * repeats))):
            raw.append((cout if r else cin, cout, e, k, s if r == 0 else 1))
    n = len(raw)
    return [BlockSpec(*b, drop_rate=drop_connect_rate * i / n) for i, b in enumerate(raw)]


def _gn(channels: int, name: str) -> nn.GroupNorm:
    return nn.GroupNorm(num_groups=group_count(channels), epsilon=1e-5, name=name)


def _conv1x1(features: int, name: str, impl: str, bias: bool = False) -> MatmulConv2D:
    return MatmulConv2D(features, 1, use_bias=bias, impl=impl, name=name)


class MBConvBlock(nn.Module):
    spec: BlockSpec
    depthwise_impl: str = "auto"
    conv_impl: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        """(N, H, W, in) -> (N, H/stride, W/stride, out)."""
        sp, inputs = self.spec, x
        if sp.expand != 1:
            x = swish(_gn(sp.expanded, "_bn0")(_conv1x1(sp.expanded, "_expand_conv", self.conv_impl)(x)))
        x = DepthwiseConv2D(sp.kernel, sp.stride, self.depthwise_impl, name="_depthwise_conv")(x)
        x = swish(_gn(sp.expanded, "_bn1")(x))
        s = jnp.mean(x, axis=(1, 2), keepdims=True)
        s = swish(_conv1x1(sp.squeeze, "_se_reduce", self.conv_impl, bias=True)(s))
        s = _conv1x1(sp.expanded, "_se_expand", self.conv_impl, bias=True)(s)
        x = x * jax.nn.sigmoid(s)
        x = _gn(sp.out_ch, "_bn2")(_conv1x1(sp.out_ch, "_project_conv", self.conv_impl)(x))
        if sp.skip:
            if train and sp.drop_rate > 0:
                keep = 1.0 - sp.drop_rate
                u = jax.random.uniform(self.make_rng("dropout"), (x.shape[0], 1, 1, 1), x.dtype)
                x = x / keep * jnp.floor(keep + u)
            x = x + inputs
        return x


def _chunk_size(chunk: int, frames: int, height: int, width: int, channels_scale: float) -> int:
    """`chunk` < 0 (auto): on CPU, chunks of what 16 full-width 96x96 frames hold (~14 MB per activation,
    the measured sweet spot), used only once a device's `frames` fill at least 2 such chunks: smaller
    batches (the demo at 64 px, the test models) stay in cache anyway and run faster unchunked. Only a
    CPU program gets < 0: `ModelConfig.for_platform` turns it off (0) for the accelerators."""
    if chunk >= 0:
        return chunk
    most = max(1, round(16 * 96 * 96 / (height * width * channels_scale)))
    return most if frames >= 2 * most else 0


class EfficientNet(nn.Module):
    """Feature extractor: (N, H, W, C_in) -> pooled (N, 1280 * width), post-swish then mean-pooled.

    The reference applies Dropout(0.2) after pooling (`include_top`); that is done here too (train only).
    With `chunk` > 0 and more frames than that, the trunk runs chunk by chunk in a `scan` whose body is
    rematerialised for the backward pass: the working set of one chunk stays in cache on a CPU, and
    the activations kept for the backward pass shrink to the chunks' inputs. With the batch split over
    `shards` devices, each chunk takes the same number of frames from every device's own rows, so the
    chunking is per shard: no device ever holds another's frames. Parameters are shared across chunks
    and named as without chunking; drop-connect draws differ per chunk.
    """

    width: float = 1.0
    depth: float = 1.0
    drop_connect_rate: float = 0.2
    dropout_rate: float = 0.2
    depthwise_impl: str = "auto"
    conv_impl: str = "auto"
    chunk: int = 0
    shards: int = 1

    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        n, rest = x.shape[0], x.shape[1:]
        shards = self.shards if n % self.shards == 0 else 1
        local = n // shards  # frames on each device
        most = _chunk_size(self.chunk, local, x.shape[1], x.shape[2], self.width)
        if most and local > most:
            chunks = -(-local // most)
            chunk = -(-local // chunks)  # equal chunks of at most `most` frames: padding < one frame per chunk
            pad = chunks * chunk - local
            xs = jnp.pad(x.reshape((shards, local) + rest), ((0, 0), (0, pad)) + ((0, 0),) * len(rest))
            xs = xs.reshape((shards, chunks, chunk) + rest).swapaxes(0, 1).reshape((chunks, shards * chunk) + rest)
            trunk = nn.scan(nn.remat(lambda m, c, xc: (c, m.trunk(xc, train)), prevent_cse=False),
                            variable_broadcast="params", split_rngs={"params": False, "dropout": True})
            ys = trunk(self, None, xs)[1]  # (chunks, shards * chunk, F)
            ys = ys.reshape(chunks, shards, chunk, -1).swapaxes(0, 1).reshape(shards, chunks * chunk, -1)
            x = ys[:, :local].reshape(n, -1)
        else:
            x = self.trunk(x, train)
        if train and self.dropout_rate > 0:  # nn.Dropout's rule, written out (no submodule outside `trunk`)
            keep = 1.0 - self.dropout_rate
            x = jnp.where(jax.random.bernoulli(self.make_rng("dropout"), keep, x.shape), x / keep, 0)
        return x

    @nn.compact
    def trunk(self, x: jax.Array, train: bool = False) -> jax.Array:
        """(N, H, W, C_in) -> (N, 1280 * width): everything but the final dropout."""
        stem = round_filters(STEM_CHANNELS, self.width)
        x = MatmulConv2D(stem, 3, strides=2, impl=self.conv_impl, name="_conv_stem")(x)
        x = swish(_gn(stem, "_bn0")(x))
        for i, spec in enumerate(block_specs(self.width, self.depth, self.drop_connect_rate)):
            x = MBConvBlock(spec, self.depthwise_impl, self.conv_impl, name=f"_blocks_{i}")(x, train)
        head = round_filters(HEAD_CHANNELS, self.width)
        x = swish(_gn(head, "_bn1")(_conv1x1(head, "_conv_head", self.conv_impl)(x)))
        return jnp.mean(x, axis=(1, 2))

