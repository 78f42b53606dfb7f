"""Depth Anything V2: config, preprocessing and the public graph entry ``predict_depth``.

``predict_depth(params, config, rgb)`` is pure and jit-friendly (``config`` is a frozen,
hashable dataclass, so it can be a static argument), and does the whole official
``infer_image`` inside the graph:

1. resize keeping aspect so that both sides are at least ``input_size`` and multiples of 14
   (DAv2's ``Resize(keep_aspect_ratio=True, ensure_multiple_of=14, resize_method="lower_bound")``;
   832x468 and 1280x720 both give 518x924), bicubic;
2. ImageNet mean/std normalisation;
3. the ViT encoder and DPT head;
4. bilinear (align_corners=True, as the official code) resize back to the image size.

The bicubic resize is a separable 4-tap filter with a = -0.75 and half-pixel centres, i.e. the
cv2 ``INTER_CUBIC`` the official code uses (float images, no antialiasing), not
``jax.image.resize(method="cubic")`` (Keys a = -0.5 plus antialiasing when shrinking, which
differs from cv2 by up to a few 1e-2 on sharp edges). The remaining difference to cv2 is float
rounding (cv2 works in float64 on ``image / 255.0``; we work in float32).

Params: ``{"encoder": <ViT tree>, "head": <DPT tree>}`` (see ``vit.py`` / ``dpt.py``).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp.checkpoint import CONFIG_NAME, load_checkpoint, reason
from jaxcomp.errors import CheckpointError
from jaxcomp.models.dpt import DPTConfig, DPTHead, resize_bilinear_align_corners
from jaxcomp.models.vit import ViT, ViTConfig, cubic_taps, resample_axis

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Official encoder variants (depth_anything_v2/dpt.py model_configs and intermediate_layer_idx).
VARIANTS: dict[str, dict[str, Any]] = {
    "vits": dict(
        embed_dim=384,
        depth=12,
        num_heads=6,
        mlp_dim=1536,
        features=64,
        out_channels=(48, 96, 192, 384),
        intermediate_layers=(2, 5, 8, 11),
    ),
    "vitb": dict(
        embed_dim=768,
        depth=12,
        num_heads=12,
        mlp_dim=3072,
        features=128,
        out_channels=(96, 192, 384, 768),
        intermediate_layers=(2, 5, 8, 11),
    ),
    "vitl": dict(
        embed_dim=1024,
        depth=24,
        num_heads=16,
        mlp_dim=4096,
        features=256,
        out_channels=(256, 512, 1024, 1024),
        intermediate_layers=(4, 11, 17, 23),
    ),
}


@dataclasses.dataclass(frozen=True)
class DepthConfig(ViTConfig):
    """All static hyper-parameters of a Depth Anything V2 model (hashable, JSON-able).

    The encoder's fields are :class:`ViTConfig`'s, inherited (one definition; the checkpoint's
    config.json keeps them flat beside the head's).

    Attributes:
        embed_dim, depth, num_heads, mlp_dim, patch_size, pos_grid, intermediate_layers,
        interpolate_offset, layer_norm_eps, attention: encoder fields, see ``ViTConfig``.
        features, out_channels, head_hidden: DPT head widths, see ``DPTConfig``.
        head: "metric" (metres, sigmoid x max_depth) or "relative" (relative inverse depth).
        max_depth: metric range in metres.
        input_size: short-side target of the preprocessing resize (518 official).
        dtype: compute dtype ("float32" or "bfloat16").
    """

    features: int = 64
    out_channels: tuple[int, ...] = (48, 96, 192, 384)
    head_hidden: int = 32
    head: str = "metric"
    max_depth: float = 20.0
    input_size: int = 518

    def __post_init__(self):
        if self.head not in ("metric", "relative"):
            raise ValueError(f"DepthConfig.head must be 'metric' or 'relative', got {self.head!r}")
        if len(self.intermediate_layers) != 4 or len(self.out_channels) != 4:
            raise ValueError("DepthConfig needs 4 intermediate layers and 4 out_channels")
        if max(self.intermediate_layers) >= self.depth:
            raise ValueError(
                f"intermediate layer {max(self.intermediate_layers)} >= depth {self.depth}"
            )

    @property
    def vit(self) -> ViTConfig:
        """The encoder's config: the inherited fields, as a plain ViTConfig."""
        enc = {f.name: getattr(self, f.name) for f in dataclasses.fields(ViTConfig)}
        return ViTConfig(**{**enc, "intermediate_layers": tuple(self.intermediate_layers)})

    @property
    def dpt(self) -> DPTConfig:
        return DPTConfig(
            features=self.features,
            out_channels=tuple(self.out_channels),
            head_hidden=self.head_hidden,
            head=self.head,
            max_depth=float(self.max_depth),
            patch_size=self.patch_size,
            dtype=self.dtype,
        )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DepthConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown DepthConfig fields: {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)

    def replace(self, **kw) -> DepthConfig:
        return dataclasses.replace(self, **kw)


def variant_config(name: str, **overrides) -> DepthConfig:
    """The official ViT-S/B/L configuration ("vits", "vitb", "vitl"), with overrides."""
    if name not in VARIANTS:
        raise ValueError(f"unknown Depth Anything V2 variant {name!r}; one of {sorted(VARIANTS)}")
    return DepthConfig(**{**VARIANTS[name], **overrides})


def network_input_size(height: int, width: int, input_size: int = 518, multiple: int = 14):
    """Network input (height, width) for an image, as DAv2's ``Resize(lower_bound)``.

    Both sides scale by max(input_size / h, input_size / w), then round to a multiple of
    ``multiple`` (rounding up instead where rounding would fall below ``input_size``).

    Args:
        height: image height in pixels.
        width: image width in pixels.
        input_size: the target short side.
        multiple: the patch size.

    Returns:
        (net_h, net_w) ints.
    """
    scale = max(input_size / height, input_size / width)

    def constrain(x: float) -> int:
        y = int(np.round(x / multiple) * multiple)
        if y < input_size:
            y = int(math.ceil(x / multiple) * multiple)
        return y

    return constrain(scale * height), constrain(scale * width)


def preprocess(rgb: jax.Array, config: DepthConfig) -> jax.Array:
    """Resizes (cv2-style bicubic) and ImageNet-normalises images for the network.

    Args:
        rgb: float32 (B, H, W, 3) in [0, 1].
        config: model config (uses ``input_size`` and ``patch_size``).

    Returns:
        float32 (B, net_h, net_w, 3), see ``network_input_size``.
    """
    _, h, w, _ = rgb.shape
    nh, nw = network_input_size(h, w, config.input_size, config.patch_size)
    x = rgb.astype(jnp.float32)
    if nh != h:
        x = resample_axis(x, 1, *cubic_taps(h, nh))
    if nw != w:
        x = resample_axis(x, 2, *cubic_taps(w, nw))
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    return (x - mean) / std


class DepthAnything(nn.Module):
    """Encoder + head; params {"encoder": ..., "head": ...}."""

    config: DepthConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = self.config
        _, aux = ViT(c.vit, name="encoder")(x)
        grid = (x.shape[1] // c.patch_size, x.shape[2] // c.patch_size)
        return DPTHead(c.dpt, name="head")(aux["intermediates"], grid)


def init_depth_params(config: DepthConfig, rng: jax.Array | int = 0):
    """Random parameters, e.g. for tiny test variants or training from scratch.

    Shapes come from ``jax.eval_shape`` of the flax init; values are drawn on the host with
    numpy (compiling flax's per-parameter RNG graph takes tens of seconds on a small CPU):
    kernels LeCun-normal, biases and ``mask_token`` 0, LayerNorm scales and LayerScale 1,
    ``pos_embed`` truncated normal (std 0.02), ``cls_token`` normal (std 1e-6), as DINOv2/DPT.

    Args:
        config: model config.
        rng: a PRNG key or an int seed.

    Returns:
        The parameter tree {"encoder": ..., "head": ...} of float32 jax arrays.
    """
    if not isinstance(rng, int):
        rng = int(jax.random.randint(rng, (), 0, 2**31 - 1))
    gen = np.random.default_rng(rng)
    p = config.patch_size
    x = jax.ShapeDtypeStruct((1, 2 * p, 2 * p, 3), jnp.float32)
    shapes = jax.eval_shape(lambda x: DepthAnything(config).init(jax.random.key(0), x), x)

    def draw(path, leaf):
        name = path[-1].key
        shape = leaf.shape
        if name == "kernel":
            fan_in = int(np.prod(shape[:-1]))
            v = gen.standard_normal(shape) / np.sqrt(fan_in)
        elif name in ("scale", "ls1", "ls2"):
            v = np.ones(shape)
        elif name == "pos_embed":
            v = np.clip(gen.standard_normal(shape), -2, 2) * 0.02
        elif name == "cls_token":
            v = gen.standard_normal(shape) * 1e-6
        else:  # bias, mask_token
            v = np.zeros(shape)
        return jnp.asarray(v, jnp.float32)

    return jax.tree_util.tree_map_with_path(draw, shapes["params"])


def depth_forward(params, config: DepthConfig, x: jax.Array) -> jax.Array:
    """The network on already sized and normalised inputs (what the parity tests compare).

    Args:
        params: {"encoder", "head"} parameter tree.
        config: model config.
        x: float32 (B, H, W, 3), normalised, H and W multiples of 14.

    Returns:
        float32 (B, H, W): metres (metric head) or relative inverse depth.
    """
    return DepthAnything(config).apply({"params": params}, x)


def predict_depth(params, config: DepthConfig, rgb: jax.Array) -> jax.Array:
    """RGB -> depth at the image size: preprocessing, network and resize back, in one graph.

    Args:
        params: {"encoder", "head"} parameter tree.
        config: model config (static under jit).
        rgb: float32 (H, W, 3) or (B, H, W, 3), values in [0, 1].

    Returns:
        float32 (H, W) or (B, H, W): metric depth in metres for ``config.head == "metric"``;
        relative inverse depth (unitless, larger = nearer) for "relative".
    """
    single = rgb.ndim == 3
    if single:
        rgb = rgb[None]
    h, w = rgb.shape[1], rgb.shape[2]
    out = depth_forward(params, config, preprocess(rgb, config))
    out = resize_bilinear_align_corners(out[..., None], (h, w))[..., 0]
    return out[0] if single else out


# ----------------------------------------------------------------------------- checkpoints
# The model's own loaders (big_vision's per-model ``load``): jaxcomp.checkpoint reads and
# writes trees and config.json; what makes a tree a depth network is this module's.
def depth_param_problems(params, config) -> list[str]:
    """Where a parameter tree lacks an array ``config``'s network needs, or has another shape.

    Args:
        params: a parameter tree {"encoder": ..., "head": ...} (arrays or shape structs).
        config: the DepthConfig it should fit.

    Returns:
        One line per difference ("head/x missing", "head/y has shape (a,), expected (b,)"),
        empty when the tree fits.
    """
    p = config.patch_size
    x = jax.ShapeDtypeStruct((1, 2 * p, 2 * p, 3), np.float32)
    want = jax.eval_shape(lambda x: DepthAnything(config).init(jax.random.key(0), x), x)["params"]
    def name(path) -> str:
        return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)

    want = {name(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(want)}
    got = {name(k): tuple(getattr(v, "shape", ()))
           for k, v in jax.tree_util.tree_leaves_with_path(params)}  # fmt: skip
    # Extra arrays are not a problem: the official tree carries refinenet4's first residual
    # unit, which the network never uses (the deepest fusion block has no skip input).
    problems = [f"{k} missing" for k in want if k not in got]
    problems += [f"{k} has shape {got[k]}, expected {want[k]}"
                 for k in want if k in got and got[k] != want[k]]  # fmt: skip
    return problems


def load_depth_checkpoint(path: str | os.PathLike):
    """Loads a depth checkpoint (converted or workdir) and checks it against its model config.

    Unlike :func:`load_depth_model` it accepts relative-depth weights under a metric head (an
    initialisation for ``jaxcomp train depth --init``).

    Args:
        path: checkpoint directory or training workdir.

    Returns:
        (params, DepthConfig, the config.json dict).

    Raises:
        CheckpointError: not a depth checkpoint, its model config is invalid, or its parameters
        are not those of that model (names or shapes).
    """
    params, cfg = load_checkpoint(path)
    if cfg.get("kind") != "depth":
        raise CheckpointError(f"{path}: a {cfg.get('kind')!r} checkpoint, not a depth model")
    try:
        config = DepthConfig.from_dict(cfg["model"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(
            f"{path}/{CONFIG_NAME}: invalid depth model config ({reason(e)})"
        ) from None
    if not isinstance(params, dict) or set(params) != {"encoder", "head"}:
        raise CheckpointError(f"{path}: parameters lack the 'encoder'/'head' trees")
    problems = depth_param_problems(params, config)
    if problems:
        raise CheckpointError(
            f"{path}: parameters do not match its model config ({len(problems)} "
            f"difference(s), e.g. {problems[0]})"
        )
    return params, config, cfg


def load_depth_model(path: str | os.PathLike):
    """Loads a depth checkpoint (converted or workdir) for inference.

    Args:
        path: checkpoint directory or training workdir.

    Returns:
        (params, DepthConfig).

    Raises:
        CheckpointError: see :func:`load_depth_checkpoint`; also relative-depth weights under a
        metric head (not finetuned yet).
    """
    params, config, cfg = load_depth_checkpoint(path)
    source = cfg.get("source") or {}
    if config.head == "metric" and isinstance(source, dict) \
            and source.get("trained_head") == "relative" and "step" not in cfg:
        # Converted from the relative depth_anything_v2_<enc>.pth without --relative: an
        # initialisation for finetuning (load_checkpoint reads it), never a metric model.
        raise CheckpointError(
            f"{path}: relative-depth weights with an untrained metric head; finetune them with "
            "`jaxcomp train depth --init` or convert with --relative"
        )
    return params, config
