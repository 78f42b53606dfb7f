"""The learned hole filler: a two-stream ResNet U-Net, in flax.

The network sees the delayed frame I_t and the raw render of the graph (holes unfilled) and
predicts a full RGB image; the graph keeps the render where it is covered and takes the
prediction in the holes (:func:`composite`). The ``resnet18`` configuration is the reference
inpainter (DeCompTeleop ``TravNetUp3NNRGB``) with one change, the hole mask as an input:

* **one encoder for both streams**: torchvision's ResNet-18 trunk (conv1 7x7/2, BN, ReLU,
  max-pool 3x3/2, layer1..layer4 of BasicBlocks), run once on the frame and the render stacked
  along the batch axis (so under ``train=True`` BatchNorm normalises over both streams);
* **the mask channel**: the render stream carries its hole mask (1 in holes) as a 4th input
  channel, and optionally (``depth_input``) the render's expected depth as a 5th, as
  ``1 / (1 + depth[m])`` (0 in holes). The stem stays shared: its kernel is the 3-channel
  ``encoder/conv1`` extended by a separate ``mask_stem`` kernel over the extra channels, and
  the frame stream's extra channels are 0, so the frame sees exactly the 3-channel conv1.
  ``mask_stem`` always starts at zero (also on top of torchvision weights, where the
  network then starts as the reference's 3-channel one) and lives outside ``encoder``, so
  that it trains when the encoder is frozen;
* **bottleneck**: both streams' last-layer outputs concatenated, then 3x3 conv + ReLU per
  ``bottleneck`` width (1024 -> 512 -> 256 for ResNet-18);
* **decoder**: one stage per encoder level, deepest first (layer4 .. layer1, then the stem's
  ReLU output at 1/2 size): nearest upsampling x2 of the running path to the level's size,
  concatenated with both streams' skips of that level, then (3x3 conv, BN, ReLU) twice; a 1x1
  conv to RGB, tanh, and a last nearest x2 to the image size (the 1x1 conv and tanh commute
  with it, so they run at 1/2 size).

Inside the graph, RGB inputs (float [0, 1], RGB order) are ImageNet-normalised, the render's
hole pixels are set to the ImageNet mean (0 after normalisation, whatever colour the renderer
gave its holes), and images whose sides are not multiples of ``config.multiple`` (32 for
ResNet-18: 180, 360, 468, 720) are reflect-padded at the bottom and right and the output
cropped back. The output is (tanh + 1) / 2, an RGB image in [0, 1].

Variables are flax's two collections, ``{"params": ..., "batch_stats": ...}``::

    params:      encoder/{conv1, bn1, layer<i>_<j>/{conv1, bn1, conv2, bn2,
                          [downsample_conv, downsample_bn]}},
                 mask_stem (k, k, E, stem_width),
                 bottleneck/conv<k>, decoder/stage<k>_{conv1, bn1, conv2, bn2}, head
    batch_stats: the BatchNorm running statistics ({mean, var}) of the same modules

``params["encoder"]`` follows torchvision's ``resnet18`` names (``layer2.0.downsample.0`` is
``layer2_0/downsample_conv``), see :mod:`jaxcomp.models.convert_resnet`.

Parameter counts (:func:`count_params`: params and running statistics, mask channel only):
``resnet18`` 22,133,859, of which the encoder 11,186,112 (torchvision's ResNet-18 without
``fc``, 11,176,512 parameters, and its 9,600 running statistics); ``small`` 362,075; ``tiny``
7,015 (for tests). Measured on this project's 2-core CPU (jit, one frame and one render,
float32): ``small`` 10-14 ms at 320x180, ``resnet18`` 135 ms at 320x180 and 0.52 s at
640x360.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp.checkpoint import CONFIG_NAME, load_checkpoint, load_tree, reason
from jaxcomp.errors import CheckpointError
from jaxcomp.fill import push_pull
from jaxcomp.models.depth import IMAGENET_MEAN, IMAGENET_STD

# Named configurations (fields of InpaintConfig).
VARIANTS: dict[str, dict[str, Any]] = {
    # The reference's ResNet-18 encoder and decoder widths (about 22M parameters, 11M of them
    # in the encoder, as the reference's 21M / 10M trainable).
    "resnet18": dict(stem_width=64, widths=(64, 128, 256, 512), blocks=(2, 2, 2, 2),
                     bottleneck=(512, 256), decoder=(256, 128, 64, 64, 32)),
    # ResNet-18's structure at 1/4 width with three layers of one block (stride 16), a 3x3
    # stem and an 8-wide last decoder stage (the two costliest convs at full and half size):
    # real time on a CPU at 320x180.
    "small": dict(stem_width=16, stem_kernel=3, widths=(16, 32, 64), blocks=(1, 1, 1),
                  bottleneck=(64,), decoder=(64, 32, 16, 8)),
    # For tests: compiles in seconds.
    "tiny": dict(stem_width=4, widths=(4, 8), blocks=(1, 1), bottleneck=(8,),
                 decoder=(8, 4, 4)),
}  # fmt: skip

DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class InpaintConfig:
    """Static hyper-parameters of the inpainter (hashable, JSON-able; a jit static argument).

    Attributes:
        stem_width: output channels of the stride-2 stem conv.
        stem_kernel: its kernel side (odd; 7 in ResNets, padded by ``stem_kernel // 2``).
        widths: channels of the encoder's layers (layer1 keeps the stem's resolution after
            the max-pool; each later layer halves it).
        blocks: BasicBlocks per layer (same length as ``widths``).
        bottleneck: widths of the 3x3 conv + ReLU layers on the concatenated deepest features.
        decoder: widths of the decoder stages, deepest first; one per encoder level
            (``len(widths) + 1``: every layer, then the stem).
        depth_input: the render stream also takes its expected depth (a 5th channel).
        refine: the network refines push-pull's fill instead of filling from nothing
            (issue 23): the render stream's holes carry push-pull's fill (not the ImageNet
            mean), and the head predicts, beside an image x, a per-pixel confidence
            a = sigmoid(logit) in (0, 1); the output is pp + a (x - pp), so that where the
            network is unsure it falls back to the classical fill.
        dtype: compute dtype, "float32" or "bfloat16" (parameters and statistics stay float32).
    """

    stem_width: int = 64
    stem_kernel: int = 7
    widths: tuple[int, ...] = (64, 128, 256, 512)
    blocks: tuple[int, ...] = (2, 2, 2, 2)
    bottleneck: tuple[int, ...] = (512, 256)
    decoder: tuple[int, ...] = (256, 128, 64, 64, 32)
    depth_input: bool = False
    refine: bool = False
    dtype: str = "float32"

    def __post_init__(self):
        for name in ("widths", "blocks", "bottleneck", "decoder"):
            v = getattr(self, name)
            if isinstance(v, list):
                object.__setattr__(self, name, tuple(v))
        ints = [self.stem_width, self.stem_kernel, *self.widths, *self.blocks,
                *self.bottleneck, *self.decoder]
        if any(isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1
               for v in ints):  # fmt: skip
            raise ValueError(f"InpaintConfig widths and block counts must be integers >= 1, "
                             f"got {self}")
        if self.stem_kernel % 2 == 0:
            raise ValueError(f"InpaintConfig.stem_kernel must be odd, got {self.stem_kernel}")
        if not self.widths or len(self.blocks) != len(self.widths):
            raise ValueError(f"InpaintConfig needs one block count per layer: widths "
                             f"{self.widths}, blocks {self.blocks}")
        if len(self.decoder) != len(self.widths) + 1:
            raise ValueError(f"InpaintConfig.decoder needs {len(self.widths) + 1} stages (one "
                             f"per layer and the stem), got {len(self.decoder)}")
        if not self.bottleneck:
            raise ValueError("InpaintConfig.bottleneck needs at least one width")
        for name in ("depth_input", "refine"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"InpaintConfig.{name} must be true or false, got "
                                 f"{getattr(self, name)!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"InpaintConfig.dtype must be one of {', '.join(DTYPES)}, got "
                             f"{self.dtype!r}")

    @property
    def multiple(self) -> int:
        """The factor both image sides must divide by: the stem, the max-pool and every layer
        after the first halve the resolution."""
        return 2 ** (len(self.widths) + 1)

    @property
    def extra_channels(self) -> int:
        """Channels the render stream has beyond RGB: the hole mask (and the depth)."""
        return 1 + int(self.depth_input)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> InpaintConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown InpaintConfig fields: {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def replace(self, **kw) -> InpaintConfig:
        return dataclasses.replace(self, **kw)


def variant_config(name: str, **overrides) -> InpaintConfig:
    """A named configuration ("resnet18", "small", "tiny"), with field overrides."""
    if name not in VARIANTS:
        raise ValueError(f"unknown inpaint config {name!r}; one of {', '.join(VARIANTS)}")
    return InpaintConfig(**{**VARIANTS[name], **overrides})


# --------------------------------------------------------------------------------------------
# Modules.

ModuleDef = Any


class StemConv(nn.Module):
    """The k x k / 2 stem conv (torch padding k // 2, no bias), optionally over extra input
    channels.

    ``kernel`` (k, k, 3, W) is the RGB part (torchvision's ``conv1``, k = 7); an
    ``extra_kernel`` (k, k, E, W) given by the caller covers input channels 3..3+E.
    """

    features: int
    kernel_size: int = 7
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, extra_kernel: jax.Array | None = None) -> jax.Array:
        k = self.kernel_size
        kernel = self.param("kernel", nn.initializers.he_normal(), (k, k, 3, self.features))
        if extra_kernel is not None:
            kernel = jnp.concatenate([kernel, extra_kernel], axis=2)
        return jax.lax.conv_general_dilated(
            x.astype(self.dtype), kernel.astype(self.dtype), (2, 2), ((k // 2, k // 2),) * 2,
            dimension_numbers=("NHWC", "HWIO", "NHWC"))


class BasicBlock(nn.Module):
    """torchvision's BasicBlock: relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x))."""

    features: int
    strides: int
    conv: ModuleDef
    norm: ModuleDef

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        s = (self.strides, self.strides)
        y = self.conv(self.features, (3, 3), s, padding=((1, 1), (1, 1)), name="conv1")(x)
        y = nn.relu(self.norm(name="bn1")(y))
        y = self.conv(self.features, (3, 3), padding=((1, 1), (1, 1)), name="conv2")(y)
        y = self.norm(name="bn2")(y)
        if x.shape != y.shape:
            x = self.conv(self.features, (1, 1), s, padding="VALID", name="downsample_conv")(x)
            x = self.norm(name="downsample_bn")(x)
        return nn.relu(x + y)


class ResNetEncoder(nn.Module):
    """The ResNet trunk. Returns ``(output, aux)``: output the last layer's (B, H/m, W/m, C),
    ``aux["features"]`` the stem's ReLU output (1/2 size) and every layer's output."""

    config: InpaintConfig
    train: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, extra_kernel: jax.Array | None = None):
        c = self.config
        dt = jnp.dtype(c.dtype)
        conv = functools.partial(nn.Conv, use_bias=False, dtype=dt)
        # torch BatchNorm2d(momentum=0.1, eps=1e-5): flax's momentum is the kept fraction.
        norm = functools.partial(nn.BatchNorm, use_running_average=not self.train,
                                 momentum=0.9, epsilon=1e-5, dtype=dt)
        y = StemConv(c.stem_width, c.stem_kernel, dt, name="conv1")(x, extra_kernel)
        y = nn.relu(norm(name="bn1")(y))
        feats = [y]
        y = nn.max_pool(y, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        for i, (width, n) in enumerate(zip(c.widths, c.blocks, strict=True)):
            for j in range(n):
                stride = 2 if (i > 0 and j == 0) else 1
                y = BasicBlock(width, stride, conv, norm, name=f"layer{i + 1}_{j}")(y)
            feats.append(y)
        return y, {"features": tuple(feats)}


def _with_zero_extra(frame: jax.Array, e: int) -> jax.Array:
    """The frame stream's input: RGB and ``e`` zero channels, so that it passes the render
    stream's stem exactly as the 3-channel conv1 (the mask kernel sees zeros)."""
    return jnp.concatenate([frame, jnp.zeros((*frame.shape[:3], e), frame.dtype)], -1)


def _upsample2(x: jax.Array) -> jax.Array:
    """Nearest-neighbour x2 upsampling of (B, H, W, C)."""
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


class Bottleneck(nn.Module):
    """Both streams' deepest features concatenated, then 3x3 conv + ReLU per width."""

    config: InpaintConfig

    @nn.compact
    def __call__(self, deep_frame: jax.Array, deep_render: jax.Array) -> jax.Array:
        dt = jnp.dtype(self.config.dtype)
        y = jnp.concatenate([deep_frame, deep_render], axis=-1)
        for k, width in enumerate(self.config.bottleneck):
            y = nn.relu(nn.Conv(width, (3, 3), padding="SAME", dtype=dt, name=f"conv{k}")(y))
        return y


class Decoder(nn.Module):
    """One stage per encoder level, deepest first: upsample the path to the level's size
    (nearest), concatenate both streams' skips, (3x3 conv, BN, ReLU) twice. The output is at
    the stem's (1/2) size."""

    config: InpaintConfig
    train: bool = False

    @nn.compact
    def __call__(self, y: jax.Array, levels) -> jax.Array:
        c = self.config
        dt = jnp.dtype(c.dtype)
        conv = functools.partial(nn.Conv, kernel_size=(3, 3), padding="SAME", use_bias=False,
                                 dtype=dt)
        norm = functools.partial(nn.BatchNorm, use_running_average=not self.train,
                                 momentum=0.9, epsilon=1e-5, dtype=dt)
        for k, (width, (skip_f, skip_r)) in enumerate(zip(c.decoder, levels, strict=True)):
            if y.shape[1:3] != skip_f.shape[1:3]:
                y = _upsample2(y)
            y = jnp.concatenate([y, skip_f, skip_r], axis=-1)
            for i in (1, 2):
                y = conv(width, name=f"stage{k}_conv{i}")(y)
                y = nn.relu(norm(name=f"stage{k}_bn{i}")(y))
        return y


class InpaintNet(nn.Module):
    """Frame and render streams through one encoder, bottleneck, decoder, RGB head.

    Called on already normalised, padded inputs: ``frame`` (Bf, H, W, 3) with Bf 1 (broadcast
    over the renders) or B, and ``render`` (B, H, W, 3 + E). ``frame_features``, the frame
    stream's encoder levels from :func:`encode_frame` (inference only), replace the frame's
    pass through the encoder (``frame`` is then unused). Returns ``(output, aux)``: output
    float32 (B, H, W, 3) in [-1, 1] (tanh) (``refine``: (B, H, W, 4), the 4th channel the
    confidence's logit), ``aux["frame_features"]`` /
    ``aux["render_features"]`` the encoder levels of each stream.
    """

    config: InpaintConfig
    train: bool = False

    @nn.compact
    def __call__(self, frame: jax.Array, render: jax.Array, frame_features=None):
        c = self.config
        dt = jnp.dtype(c.dtype)
        bf, b = frame.shape[0], render.shape[0]
        e = c.extra_channels
        k = c.stem_kernel
        mask_kernel = self.param("mask_stem", nn.initializers.zeros, (k, k, e, c.stem_width))
        encoder = ResNetEncoder(c, self.train, name="encoder")

        def broadcast(ff, fr):
            return jnp.broadcast_to(ff, fr.shape) if ff.shape[0] != b else ff

        if frame_features is None:
            x = jnp.concatenate([_with_zero_extra(frame, e), render], axis=0).astype(dt)
            _, enc = encoder(x, mask_kernel)
            levels = [(broadcast(f[:bf], f[bf:]), f[bf:]) for f in enc["features"]]
        else:
            # The frame stream's levels, computed once per source frame (:func:`encode_frame`):
            # with running statistics each stream's encoder output is its own, so this equals
            # the stacked pass. Under train=True BatchNorm mixes the two streams' statistics.
            if self.train:
                raise ValueError("frame_features are for inference: under train=True "
                                 "BatchNorm normalises over both streams together")
            _, enc = encoder(render.astype(dt), mask_kernel)
            if len(frame_features) != len(enc["features"]):
                raise ValueError(f"frame_features has {len(frame_features)} levels, the "
                                 f"encoder {len(enc['features'])}")
            levels = [(broadcast(ff.astype(fr.dtype), fr), fr)
                      for ff, fr in zip(frame_features, enc["features"], strict=True)]
        y = Bottleneck(c, name="bottleneck")(*levels[-1])
        y = Decoder(c, self.train, name="decoder")(y, levels[::-1])
        # The last nearest x2 upsampling commutes with the 1x1 head and the tanh: done last,
        # on 3 channels instead of the decoder's width.
        y = nn.Conv(3 + int(c.refine), (1, 1), dtype=dt, name="head")(y).astype(jnp.float32)
        # refine: the 4th channel is the confidence's logit (no tanh).
        out = _upsample2(jnp.concatenate([jnp.tanh(y[..., :3]), y[..., 3:]], axis=-1))
        return out, {"frame_features": tuple(f for f, _ in levels),
                     "render_features": tuple(r for _, r in levels)}


# --------------------------------------------------------------------------------------------
# Parameters.


def _example_inputs(config: InpaintConfig):
    m = config.multiple
    return (jax.ShapeDtypeStruct((1, m, m, 3), jnp.float32),
            jax.ShapeDtypeStruct((1, m, m, 3 + config.extra_channels), jnp.float32))


def variable_shapes(config: InpaintConfig) -> dict:
    """The ``{"params", "batch_stats"}`` tree of ShapeDtypeStructs ``config``'s network has."""
    f, r = _example_inputs(config)
    return jax.eval_shape(lambda f, r: InpaintNet(config).init(jax.random.key(0), f, r), f, r)


def init_inpaint_params(config: InpaintConfig, seed: int = 0) -> dict:
    """Random variables, drawn on the host with numpy (no compile of flax's RNG graph).

    Conv kernels He-normal (fan in), except ``mask_stem`` (zeros: the network starts blind to
    the extra channels) and the RGB ``head`` (LeCun-normal, so the first outputs are near
    0.5 grey); biases 0; BatchNorm scale 1, bias 0, running mean 0, variance 1.

    Args:
        config: the network's config.
        seed: numpy seed.

    Returns:
        ``{"params": ..., "batch_stats": ...}`` of float32 jax arrays.
    """
    gen = np.random.default_rng(seed)

    def draw(path, leaf):
        names = [str(getattr(k, "key", k)) for k in path]
        shape, name = leaf.shape, names[-1]
        if names[-1] == "mask_stem" or name in ("bias", "mean"):
            v = np.zeros(shape)
        elif name in ("scale", "var"):
            v = np.ones(shape)
        else:  # a conv kernel (kh, kw, in, out)
            fan_in = int(np.prod(shape[:-1]))
            gain = 1.0 if "head" in names else 2.0
            v = gen.standard_normal(shape) * np.sqrt(gain / fan_in)
        return jnp.asarray(v, jnp.float32)

    return jax.tree_util.tree_map_with_path(draw, dict(variable_shapes(config)))


def count_params(tree) -> int:
    """Number of scalars in a pytree of arrays (or shape structs)."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def variable_problems(variables, config: InpaintConfig) -> list[str]:
    """Where a variables tree lacks an array ``config``'s network needs, or has another shape.

    Args:
        variables: ``{"params", "batch_stats"}`` (arrays or shape structs).
        config: the InpaintConfig it should fit.

    Returns:
        One line per difference ("params/head/kernel missing", "... has shape (a,), expected
        (b,)", "params/x unexpected"), empty when the tree fits.
    """

    def flat(tree) -> dict[str, tuple]:
        return {"/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path):
                tuple(getattr(v, "shape", ())) for path, v in
                jax.tree_util.tree_leaves_with_path(tree)}  # fmt: skip

    want, got = flat(dict(variable_shapes(config))), flat(variables)
    problems = [f"{k} missing" for k in want if k not in got]
    problems += [f"{k} has shape {got[k]}, expected {want[k]}"
                 for k in want if k in got and got[k] != want[k]]  # fmt: skip
    problems += [f"{k} unexpected" for k in got if k not in want]
    return problems


# --------------------------------------------------------------------------------------------
# The graph entries.


def _pad_to(x: jax.Array, multiple: int) -> jax.Array:
    """Reflect-pads (B, H, W, C) at the bottom and right to multiples of ``multiple``."""
    h, w = x.shape[1], x.shape[2]
    ph, pw = -h % multiple, -w % multiple
    if not (ph or pw):
        return x
    return jnp.pad(x, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="reflect")


def _frame_input(config: InpaintConfig, frame: jax.Array) -> jax.Array:
    """The frame stream's input: (Bf, H, W, 3) RGB in [0, 1], ImageNet-normalised, padded."""
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    return _pad_to((jnp.asarray(frame, jnp.float32) - mean) / std, config.multiple)


def classical_fill(render: jax.Array, holes: jax.Array) -> jax.Array:
    """Push-pull's fill of a batch of renders: what a ``refine`` network starts from.

    Args:
        render: float (B, H, W, 3) RGB in [0, 1].
        holes: bool (B, H, W).

    Returns:
        float32 (B, H, W, 3): the render where covered, push-pull's pyramid fill in the holes.
    """
    return jax.vmap(lambda r, h: push_pull(r, ~h))(jnp.asarray(render, jnp.float32),
                                                   jnp.asarray(holes, bool))


def preprocess(config: InpaintConfig, frame: jax.Array, render: jax.Array, holes: jax.Array,
               depth: jax.Array | None = None, fill: jax.Array | None = None
               ) -> tuple[jax.Array, jax.Array]:
    """The network's inputs: normalised, hole-masked, extra channels appended, padded.

    Args:
        config: the network's config.
        frame: float (Bf, H, W, 3) RGB in [0, 1], Bf 1 or B.
        render: float (B, H, W, 3) RGB in [0, 1], any colour in the holes.
        holes: bool (B, H, W), pixels no point covered.
        depth: float (B, H, W) expected depth of the render [m] (0 in holes); required when
            ``config.depth_input``, else ignored.
        fill: float (B, H, W, 3) :func:`classical_fill` of the render, the hole pixels'
            input of a ``config.refine`` network (computed here when None); else ignored.

    Returns:
        (frame_in (Bf, H', W', 3), render_in (B, H', W', 3 + E)) float32, H' and W' the sides
        rounded up to ``config.multiple``.
    """
    if config.depth_input and depth is None:
        raise ValueError("this inpaint model takes the render's depth (depth_input=True); "
                         "pass depth")
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    if config.refine and fill is None:
        fill = classical_fill(render, holes)
    holes = jnp.asarray(holes, bool)[..., None]
    # The holes' input: the ImageNet mean (0 once normalised: "nothing here"), or for a refine
    # network push-pull's fill, the image it corrects.
    hole_value = mean if not config.refine else jnp.asarray(fill, jnp.float32)
    r = (jnp.where(holes, hole_value, jnp.asarray(render, jnp.float32)) - mean) / std
    extra = [holes.astype(jnp.float32)]
    if config.depth_input:
        d = jnp.asarray(depth, jnp.float32)[..., None]
        extra.append(jnp.where(holes, 0.0, 1.0 / (1.0 + jnp.maximum(d, 0.0))))
    r = jnp.concatenate([r, *extra], axis=-1)
    return _frame_input(config, frame), _pad_to(r, config.multiple)


def apply_inpaint(variables, config: InpaintConfig, frame: jax.Array, render: jax.Array,
                  holes: jax.Array, depth: jax.Array | None = None, *, train: bool = False,
                  frame_features=None):
    """The network from images to its prediction, pure and jit-able (``config`` static).

    Args:
        variables: ``{"params", "batch_stats"}`` (other keys are ignored).
        config: the network's config.
        frame, render, holes, depth: see :func:`preprocess` (batched).
        train: BatchNorm normalises with the batch's statistics and updates the running
            ones (else it uses the running ones).
        frame_features: :func:`encode_frame` of ``frame``, computed once per source frame,
            so that only the render stream runs the encoder (inference only; the same
            output).

    Returns:
        (image, aux): image float32 (B, H, W, 3) in [0, 1], the network's fill for every pixel
        (composite it with :func:`composite`); aux {"batch_stats": the updated statistics
        (``train``) or the given ones, "frame_features", "render_features": padded encoder
        levels, and for a ``refine`` network "blend": float32 (B, H, W) the confidence a,
        the weight of the network's own image against push-pull's fill}.
    """
    h, w = render.shape[1], render.shape[2]
    fill = classical_fill(render, holes) if config.refine else None
    f, r = preprocess(config, frame, render, holes, depth, fill)
    net = InpaintNet(config, train=train)
    v = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
    if train:
        if frame_features is not None:
            raise ValueError("frame_features are for inference (train=False)")
        (out, aux), updated = net.apply(v, f, r, mutable=["batch_stats"])
        stats = updated["batch_stats"]
    else:
        out, aux = net.apply(v, f, r, frame_features)
        stats = v["batch_stats"]
    image = (out[:, :h, :w, :3] + 1.0) * 0.5
    if not config.refine:
        return image, {**aux, "batch_stats": stats}
    # pp + a (x - pp): a convex blend of two images in [0, 1], so in [0, 1] itself.
    a = jax.nn.sigmoid(out[:, :h, :w, 3])
    image = fill + a[..., None] * (image - fill)
    return image, {**aux, "batch_stats": stats, "blend": a}


def predict_inpaint(variables, config: InpaintConfig, frame: jax.Array, render: jax.Array,
                    holes: jax.Array, depth: jax.Array | None = None, frame_features=None,
                    return_aux: bool = False):
    """Inference (running BatchNorm statistics) on one image or a batch.

    Args:
        variables: ``{"params", "batch_stats"}``.
        config: the network's config (static under jit).
        frame: float (H, W, 3) or (Bf, H, W, 3) RGB in [0, 1]; one frame is broadcast over
            a batch of renders.
        render: float (H, W, 3) or (B, H, W, 3) RGB in [0, 1].
        holes: bool (H, W) or (B, H, W).
        depth: float (H, W) or (B, H, W) render depth [m], for ``config.depth_input``.
        frame_features: :func:`encode_frame` of ``frame`` (optional; the same output, with
            the frame's encoder pass done beforehand).
        return_aux: also return :func:`apply_inpaint`'s aux (batched), e.g. a refine
            network's ``"blend"``.

    Returns:
        float32 (H, W, 3) or (B, H, W, 3) in [0, 1], shaped like ``render``; with
        ``return_aux``, (that, aux).
    """
    single = render.ndim == 3
    if frame.ndim == 3:
        frame = frame[None]
    if single:
        render, holes = render[None], holes[None]
        depth = None if depth is None else depth[None]
    out, aux = apply_inpaint(variables, config, frame, render, holes, depth,
                             frame_features=frame_features)
    out = out[0] if single else out
    return (out, aux) if return_aux else out


def encode_frame(variables, config: InpaintConfig, frame: jax.Array) -> tuple[jax.Array, ...]:
    """The frame stream's encoder levels (inference), for :func:`predict_inpaint`.

    The delayed frame I_t is the same at every display tick until the next one arrives, so
    the live runtime encodes it once, on its receiver thread, and the display runs only the
    render stream through the encoder (``frame_features``).

    Args:
        variables: ``{"params", "batch_stats"}`` of the whole network.
        config: the network's config.
        frame: float (H, W, 3) or (1, H, W, 3) RGB in [0, 1].

    Returns:
        Tuple of (1, h, w, C) arrays in the config's dtype: the stem's ReLU output, then
        layer1 .. layerN, of the padded frame (``aux["frame_features"]`` of the full pass).
    """
    if frame.ndim == 3:
        frame = frame[None]
    f = _with_zero_extra(_frame_input(config, frame), config.extra_channels)
    f = f.astype(jnp.dtype(config.dtype))
    v = {"params": variables["params"]["encoder"],
         "batch_stats": variables["batch_stats"]["encoder"]}
    _, aux = ResNetEncoder(config).apply(v, f, variables["params"]["mask_stem"])
    return tuple(aux["features"])


def band_weights(holes: jax.Array, band: int) -> jax.Array:
    """Blend weight of the network's output: 1 in holes, falling linearly over ``band`` px.

    A pixel at chessboard distance d from the nearest hole pixel gets
    ``max(0, 1 - d / (band + 1))``: the mean of the hole mask dilated by 0..band pixels.

    Args:
        holes: bool (..., H, W).
        band: width of the blended ring [px], static, >= 0.

    Returns:
        float32 (..., H, W) in [0, 1]; 0 exactly beyond the band.
    """
    m = jnp.asarray(holes).astype(jnp.float32)
    total = m
    lead = (1,) * (m.ndim - 2)
    for _ in range(band):
        m = jax.lax.reduce_window(m, 0.0, jax.lax.max, (*lead, 3, 3), (1,) * m.ndim, "SAME")
        total = total + m
    return total / (band + 1)


def composite(render: jax.Array, filled: jax.Array, holes: jax.Array, band: int = 0):
    """Hole pixels take the network's output; a ``band`` px ring around them is blended.

    Args:
        render: float (..., H, W, 3) the raw render.
        filled: float (..., H, W, 3) the network's output.
        holes: bool (..., H, W).
        band: width of the blended ring [px] (static); 0: only holes change.

    Returns:
        (..., H, W, 3) in ``render``'s dtype; hole pixels are ``filled``'s and pixels beyond
        the band ``render``'s, bit for bit.
    """
    filled = filled.astype(render.dtype)
    if band == 0:
        return jnp.where(holes[..., None], filled, render)
    a = band_weights(holes, band)[..., None].astype(render.dtype)
    blended = jnp.where(a > 0, render + a * (filled - render), render)
    return jnp.where(holes[..., None], filled, blended)


def encode(variables, config: InpaintConfig, x: jax.Array):
    """The encoder alone on normalised RGB (the torchvision parity check).

    Args:
        variables: ``{"params", "batch_stats"}`` of the whole network (or of any tree whose
            "encoder" entries are the encoder's).
        config: the network's config.
        x: float32 (B, H, W, 3) ImageNet-normalised RGB.

    Returns:
        Tuple of float32 (B, h, w, C): the stem's ReLU output, then layer1 .. layerN.
    """
    v = {"params": variables["params"]["encoder"],
         "batch_stats": variables["batch_stats"]["encoder"]}
    _, aux = ResNetEncoder(config).apply(v, x)
    return tuple(f.astype(jnp.float32) for f in aux["features"])


# ----------------------------------------------------------------------------- checkpoints
def load_inpaint_model(path: str | os.PathLike):
    """Loads an inpaint checkpoint (converted or workdir) and checks it against its config.

    A converted checkpoint's tree is the flax variables ``{"params", "batch_stats"}``; a
    training workdir (``jaxcomp.training.fit`` with model state) holds the flax ``params`` as
    its params and ``{"batch_stats": ...}`` as its model state (a joint ``train inpaint
    --learn-gamma`` run's params are ``{"inpaint": flax params, "log_gamma"}``).

    Args:
        path: checkpoint directory or training workdir.

    Returns:
        (variables {"params", "batch_stats"}, InpaintConfig).

    Raises:
        CheckpointError: another kind of checkpoint (named), an invalid model config, or
        variables that are not that model's (names or shapes); one line.
    """
    tree, cfg, workdir = load_tree(path)
    if cfg.get("kind") != "inpaint":
        raise CheckpointError(f"{path}: a {cfg.get('kind')!r} checkpoint, not an inpaint model")
    try:
        config = InpaintConfig.from_dict(cfg["model"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(
            f"{path}/{CONFIG_NAME}: invalid inpaint model config ({reason(e)})"
        ) from None
    if workdir:
        state = tree.get("model_state") or {}
        params = tree["params"]
        # A joint run (train inpaint --learn-gamma) trains the renderer's log gamma beside it.
        if isinstance(params, dict) and set(params) == {"inpaint", "log_gamma"}:
            params = params["inpaint"]
        tree = {"params": params, "batch_stats": state.get("batch_stats")}
    if not isinstance(tree, dict) or not isinstance(tree.get("params"), dict) \
            or not isinstance(tree.get("batch_stats"), dict):
        raise CheckpointError(f"{path}: lacks the 'params'/'batch_stats' trees of an inpaint "
                              "model")
    variables = {"params": tree["params"], "batch_stats": tree["batch_stats"]}
    problems = variable_problems(variables, config)
    if problems:
        raise CheckpointError(
            f"{path}: variables do not match its model config ({len(problems)} "
            f"difference(s), e.g. {problems[0]})"
        )
    return variables, config


class Inpainter(NamedTuple):
    """A loaded inpaint checkpoint and the graph settings it was trained with.

    Attributes:
      variables: ``{"params", "batch_stats"}``.
      model: its InpaintConfig.
      gamma: the gamma its training renders used (learned: the value reached), or None (not
        recorded, e.g. a converted checkpoint: the graph's default).
      refine_band: the composite's band [px] it was trained with (0 if not recorded).
      image_size: (width, height) it was trained at, or None.
      step: the training step of a workdir, or None.
    """

    variables: Any
    model: Any
    gamma: float | None
    refine_band: int
    image_size: tuple[int, int] | None
    step: int | None


def load_inpainter(path: str | os.PathLike) -> Inpainter:
    """Loads an inpaint checkpoint (:func:`jaxcomp.models.inpaint.load_inpaint_model`) with its
    ``pipeline`` settings; a joint (``learn_gamma``) workdir's gamma is read from its latest
    state.

    Raises:
      CheckpointError: see :func:`~jaxcomp.models.inpaint.load_inpaint_model` (one line).
    """
    variables, model = load_inpaint_model(path)
    cfg = json.loads((Path(path) / CONFIG_NAME).read_text())
    pipe = cfg.get("pipeline") or {}
    gamma = pipe.get("gamma")
    step = None
    if pipe.get("learn_gamma"):
        params, c = load_checkpoint(path)
        gamma = float(np.exp(np.asarray(params["log_gamma"])))
        step = c.get("step")
    size = pipe.get("image_size")
    return Inpainter(variables, model, None if gamma is None else float(gamma),
                     int(pipe.get("refine_band", 0)), tuple(size) if size else None,
                     step if step is not None else pipe.get("step"))
