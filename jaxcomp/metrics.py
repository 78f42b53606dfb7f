"""Image-quality metrics in JAX: PSNR, SSIM, MS-SSIM and LPIPS (AlexNet), batched and jit-compiled.

All metrics take float32 images in [0, 1], NHWC ``(B, H, W, C)`` (or one ``(H, W, C)`` image),
and return one value per image, ``(B,)`` (a scalar for an unbatched image). Each public function
validates shapes in Python, then calls a jit-compiled core, so it also traces under an outer
``jax.jit``/``jax.grad``. Integer (e.g. uint8) inputs raise a ``ValueError``; floating inputs
keep their dtype, so the gradient tests can run in float64 under ``jax.enable_x64``.

Definitions (data range 1 throughout):

* **PSNR** = 10 log10(1 / MSE), MSE the mean of (x - y)^2 over H, W and C (or, with ``mask``,
  over the masked pixels and all channels). Identical images give +inf; an empty mask gives NaN.
* **SSIM**, exactly as ``pytorch_msssim.ssim`` 1.0.0 with ``data_range=1``: 1-D Gaussian window
  of size 11, sigma 1.5 (normalised to sum 1), applied separably (H then W) as a *valid*
  per-channel convolution to x, y, x^2, y^2 and xy, giving mu_x, mu_y, sigma_x^2 = G*x^2 - mu_x^2,
  sigma_y^2, sigma_xy; C1 = 0.01^2, C2 = 0.03^2;
  cs = (2 sigma_xy + C2) / (sigma_x^2 + sigma_y^2 + C2),
  ssim = (2 mu_x mu_y + C1) / (mu_x^2 + mu_y^2 + C1) * cs, averaged over the valid map per
  channel, then over channels. Needs both sides >= 11 px.
* **MS-SSIM**, exactly as ``pytorch_msssim.ms_ssim`` 1.0.0 (Wang et al. 2003): at scales
  j = 1..M the per-channel mean cs_j (scales < M) and, at scale M, the mean ssim_M; between
  scales a 2x2 average pool with zero padding of 1 on both ends of every odd-sized side (the
  zeros count in the mean, torch's ``count_include_pad``);
  ms_ssim = prod_{j<M} relu(cs_j)^w_j * relu(ssim_M)^w_M per channel, then the channel mean,
  with w = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333). Five scales need the smaller side
  >= 161 px (pytorch_msssim's ``> (11 - 1) * 2**4``); smaller inputs raise a ``ValueError``
  naming the size, the minimum and the largest ``scales`` that fits. ``scales=M < 5`` is a
  documented fallback: the first M weights renormalised to sum 1, and sides >= 10 * 2**(M-1) + 1.
* **LPIPS** v0.1, AlexNet trunk, as ``lpips.LPIPS(net="alex", version="0.1")(x, y,
  normalize=True)`` of lpips 0.1.4: inputs mapped to [-1, 1] (2x - 1), lpips' scaling layer, the
  five ReLU taps of torchvision's ``alexnet().features``, channel unit-normalisation (eps 1e-10),
  squared difference, the 1x1 ``lin`` layers, spatial mean, sum over taps (see
  :mod:`jaxcomp.models.lpips`). Weights come from a torch-free file written by
  ``jaxcomp convert lpips``; :class:`LpipsMetric` reports None, with one warning line, when there
  is none, so results say ``lpips: null`` instead of inventing a number. Needs sides >= 31 px.

Parity (tests/test_metrics.py, float32 on CPU): SSIM and MS-SSIM within 1e-4 absolute of
``pytorch_msssim`` (the tests hold 1e-5; measured <= 3e-7) on random and procedural
natural-looking images; LPIPS within 1e-4 absolute and relative of the ``lpips`` package with
the same (random) AlexNet exported through the converter (measured <= 1e-7). The Gaussian window
is pytorch_msssim's float32 window bit for bit (see :data:`GAUSS_WINDOW`). The AlexNet
convolutions use ``Precision.HIGHEST`` so that GPUs' TF32 default does not move the numbers; the
SSIM blur is elementwise float arithmetic.
"""

from __future__ import annotations

import functools
import math
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp.models import lpips as _lp

__all__ = [
    "MS_SSIM_WEIGHTS",
    "GAUSS_WINDOW",
    "LPIPS_DISABLED_WARNING",
    "psnr",
    "ssim",
    "ms_ssim",
    "ms_ssim_max_scales",
    "load_lpips",
    "lpips",
    "LpipsMetric",
]

WIN_SIZE = 11
WIN_SIGMA = 1.5
K1, K2 = 0.01, 0.03
# Wang, Simoncelli & Bovik 2003, as hard-coded in pytorch_msssim (they sum to 1.0001).
MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)

LPIPS_DISABLED_WARNING = (
    "LPIPS disabled: no AlexNet weights; pass --lpips-weights FILE "
    "(make one with `jaxcomp convert lpips`)"
)


def _prepare(x: Any, y: Any, name: str) -> tuple[jax.Array, jax.Array, bool]:
    """Checks a float image pair and batches a single (H, W, C) pair."""
    x = jnp.asarray(x)
    y = jnp.asarray(y)
    dtype = jnp.result_type(x, y)
    if not jnp.issubdtype(dtype, jnp.floating):
        # A uint8 image here is almost surely in [0, 255]: refuse rather than score it wrongly.
        raise ValueError(f"{name}: expected float images in [0, 1], got dtype {dtype}")
    x = x.astype(dtype)
    y = y.astype(dtype)
    if x.shape != y.shape:
        raise ValueError(f"{name}: images differ in shape, {x.shape} vs {y.shape}")
    if x.ndim == 3:
        return x[None], y[None], True
    if x.ndim != 4:
        raise ValueError(f"{name}: expected (B, H, W, C) or (H, W, C) images, got shape {x.shape}")
    return x, y, False


def _unbatch(v: jax.Array, single: bool) -> jax.Array:
    return v[0] if single else v


# ----------------------------------------------------------------------------------------- PSNR


@jax.jit
def _psnr(x: jax.Array, y: jax.Array, mask: jax.Array | None) -> jax.Array:
    se = (x - y) ** 2
    if mask is None:
        mse = jnp.mean(se, axis=(1, 2, 3))
    else:
        m = mask[..., None]
        mse = jnp.sum(se * m, axis=(1, 2, 3)) / (jnp.sum(m, axis=(1, 2, 3)) * x.shape[-1])
    return 10.0 * jnp.log10(1.0 / mse)


def psnr(x: Any, y: Any, mask: Any | None = None) -> jax.Array:
    """Peak signal-to-noise ratio in dB, data range 1.

    Args:
      x: (B, H, W, C) or (H, W, C) float32 images in [0, 1].
      y: same shape as ``x``.
      mask: optional (B, H, W) or (H, W) weights (bool or float, usually 0/1); the MSE is the
        mask-weighted mean over pixels (all channels), e.g. to score only covered pixels.

    Returns:
      (B,) float32 PSNR (a scalar for unbatched input); +inf where the images are identical,
      NaN where the mask is empty.
    """
    x, y, single = _prepare(x, y, "psnr")
    if mask is not None:
        mask = jnp.asarray(mask, x.dtype)
        if single:
            mask = mask[None]
        if mask.shape != x.shape[:3]:
            raise ValueError(f"psnr: mask shape {mask.shape} does not match images {x.shape[:3]}")
    return _unbatch(_psnr(x, y, mask), single)


# ------------------------------------------------------------------------------ SSIM / MS-SSIM


# The 11-tap window exactly as pytorch_msssim's ``_fspecial_gauss_1d(11, 1.5)`` computes it on CPU
# in float32: exp(-(i - 5)^2 / (2 * 1.5^2)) / sum, i = 0..10 (the float32 values, written as the
# decimals of those floats). Recomputing it with numpy's float32 exp gives a window that differs
# by 1-2 ulp and sums to 1 + 6e-8 instead of 1 - 3e-8; on flat image regions, where sigma^2 is
# far below C2, that shifts SSIM by ~1e-5, so the reference's own rounding is kept.
# tests/test_metrics.py checks these bits against pytorch_msssim.
_HALF_WINDOW = (
    0.0010283803567290306,
    0.0075987582094967365,
    0.036000773310661316,
    0.10936068743467331,
    0.21300552785396576,
    0.26601171493530273,
)
GAUSS_WINDOW = np.array(_HALF_WINDOW + _HALF_WINDOW[-2::-1], dtype=np.float32)


def _blur_valid(x: jax.Array) -> jax.Array:
    """Separable Gaussian blur, valid convolution, per channel (H first, then W, as torch).

    Written as 11 shifted multiply-adds per axis rather than a grouped convolution: XLA fuses
    them into one loop, about 40x faster on CPU than ``feature_group_count`` convolutions at
    720p, and exact float32 arithmetic on every backend (no TF32).
    """
    g = [float(v) for v in GAUSS_WINDOW]
    n = len(g)
    ho = x.shape[1] - n + 1
    x = sum(g[k] * x[:, k : k + ho] for k in range(n))
    wo = x.shape[2] - n + 1
    return sum(g[k] * x[:, :, k : k + wo] for k in range(n))


def _ssim_cs(x: jax.Array, y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-channel SSIM and contrast-structure means, (B, C) each (pytorch_msssim._ssim)."""
    c = x.shape[-1]
    # One blur pass over [x, y, x^2, y^2, xy] stacked along channels.
    stats = _blur_valid(jnp.concatenate([x, y, x * x, y * y, x * y], axis=-1))
    mu1, mu2, xx, yy, xy = (stats[..., i * c : (i + 1) * c] for i in range(5))
    c1 = K1**2
    c2 = K2**2
    mu1_sq = mu1 * mu1
    mu2_sq = mu2 * mu2
    mu1_mu2 = mu1 * mu2
    sigma1_sq = xx - mu1_sq
    sigma2_sq = yy - mu2_sq
    sigma12 = xy - mu1_mu2
    cs_map = (2 * sigma12 + c2) / (sigma1_sq + sigma2_sq + c2)
    ssim_map = ((2 * mu1_mu2 + c1) / (mu1_sq + mu2_sq + c1)) * cs_map
    return jnp.mean(ssim_map, axis=(1, 2)), jnp.mean(cs_map, axis=(1, 2))


@jax.jit
def _ssim(x: jax.Array, y: jax.Array) -> jax.Array:
    s, _ = _ssim_cs(x, y)
    return jnp.mean(s, axis=-1)


def _check_min_side(name: str, shape: tuple[int, ...], minimum: int, hint: str = "") -> None:
    h, w = shape[1], shape[2]
    if min(h, w) < minimum:
        raise ValueError(
            f"{name} needs both image sides >= {minimum} px, got {h}x{w} (H x W){hint}"
        )


def ssim(x: Any, y: Any) -> jax.Array:
    """Structural similarity, as ``pytorch_msssim.ssim(X, Y, data_range=1, size_average=False)``.

    Args:
      x: (B, H, W, C) or (H, W, C) float32 images in [0, 1], H, W >= 11.
      y: same shape as ``x``.

    Returns:
      (B,) float32 SSIM, mean over channels (a scalar for unbatched input).

    Raises:
      ValueError: shapes differ or a side is smaller than the 11 px window.
    """
    x, y, single = _prepare(x, y, "ssim")
    _check_min_side("SSIM (Gaussian window 11)", x.shape, WIN_SIZE)
    return _unbatch(_ssim(x, y), single)


def ms_ssim_max_scales(height: int, width: int) -> int:
    """The most MS-SSIM scales an image of this size allows (0 if not even SSIM fits).

    Scale j (1-based) sees sides ceil(s / 2**(j-1)), which must stay >= 11 px: that is
    s >= 10 * 2**(j-1) + 1, pytorch_msssim's ``s > (11 - 1) * 2**(j-1)``.

    Args:
      height: image height in px.
      width: image width in px.

    Returns:
      An int in 0..5.
    """
    s = min(height, width)
    n = 0
    while n < len(MS_SSIM_WEIGHTS) and s > (WIN_SIZE - 1) * 2**n:
        n += 1
    return n


def _avg_pool2(x: jax.Array) -> jax.Array:
    # torch avg_pool2d(kernel_size=2, padding=[H % 2, W % 2]): stride 2, zero padding on both
    # ends of odd sides, zeros included in the mean (count_include_pad=True), floor output size.
    ph, pw = x.shape[1] % 2, x.shape[2] % 2
    s = jax.lax.reduce_window(
        x, 0.0, jax.lax.add, (1, 2, 2, 1), (1, 2, 2, 1), ((0, 0), (ph, ph), (pw, pw), (0, 0))
    )
    return s / 4.0


@functools.partial(jax.jit, static_argnames="weights")
def _ms_ssim(x: jax.Array, y: jax.Array, weights: tuple[float, ...]) -> jax.Array:
    levels = []
    for j in range(len(weights)):
        s, cs = _ssim_cs(x, y)
        if j < len(weights) - 1:
            levels.append(jax.nn.relu(cs))
            x = _avg_pool2(x)
            y = _avg_pool2(y)
    levels.append(jax.nn.relu(s))
    stack = jnp.stack(levels, axis=0)  # (M, B, C)
    w = jnp.asarray(weights, x.dtype)[:, None, None]
    return jnp.mean(jnp.prod(stack**w, axis=0), axis=-1)


def ms_ssim(x: Any, y: Any, *, scales: int = 5) -> jax.Array:
    """Multi-scale SSIM, as ``pytorch_msssim.ms_ssim(X, Y, data_range=1, size_average=False)``.

    Args:
      x: (B, H, W, C) or (H, W, C) float32 images in [0, 1]; with 5 scales both sides >= 161.
      y: same shape as ``x``.
      scales: number of scales M, 1..5. 5 (the default) is the standard metric with the exact
        Wang et al. weights; fewer is a fallback for small images that uses the first M weights
        renormalised to sum 1 (equal to ``pytorch_msssim.ms_ssim(..., weights=those)``), and
        needs sides >= 10 * 2**(M-1) + 1. :func:`ms_ssim_max_scales` gives the largest M.

    Returns:
      (B,) float32 MS-SSIM (a scalar for unbatched input). As in pytorch_msssim, a scale whose
      cs is <= 0 clamps to 0 and zeroes the product; relu(.)^w has no finite slope there, so
      prefer SSIM (or PSNR, LPIPS) as a training loss.

    Raises:
      ValueError: shapes differ, ``scales`` is out of range, or the images are too small for it.
    """
    x, y, single = _prepare(x, y, "ms_ssim")
    n = len(MS_SSIM_WEIGHTS)
    if not 1 <= scales <= n:
        raise ValueError(f"ms_ssim: scales must be in 1..{n}, got {scales}")
    minimum = (WIN_SIZE - 1) * 2 ** (scales - 1) + 1
    fits = ms_ssim_max_scales(x.shape[1], x.shape[2])
    hint = (
        f"; pass scales={fits} for a {fits}-scale fallback" if fits >= 1 else "; too small for SSIM"
    )
    _check_min_side(f"MS-SSIM with {scales} scales", x.shape, minimum, hint)
    if scales == n:
        weights = MS_SSIM_WEIGHTS
    else:
        total = math.fsum(MS_SSIM_WEIGHTS[:scales])
        weights = tuple(w / total for w in MS_SSIM_WEIGHTS[:scales])
    return _unbatch(_ms_ssim(x, y, weights), single)


# ---------------------------------------------------------------------------------------- LPIPS


def load_lpips(path: str | os.PathLike) -> dict[str, dict[str, jax.Array]]:
    """Loads a weights file written by ``jaxcomp convert lpips`` (no torch needed).

    Args:
      path: the ``.npz`` weights file.

    Returns:
      The LPIPS parameter pytree for :func:`lpips`.

    Raises:
      jaxcomp.errors.CheckpointError: the file is missing, unreadable or not LPIPS weights.
    """
    return _lp.params_from_arrays(_lp.load_arrays(path))


@jax.jit
def _lpips(params: Mapping[str, Any], x: jax.Array, y: jax.Array) -> jax.Array:
    # lpips forward(..., normalize=True): [0, 1] -> [-1, 1].
    return _lp.lpips_distance(params, 2.0 * x - 1.0, 2.0 * y - 1.0)


def lpips(params: Mapping[str, Any], x: Any, y: Any) -> jax.Array:
    """LPIPS v0.1 (AlexNet) perceptual distance; lower is more similar.

    Args:
      params: from :func:`load_lpips`.
      x: (B, H, W, 3) or (H, W, 3) float32 images in [0, 1], H, W >= 31.
      y: same shape as ``x``.

    Returns:
      (B,) float32 distances (a scalar for unbatched input).

    Raises:
      ValueError: shapes differ, there are not 3 channels, or a side is below 31 px.
    """
    x, y, single = _prepare(x, y, "lpips")
    if x.shape[-1] != 3:
        raise ValueError(f"lpips: expected RGB images (3 channels), got shape {x.shape}")
    _check_min_side("LPIPS (AlexNet)", x.shape, _lp.MIN_SIZE)
    return _unbatch(_lpips(params, x, y), single)


@dataclass(frozen=True, eq=False)
class LpipsMetric:
    """LPIPS with its weights bound, for evaluation code.

    Attributes:
      params: the parameter pytree from :func:`load_lpips`.
      path: the weights file it came from.
    """

    params: Mapping[str, Any]
    path: str

    @classmethod
    def from_file(cls, path: str | os.PathLike | None) -> LpipsMetric | None:
        """Loads the metric, or returns None (after one warning line on stderr) without weights.

        Args:
          path: a weights file from ``jaxcomp convert lpips``, or None when the user gave none.

        Returns:
          The metric, or None when ``path`` is None: report ``lpips: null`` then, never a number.

        Raises:
          jaxcomp.errors.CheckpointError: ``path`` is given but missing or invalid.
        """
        if path is None:
            print(LPIPS_DISABLED_WARNING, file=sys.stderr)
            return None
        return cls(params=load_lpips(path), path=os.fspath(path))

    def __call__(self, x: Any, y: Any) -> jax.Array:
        """See :func:`lpips`: (B, H, W, 3) images in [0, 1] -> (B,) distances."""
        return lpips(self.params, x, y)
