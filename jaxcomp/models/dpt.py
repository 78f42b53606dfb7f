"""The Depth Anything V2 DPT head, in flax.

Reads the encoder's intermediate block outputs from the ViT's ``aux`` and turns them into a
depth map at 14x the patch grid. Wiring (official ``depth_anything_v2/dpt.py``):

* reassemble: tokens without the class token -> (gh, gw, D) map -> 1x1 conv to
  ``out_channels[i]`` -> ConvTranspose k4 s4 / ConvTranspose k2 s2 / identity / Conv3x3 s2;
* ``layer{i}_rn``: 3x3 convs (no bias) to ``features``;
* fusion: ``refinenet4`` (deepest) .. ``refinenet1``; each adds ResidualConvUnit(skip) to the
  running path, applies a second ResidualConvUnit, upsamples bilinearly with
  align_corners=True (to the next skip's size, or x2 for the last) and projects with a 1x1 conv;
* output: Conv3x3 features -> features/2, bilinear (align_corners) to 14 * (gh, gw),
  Conv3x3 -> head_hidden, ReLU, Conv1x1 -> 1, then sigmoid x max_depth (metric) or ReLU
  (relative inverse depth).

Parameter names follow the official modules: ``projects_<i>``, ``resize_<0|1|3>``,
``layer<k>_rn``, ``refinenet<k>/{res1, res2}/{conv1, conv2}``, ``refinenet<k>/out_conv``,
``output_conv1``, ``output_conv2_0``, ``output_conv2_2``.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxcomp.models.vit import linear_taps, resample_axis


@dataclasses.dataclass(frozen=True)
class DPTConfig:
    """Static hyper-parameters of the head.

    Attributes:
        features: fusion width (64 for ViT-S, 128 B, 256 L).
        out_channels: reassemble widths per level.
        head_hidden: width of the last hidden conv (32 in the official code).
        head: "metric" (sigmoid x max_depth, metres) or "relative" (ReLU, relative inverse
            depth: larger is nearer, unknown scale; never metric).
        max_depth: metric range in metres.
        patch_size: encoder patch size (the output is patch_size x the patch grid).
        dtype: compute dtype name.
    """

    features: int = 64
    out_channels: tuple[int, ...] = (48, 96, 192, 384)
    head_hidden: int = 32
    head: str = "metric"
    max_depth: float = 20.0
    patch_size: int = 14
    dtype: str = "float32"


def resize_bilinear_align_corners(x: jax.Array, size: tuple[int, int]) -> jax.Array:
    """torch ``interpolate(mode="bilinear", align_corners=True)`` on NHWC.

    Args:
        x: float (B, H, W, C).
        size: (out_h, out_w).

    Returns:
        float (B, out_h, out_w, C).
    """
    h, w = x.shape[1], x.shape[2]
    if (h, w) == tuple(size):
        return x
    x = resample_axis(x, 1, *linear_taps(h, size[0], align_corners=True))
    return resample_axis(x, 2, *linear_taps(w, size[1], align_corners=True))


class ConvTransposeStride(nn.Module):
    """ConvTranspose with kernel == stride and no padding (non-overlapping k x k blocks).

    out[i*k + a, j*k + b, o] = sum_c x[i, j, c] kernel[a, b, c, o] + bias[o], exactly torch's
    ConvTranspose2d(k, stride=k, padding=0); written as one einsum (no scatter).
    """

    features: int
    k: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        k = self.k
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (k, k, c, self.features)
        ).astype(self.dtype)
        bias = self.param("bias", nn.initializers.zeros, (self.features,)).astype(self.dtype)
        y = jnp.einsum("bhwc,pqco->bhpwqo", x, kernel)
        return y.reshape(b, h * k, w * k, self.features) + bias


def _conv(features, k, name, dtype, stride=1, use_bias=True):
    pad = (k - 1) // 2
    return nn.Conv(
        features,
        (k, k),
        strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        use_bias=use_bias,
        dtype=dtype,
        name=name,
    )


class ResidualConvUnit(nn.Module):
    """Pre-activation residual unit: x + conv2(relu(conv1(relu(x))))."""

    features: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = _conv(self.features, 3, "conv1", self.dtype)(nn.relu(x))
        h = _conv(self.features, 3, "conv2", self.dtype)(nn.relu(h))
        return x + h


class FusionBlock(nn.Module):
    """Official FeatureFusionBlock (no BN, align_corners=True)."""

    features: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x, skip=None, size=None):
        if skip is not None:
            x = x + ResidualConvUnit(self.features, self.dtype, name="res1")(skip)
        x = ResidualConvUnit(self.features, self.dtype, name="res2")(x)
        if size is None:
            size = (2 * x.shape[1], 2 * x.shape[2])
        x = resize_bilinear_align_corners(x, size)
        return _conv(self.features, 1, "out_conv", self.dtype)(x)


class DPTHead(nn.Module):
    """DPT head. Call with (intermediates, grid) -> depth float32 (B, 14*gh, 14*gw)."""

    config: DPTConfig

    @nn.compact
    def __call__(self, intermediates, grid: tuple[int, int]) -> jax.Array:
        c = self.config
        dt = jnp.dtype(c.dtype)
        gh, gw = grid
        levels = []
        for i, tokens in enumerate(intermediates):
            b, _, d = tokens.shape
            x = tokens[:, 1:].reshape(b, gh, gw, d)  # drop the class token
            oc = c.out_channels[i]
            x = _conv(oc, 1, f"projects_{i}", dt)(x)
            if i == 0:
                x = ConvTransposeStride(oc, 4, c.dtype, name="resize_0")(x)
            elif i == 1:
                x = ConvTransposeStride(oc, 2, c.dtype, name="resize_1")(x)
            elif i == 3:
                x = _conv(oc, 3, "resize_3", dt, stride=2)(x)
            levels.append(x)
        rn = [
            _conv(c.features, 3, f"layer{i + 1}_rn", dt, use_bias=False)(x)
            for i, x in enumerate(levels)
        ]
        path = FusionBlock(c.features, c.dtype, name="refinenet4")(rn[3], size=rn[2].shape[1:3])
        path = FusionBlock(c.features, c.dtype, name="refinenet3")(
            path, rn[2], size=rn[1].shape[1:3]
        )
        path = FusionBlock(c.features, c.dtype, name="refinenet2")(
            path, rn[1], size=rn[0].shape[1:3]
        )
        path = FusionBlock(c.features, c.dtype, name="refinenet1")(path, rn[0])
        out = _conv(c.features // 2, 3, "output_conv1", dt)(path)
        out = resize_bilinear_align_corners(out, (gh * c.patch_size, gw * c.patch_size))
        out = nn.relu(_conv(c.head_hidden, 3, "output_conv2_0", dt)(out))
        out = _conv(1, 1, "output_conv2_2", dt)(out)[..., 0].astype(jnp.float32)
        if c.head == "metric":
            return jax.nn.sigmoid(out) * c.max_depth
        if c.head == "relative":
            return nn.relu(out)
        raise ValueError(f"unknown DPT head {c.head!r} (expected 'metric' or 'relative')")
