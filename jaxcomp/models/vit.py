"""DINOv2 vision transformer (the Depth Anything V2 encoder), in flax.

The encoder is a plain ViT without registers: patch embedding (conv k=s=patch), a class token,
learned position embeddings bicubically interpolated to the input's patch grid, pre-norm blocks
with LayerScale, and a final LayerNorm. It returns ``(output, aux)``: ``output`` is the normed
last block, ``aux["intermediates"]`` holds the normed outputs of the blocks the DPT head reads
(DINOv2's ``get_intermediate_layers(..., norm=True)``).

Parameter tree (flax names)::

    patch_embed/{kernel (p, p, 3, D), bias (D,)}
    cls_token (1, 1, D), pos_embed (1, 1 + G*G, D), mask_token (1, D)
    blocks_<i>/{norm1, attn/{qkv, proj}, ls1 (D,), norm2, mlp/{fc1, fc2}, ls2 (D,)}
    norm/{scale, bias}

``qkv`` is the fused (D, 3D) projection of the official checkpoints (q, k, v stacked, each
head-major). ``mask_token`` is unused at inference but kept so converted weights round-trip.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ATTENTIONS = ("auto", "einsum", "dpa")  # ViTConfig.attention's values

# What "auto" takes on CPU: whichever of "einsum" and "dpa" made the whole depth model faster
# in eval/bench_depth.py on this project's machine. eval/results/bench_depth_attention.json
# (2-core AMD EPYC VM, one run, interleaved): dpa took 1.19x the einsums' median time at
# 518x518 and 1.47x at 518x924. (The C++ flash-attention kernel timed in the same run took
# 1.08x and 1.02x, not the 1.2x speed-up that would have kept it; it was removed.)
CPU_ATTENTION = "einsum"
# What "auto" takes on every other platform (GPU): jax.nn.dot_product_attention with
# implementation=None, which lets JAX pick the implementation.
DEFAULT_ATTENTION = "dpa"


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """Static hyper-parameters of the encoder (hashable: usable as a jit static argument).

    Attributes:
        embed_dim: token width D.
        depth: number of transformer blocks.
        num_heads: attention heads (head dim = D / num_heads).
        mlp_dim: hidden width of the MLP.
        patch_size: patch side in pixels.
        pos_grid: side G of the square grid the position embeddings were trained on
            (37 for 518x518 inputs).
        intermediate_layers: 0-based block indices whose normed outputs go to ``aux``.
        interpolate_offset: DINOv2's offset in the position-embedding resize. The official
            code resizes by ``scale = (n + 0.1) / G``; transformers resizes to ``size = n``,
            which is offset 0.
        layer_norm_eps: LayerNorm epsilon.
        dtype: compute dtype name ("float32" or "bfloat16"); parameters stay float32.
        attention: how softmax(q k^T / sqrt(head_dim)) v is computed; the same function each
            way, kept selectable so that ``eval/bench_depth.py --attention`` can time them:
            "auto" (default: :data:`CPU_ATTENTION` when lowered for CPU, :data:`DEFAULT_ATTENTION`
            elsewhere, chosen per platform at lowering), "einsum" (explicit q k^T, float32
            softmax) or "dpa" (``jax.nn.dot_product_attention`` with ``implementation=None``).
            See :func:`describe_attention`.
    """

    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_dim: int = 1536
    patch_size: int = 14
    pos_grid: int = 37
    intermediate_layers: tuple[int, ...] = (2, 5, 8, 11)
    interpolate_offset: float = 0.1
    layer_norm_eps: float = 1e-6
    dtype: str = "float32"
    attention: str = "auto"


# --------------------------------------------------------------------------------------------
# Separable resampling with static taps (shared by the position embeddings and preprocessing).


def _cubic_weight(t: np.ndarray, a: float = -0.75) -> np.ndarray:
    """Keys' cubic convolution kernel with a = -0.75 (torch bicubic and cv2 INTER_CUBIC)."""
    t = np.abs(t)
    w1 = ((a + 2) * t - (a + 3)) * t * t + 1
    w2 = ((a * t - 5 * a) * t + 8 * a) * t - 4 * a
    return np.where(t <= 1, w1, np.where(t < 2, w2, 0.0))


def cubic_taps(in_size: int, out_size: int, scale: float | None = None):
    """Four-tap bicubic resampling along one axis, half-pixel centres, edge-clamped taps.

    Matches ``torch.nn.functional.interpolate(mode="bicubic", align_corners=False)`` (with
    ``scale_factor=scale`` when given, else ``size=out_size``) and cv2 ``INTER_CUBIC``:
    src = (dst + 0.5) / scale - 0.5, taps floor(src) - 1 .. floor(src) + 2 clamped to the image.

    Args:
        in_size: input length.
        out_size: output length.
        scale: out/in ratio used for the coordinate map; defaults to out_size / in_size.

    Returns:
        (idx, w): int32 (out_size, 4) source indices and float32 (out_size, 4) weights.
    """
    inv = (1.0 / scale) if scale is not None else in_size / out_size
    src = (np.arange(out_size, dtype=np.float64) + 0.5) * inv - 0.5
    base = np.floor(src)
    t = src - base
    offs = np.arange(-1, 3)
    idx = np.clip(base[:, None] + offs[None, :], 0, in_size - 1).astype(np.int32)
    w = _cubic_weight(t[:, None] - offs[None, :])
    return idx, w.astype(np.float32)


def linear_taps(in_size: int, out_size: int, align_corners: bool):
    """Two-tap linear resampling along one axis (torch ``bilinear`` semantics).

    Args:
        in_size: input length.
        out_size: output length.
        align_corners: True maps the corner pixel centres onto each other
            (src = dst * (in - 1) / (out - 1)); False uses half-pixel centres with the
            source clamped at 0, as torch does.

    Returns:
        (idx, w): int32 (out_size, 2) indices and float32 (out_size, 2) weights.
    """
    dst = np.arange(out_size, dtype=np.float64)
    if align_corners:
        src = dst * ((in_size - 1) / (out_size - 1)) if out_size > 1 else np.zeros_like(dst)
    else:
        src = np.maximum((dst + 0.5) * (in_size / out_size) - 0.5, 0.0)
    i0 = np.minimum(np.floor(src), in_size - 1)
    f = src - i0
    i1 = np.minimum(i0 + 1, in_size - 1)
    idx = np.stack([i0, i1], axis=1).astype(np.int32)
    w = np.stack([1.0 - f, f], axis=1).astype(np.float32)
    return idx, w


def resample_axis(x: jax.Array, axis: int, idx: np.ndarray, w: np.ndarray) -> jax.Array:
    """Applies static taps along ``axis``: out[..., j, ...] = sum_k w[j, k] x[..., idx[j, k], ...].

    Args:
        x: array of any float dtype.
        axis: axis to resample.
        idx: int (out, K) source indices.
        w: float (out, K) weights.

    Returns:
        x with ``axis`` resized to ``idx.shape[0]``, same dtype.
    """
    axis = axis % x.ndim
    shape = [1] * x.ndim
    shape[axis] = idx.shape[0]
    out = None
    for k in range(idx.shape[1]):
        term = jnp.take(x, jnp.asarray(idx[:, k]), axis=axis) * jnp.asarray(
            w[:, k], dtype=x.dtype
        ).reshape(shape)
        out = term if out is None else out + term
    return out


def interpolate_pos_embed(
    pos_embed: jax.Array, grid_h: int, grid_w: int, offset: float
) -> jax.Array:
    """Resizes DINOv2 position embeddings to a (grid_h, grid_w) patch grid.

    Mirrors DINOv2's ``interpolate_pos_encoding``: no resize when the grid is the trained
    square grid, else bicubic (a = -0.75, no antialias) with scale (n + offset) / G per axis.

    Args:
        pos_embed: float (1, 1 + G*G, D), class position first.
        grid_h: patch rows.
        grid_w: patch columns.
        offset: 0.1 (official DINOv2) or 0.0 (transformers).

    Returns:
        float (1, 1 + grid_h*grid_w, D).
    """
    n = pos_embed.shape[1] - 1
    g = int(round(math.sqrt(n)))
    if grid_h == g and grid_w == g:
        return pos_embed
    cls_pos, patch_pos = pos_embed[:, :1], pos_embed[:, 1:]
    dim = pos_embed.shape[-1]
    grid = patch_pos.reshape(g, g, dim).astype(jnp.float32)
    sy = (grid_h + offset) / g if offset else None
    sx = (grid_w + offset) / g if offset else None
    grid = resample_axis(grid, 0, *cubic_taps(g, grid_h, sy))
    grid = resample_axis(grid, 1, *cubic_taps(g, grid_w, sx))
    grid = grid.reshape(1, grid_h * grid_w, dim).astype(pos_embed.dtype)
    return jnp.concatenate([cls_pos, grid], axis=1)


# --------------------------------------------------------------------------------------------
# Modules.


def _dtype(name: str):
    return jnp.dtype(name)


class FusedQKV(nn.Module):
    """The fused qkv projection, emitting (3, B, heads, T, head_dim) directly.

    Parameters ``kernel`` (D, 3D) and ``bias`` (3D,), columns [q | k | v], each head-major (the
    official ``attn.qkv`` transposed). Projecting straight into the head-major layout keeps the
    two attention matmuls in XLA CPU's batched-matmul layout (faster on this CPU than
    ``jax.nn.dot_product_attention``'s (B, T, heads, head_dim) layout).
    """

    num_heads: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        nh, hd = self.num_heads, d // self.num_heads
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (d, 3 * d))
        bias = self.param("bias", nn.initializers.zeros, (3 * d,))
        dt = jnp.dtype(self.dtype)
        qkv = jnp.einsum("btd,dkhe->kbhte", x.astype(dt), kernel.astype(dt).reshape(d, 3, nh, hd))
        return qkv + bias.astype(dt).reshape(3, 1, nh, 1, hd)


def einsum_attention(q: jax.Array, k: jax.Array, v: jax.Array, scale: float) -> jax.Array:
    """softmax(q k^T * scale) v with XLA's materialised einsums (float32 softmax).

    Args:
      q, k, v: (..., T, D) with the same leading dims (the head-major layout).
      scale: the logits' factor, usually D**-0.5.

    Returns:
      (..., T, D), q's dtype.
    """
    s = jnp.matmul(q * jnp.asarray(scale, q.dtype), jnp.swapaxes(k, -1, -2))
    p = jax.nn.softmax(s.astype(jnp.float32), axis=-1).astype(q.dtype)
    return jnp.matmul(p, v)


def _attend(kind: str, qkv: jax.Array) -> jax.Array:
    """Attention of the fused projection's (3, B, heads, T, hd) output: (B, T, heads * hd)."""
    _, b, nh, t, hd = qkv.shape
    if kind == "dpa":
        q, k, v = (jnp.swapaxes(qkv[i], 1, 2) for i in range(3))  # (B, T, heads, hd)
        o = jax.nn.dot_product_attention(q, k, v, implementation=None)
        return o.reshape(b, t, nh * hd)
    if kind != "einsum":
        raise ValueError(f"unknown attention {kind!r} (expected one of {', '.join(ATTENTIONS)})")
    o = einsum_attention(qkv[0], qkv[1], qkv[2], hd**-0.5)
    return jnp.swapaxes(o, 1, 2).reshape(b, t, nh * hd)  # head-major


def resolve_attention(attention: str, platform: str) -> str:
    """The implementation ``ViTConfig.attention`` takes when lowered for ``platform``."""
    if attention not in ATTENTIONS:
        raise ValueError(f"unknown attention {attention!r} (expected one of "
                         f"{', '.join(ATTENTIONS)})")
    if attention == "auto":
        return CPU_ATTENTION if platform == "cpu" else DEFAULT_ATTENTION
    return attention


_DESCRIPTIONS = {
    "einsum": "XLA einsums, materialised (T, T) scores, float32 softmax",
    "dpa": "jax.nn.dot_product_attention, implementation=None",
}


def describe_attention(config=None, backend: str | None = None) -> dict:
    """The attention a depth model or ViT config computes on ``backend``, for run records.

    Args:
      config: a :class:`ViTConfig`, or anything with a ``vit`` one (a depth model's config);
        None: the default config.
      backend: the platform (default: this process's default backend).

    Returns:
      JSON-able {"setting", "implementation", "backend", "description"}: the configured
      value ("auto", ...), what it takes there ("einsum" or "dpa") and one line.
    """
    if config is None:
        config = ViTConfig()
    config = getattr(config, "vit", config)
    backend = backend or jax.default_backend()
    impl = resolve_attention(config.attention, backend)
    return {"setting": config.attention, "implementation": impl, "backend": backend,
            "description": _DESCRIPTIONS[impl]}


class Attention(nn.Module):
    """Multi-head self-attention, softmax(q k^T / sqrt(head_dim)) v, with the fused qkv."""

    config: ViTConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = self.config
        d = x.shape[-1]
        qkv = FusedQKV(c.num_heads, c.dtype, name="qkv")(x)
        cpu, other = resolve_attention(c.attention, "cpu"), resolve_attention(c.attention, "gpu")
        if cpu == other:
            o = _attend(cpu, qkv)
        else:  # "auto": each platform's own, picked when the graph is lowered
            o = jax.lax.platform_dependent(qkv, cpu=functools.partial(_attend, cpu),
                                           default=functools.partial(_attend, other))
        return nn.Dense(d, dtype=_dtype(c.dtype), name="proj")(o)


class Mlp(nn.Module):
    config: ViTConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = self.config
        dt = _dtype(c.dtype)
        x = nn.Dense(c.mlp_dim, dtype=dt, name="fc1")(x)
        x = nn.gelu(x, approximate=False)  # torch nn.GELU default (erf)
        return nn.Dense(c.embed_dim, dtype=dt, name="fc2")(x)


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale: x + ls1*attn(n1(x)), then x + ls2*mlp(n2(x))."""

    config: ViTConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = self.config
        dt = _dtype(c.dtype)
        ones = nn.initializers.ones
        h = nn.LayerNorm(epsilon=c.layer_norm_eps, dtype=dt, name="norm1")(x)
        h = Attention(c, name="attn")(h)
        x = x + h * self.param("ls1", ones, (c.embed_dim,)).astype(dt)
        h = nn.LayerNorm(epsilon=c.layer_norm_eps, dtype=dt, name="norm2")(x)
        h = Mlp(c, name="mlp")(h)
        return x + h * self.param("ls2", ones, (c.embed_dim,)).astype(dt)


class ViT(nn.Module):
    """DINOv2 ViT encoder.

    Called on normalised images float (B, H, W, 3) with H and W multiples of the patch size;
    returns ``(output, aux)`` with output (B, 1 + N, D) and ``aux["intermediates"]`` a tuple of
    (B, 1 + N, D) normed block outputs, one per ``config.intermediate_layers``.
    """

    config: ViTConfig

    @nn.compact
    def __call__(self, x: jax.Array):
        c = self.config
        dt = _dtype(c.dtype)
        b, h, w, _ = x.shape
        p = c.patch_size
        if h % p or w % p:
            raise ValueError(f"ViT input {h}x{w} is not a multiple of the patch size {p}")
        gh, gw = h // p, w // p
        d = c.embed_dim
        tokens = nn.Conv(d, (p, p), strides=(p, p), padding="VALID", dtype=dt, name="patch_embed")(
            x.astype(dt)
        )
        tokens = tokens.reshape(b, gh * gw, d)
        cls = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, d))
        pos = self.param(
            "pos_embed", nn.initializers.truncated_normal(0.02), (1, 1 + c.pos_grid**2, d)
        )
        self.param("mask_token", nn.initializers.zeros, (1, d))
        pos = interpolate_pos_embed(pos, gh, gw, c.interpolate_offset)
        x = jnp.concatenate([jnp.broadcast_to(cls.astype(dt), (b, 1, d)), tokens], axis=1)
        x = x + pos.astype(dt)
        norm = nn.LayerNorm(epsilon=c.layer_norm_eps, dtype=dt, name="norm")
        taken = {}
        for i in range(c.depth):
            x = Block(c, name=f"blocks_{i}")(x)
            if i in c.intermediate_layers:
                taken[i] = x
        aux = {"intermediates": tuple(norm(taken[i]) for i in c.intermediate_layers)}
        return norm(x), aux
