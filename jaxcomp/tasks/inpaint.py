"""Training the learned hole filler on the project's own renders (``jaxcomp train inpaint``).

A training pair is what the graph gives the network at run time: frame I_t lifted with its
sensor depth and rendered by :func:`jaxcomp.pipeline.compensate` at the recorded pose of frame
t + k (:class:`~jaxcomp.pipeline.PoseTarget`, ``hole_fill="none"``, the default
:class:`~jaxcomp.fill.DepthFill`, gamma = the graph's default 1e-5 unless ``gamma`` is given),
its hole mask (and its expected depth for a model with ``depth_input``), and the recorded
I_{t+k} as the target, for every source frame t (every ``stride``-th) and delay k in ``delays``
with t + k inside the sequence. The network sees I_t and the raw render exactly as
:func:`jaxcomp.pipeline.net_fill` passes them (RGB in [0, 1]); its output and the target are in
[0, 1].

* **Cached or on the fly.** With gamma fixed the renders do not change during training: they
  are rendered once, before the first step (all delays of a source frame in one call; float16
  colour and bool holes, 0.40 MB a pair at 320x180, 0.52 MB with the float16 depth of a
  ``depth_input`` model), and each step gathers its rows. With ``learn_gamma`` the render is a
  function of the trained log gamma, so each step renders its rows inside the jitted step
  (vmapped ``compensate``) and the loss's gradient reaches log gamma through the rasterizer.
  Measured on this project's 2-core CPU at 320x180 (``small``, batch 16, float32, with other
  jobs on the machine, load ~4.5): one render (``compensate``, one pose) takes 13 ms, a
  training step on cached renders 0.97 s, a step rendering its 16 rows (forward and backward
  through the rasterizer) 2.7 s; so the cache makes a fixed-gamma run ~2.8x faster.
* **Losses** (:func:`image_loss`): ``l1``, the mean absolute error (the reference's, which
  scales the target to [-1, 1]: twice this); ``ms-ssim``, 1 - MS-SSIM
  (:func:`jaxcomp.metrics.ms_ssim`, 5 scales when the short side is >= 161 px as at 180 px,
  else the documented fallback, the most scales that fit); ``l1+ms-ssim`` their sum. MS-SSIM is
  differentiable wherever every scale's mean contrast-structure term is > 0, which holds for a
  prediction not anti-correlated with its target (measured: finite from the first steps of a
  random ``small`` network on, on the synthetic drives); a step where it fails has a NaN
  gradient and is skipped (``optax.apply_if_finite``: no update, the optimiser state kept; the
  step's logged ``grad_norm`` is NaN), and :data:`MAX_SKIPPED` such steps in a row stop the
  run (the next loss is then NaN).
* **Region.** ``whole``: the loss of the network's raw output on every pixel (the
  reference's). ``holes``: the loss of what the graph shows, the composite
  (:func:`jaxcomp.models.inpaint.composite`, with ``refine_band``): L1 averaged over the pixels
  the network touches (holes and band), MS-SSIM of the whole composite (whose gradient reaches
  those pixels only).
* **Optimiser.** Adam at ``lr`` 5e-4 with L2 weight decay 1e-5 added to the gradient (torch's
  ``Adam(weight_decay=...)``, the reference's), constant; ``freeze_encoder`` gives the encoder
  (torchvision's ResNet-18 part) zero updates, its BatchNorm statistics still track the data
  (as a torch module in ``train()`` with frozen weights); ``mask_stem`` is outside the encoder
  and trains. The learned log gamma takes its own Adam at ``gamma_lr`` (a log parameter: steps
  of a few percent).
* **Model state.** BatchNorm's running statistics are the fit's model state
  (:func:`jaxcomp.training.fit` ``init_model_state``); the loop is ``fit`` (checkpoints,
  resume, ``metrics.jsonl``, progress bar, data mesh).

The workdir is an inpaint checkpoint (:func:`jaxcomp.models.inpaint.load_inpaint_model`):
``config.json`` is ``{"kind": "inpaint", "model": InpaintConfig fields (float32),
"pipeline": {"gamma", "learn_gamma", "refine_band", "image_size", "depth", "step"}, "source":
{"init"}, "train": {...}}``, with ``pipeline.gamma`` the gamma the renders used (the learned
value once the run ends). The parameters are the flax ``params`` (with ``learn_gamma``,
``{"inpaint": flax params, "log_gamma": ()}``), the model state ``{"batch_stats"}``;
:func:`load_inpainter` reads all of it. At the end ``WORKDIR/curve.png`` plots the loss (and
gamma) against the step.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxcomp import camera, interrupts, metrics, pipeline
from jaxcomp._io import atomic_write_bytes, check_output, write_json
from jaxcomp._progress import tqdm
from jaxcomp.checkpoint import CONFIG_NAME, save_checkpoint
from jaxcomp.data import load_sequence, resolve_sequences
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import CheckpointError, ConfigError, JaxcompError, SequenceError
from jaxcomp.graph import inpainter_path, resolve_gamma

# The loaded filler is the model's (jaxcomp.models.inpaint); re-exported for training's users.
from jaxcomp.models.inpaint import (
    Inpainter,
    apply_inpaint,
    band_weights,
    composite,
    init_inpaint_params,
    load_inpaint_model,
    load_inpainter,
    variant_config,
)
from jaxcomp.training import check_resume, data_digests, fit, start_afresh

__all__ = ["InpaintTrainConfig", "Inpainter", "PairSet", "LOSSES", "REGIONS", "CONFIGS",
           "CURVE_NAME", "MAX_SKIPPED", "load_frames", "check_delays", "render_config",
           "prepare_pairs", "render_pairs", "batch_rows", "make_batch", "loss_scales",
           "image_loss", "make_loss", "make_optimizer", "load_inpainter", "plot_curve",
           "train_inpaint"]

LOSSES = ("l1", "ms-ssim", "l1+ms-ssim")
REGIONS = ("whole", "holes")
# The named variants of jaxcomp.models.inpaint.VARIANTS (spelled out so that the command line's
# --help does not import flax; a test holds them equal).
CONFIGS = ("small", "resnet18", "tiny")
DEFAULT_CONFIG = "small"
CURVE_NAME = "curve.png"
MAX_SKIPPED = 10  # consecutive steps with a non-finite gradient skipped before the run stops


@dataclasses.dataclass(frozen=True)
class InpaintTrainConfig:
    """Settings of ``jaxcomp train inpaint``.

    Attributes:
      data: sequence directories (or folders of them), with depth for every frame.
      delays: offsets k [frames] of the training pairs (frame t rendered at the pose of t + k).
      config: the network, a named config of :mod:`jaxcomp.models.inpaint` ("small",
        "resnet18", "tiny"); None: ``init``'s, or "small" without ``init``.
      depth_input: the network also takes the render's expected depth (5th channel).
      refine: the network refines push-pull's fill with a confidence blend
        (:class:`jaxcomp.models.inpaint.InpaintConfig`'s ``refine``).
      augment: randomise each pair's appearance in the step (:func:`augment_pairs`: colour,
        brightness, contrast, gamma, white balance, saturation, channel order, blur and
        sensor noise), the same draw on the frame, its render and the target, so that the
        network learns to move pixels, not the training world's palette.
      loss: "l1", "ms-ssim" or "l1+ms-ssim".
      loss_region: "whole" (the raw output, every pixel) or "holes" (the composite: the pixels
        the network fills).
      gamma: the renders' blending temperature; None: the graph's default (1e-5). With
        ``learn_gamma``, the starting value.
      learn_gamma: train the renderer's log gamma with the network, through the same loss
        (renders then made in each step).
      gamma_lr: Adam learning rate of log gamma.
      init: an inpaint checkpoint to start from (``jaxcomp convert resnet18``'s, or a workdir),
        or "shipped": the package's own weights, to finetune them on a user's sequences.
      freeze_encoder: the encoder gets no updates (needs ``init``).
      refine_band: the composite's blended ring around the holes [px] (the loss over
        ``holes`` sees it; recorded for the graph).
      bf16: bfloat16 compute (parameters and statistics stay float32).
      size: (width, height) to train at (frames, depth and K resized); None: the sequences'.
      steps, batch: optimizer steps; pairs per step.
      lr: Adam learning rate of the network (constant, the reference's 5e-4).
      weight_decay: L2 weight decay added to the network's gradient (the reference's 1e-5).
      stride: use every stride-th source frame.
      ckpt_every, log_every: periods in steps.
      seed: batch and initialisation seed.
    """

    data: tuple[str, ...] = setting(kind="str", sequence=True)
    delays: tuple[int, ...] = setting((1, 3, 5, 7), ge=1, sequence=True)
    config: str | None = setting(None, choices=CONFIGS)
    depth_input: bool = False
    refine: bool = False
    augment: bool = False
    loss: str = setting("l1", choices=LOSSES)
    loss_region: str = setting("whole", choices=REGIONS)
    gamma: float | None = setting(None, gt=0.0)
    learn_gamma: bool = False
    gamma_lr: float = setting(0.05, gt=0.0)
    init: str | None = setting(None, kind="str")
    freeze_encoder: bool = False
    refine_band: int = setting(0, ge=0, le=64)
    bf16: bool = False
    size: tuple[int, int] | None = None
    steps: int = setting(2000, ge=1)
    batch: int = setting(16, ge=1)
    lr: float = setting(5e-4, gt=0.0)
    weight_decay: float = setting(1e-5, ge=0.0)
    stride: int = setting(1, ge=1)
    ckpt_every: int = setting(200, ge=1)
    log_every: int = setting(10, ge=1)
    seed: int = setting(0, ge=0, le=2**32 - 1)

    def __post_init__(self):
        if isinstance(self.data, str | os.PathLike):
            object.__setattr__(self, "data", (os.fspath(self.data),))
        object.__setattr__(self, "data", tuple(os.fspath(d) for d in self.data))
        object.__setattr__(self, "delays", tuple(sorted({int(k) for k in self.delays})))
        if isinstance(self.init, os.PathLike):
            object.__setattr__(self, "init", os.fspath(self.init))
        check_fields(self, prefix="train inpaint: ")
        for name in ("depth_input", "refine", "augment", "learn_gamma", "freeze_encoder",
                     "bf16"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"train inpaint: {name} must be true or false, got "
                                  f"{getattr(self, name)!r}")
        if not self.data or not all(self.data):
            raise ConfigError("train inpaint: data must name at least one sequence")
        if self.init == "":
            raise ConfigError("train inpaint: init must be a checkpoint path, got ''")
        if self.freeze_encoder and self.init is None:
            raise ConfigError("train inpaint: --freeze-encoder needs --init CKPT (freezing a "
                              "random encoder is meaningless)")
        if self.size is not None:
            size = tuple(int(x) for x in self.size)
            if len(size) != 2 or min(size) < 16:
                raise ConfigError(f"train inpaint: size must be (width, height) >= 16 px, got "
                                  f"{self.size}")
            object.__setattr__(self, "size", size)
        for name in ("steps", "batch", "stride", "ckpt_every", "log_every", "seed",
                     "refine_band"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("lr", "weight_decay", "gamma_lr"):
            object.__setattr__(self, name, float(getattr(self, name)))


# ----------------------------------------------------------------------------------- the data
def load_frames(seq, size: tuple[int, int] | None, need_depth: bool = True):
    """Every frame of a sequence at the working size.

    Args:
      seq: a :class:`jaxcomp.data.Sequence`.
      size: (width, height) to resize to (colour: area; depth: nearest, so that no depth is
        mixed across an edge), or None for the sequence's own.
      need_depth: decode the depth images too (every frame must have one).

    Returns:
      (rgb (N, H, W, 3) uint8, depth (N, H, W) float32 metres or None, K (3, 3) float32 of
      the working size).

    Raises:
      SequenceError: a frame without a depth image (when ``need_depth``), or one that cannot
        be decoded.
    """

    h0, w0 = seq.meta.height, seq.meta.width
    w, h = size if size is not None else (w0, h0)
    K = np.asarray(seq.meta.K, np.float64)
    if (w, h) != (w0, h0):
        K = np.asarray(camera.resize_intrinsics(K, (h0, w0), (h, w)), np.float64)
    rgb = np.empty((len(seq), h, w, 3), np.uint8)
    depth = np.empty((len(seq), h, w), np.float32) if need_depth else None
    for i in range(len(seq)):
        interrupts.checkpoint("work")  # Ctrl-C while loading: stop here (nothing written)
        im = seq.rgb(i)
        rgb[i] = im if (w, h) == (w0, h0) else cv2.resize(im, (w, h),
                                                           interpolation=cv2.INTER_AREA)
        if need_depth:
            d = seq.depth(i)
            if d is None:
                raise SequenceError(f"{seq.path}: frame {i} has no depth image; the training "
                                    "renders lift frames with the sensor depth")
            depth[i] = d if (w, h) == (w0, h0) else cv2.resize(
                d, (w, h), interpolation=cv2.INTER_NEAREST)
    return rgb, depth, K.astype(np.float32)


def check_delays(seq, delays) -> None:
    """Refuses a delay that runs past the end of a sequence.

    Raises:
      SequenceError: one line naming the sequence, its length and the delay.
    """
    k = max(delays)
    if k >= len(seq):
        raise SequenceError(f"{seq.path}: {len(seq)} frames, too short for a delay of {k} "
                            f"frames (needs at least {k + 1})")


@dataclasses.dataclass(eq=False)
class PairSet:
    """Every training pair of a run, preloaded (:func:`prepare_pairs`).

    Frames are stored once (all sequences concatenated); a pair names its source and target
    frame.

    Attributes:
      rgb: (N, H, W, 3) uint8 every frame.
      depth: (N, H, W) float32 sensor depth [m], or None once the renders are cached.
      poses: (N, 4, 4) float32 camera-to-world poses.
      K: (S, 3, 3) float32 per-sequence intrinsics (of the working size).
      src, dst, seq, delay: (P,) int32 per pair: source frame, target frame (indices into the
        frames), sequence, k.
      renders: (P, H, W, 3) float16 cached raw renders, or None (rendered in the step).
      holes: (P, H, W) bool cached hole masks, or None.
      render_depth: (P, H, W) float16 cached expected depth (models with depth input), or None.
      names: the sequences' names; height, width: the working size.
    """

    rgb: np.ndarray
    depth: np.ndarray | None
    poses: np.ndarray
    K: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    seq: np.ndarray
    delay: np.ndarray
    renders: np.ndarray | None
    holes: np.ndarray | None
    render_depth: np.ndarray | None
    names: list[str]
    height: int
    width: int

    def __len__(self) -> int:
        return len(self.src)


def render_config(height: int, width: int):
    """The graph's settings of a training render: the defaults, holes left open."""

    return pipeline.PipelineConfig(height=height, width=width, hole_fill="none")


def prepare_pairs(config: InpaintTrainConfig, depth_input: bool = False,
                  cache: bool = True, progress: bool = True) -> PairSet:
    """Loads and checks every sequence, lists the pairs and (``cache``) renders them.

    Args:
      config: the settings (data, delays, size, stride, gamma).
      depth_input: keep the renders' expected depth (a model with ``depth_input``).
      cache: render every pair now (fixed gamma); False keeps the depth for the step.
      progress: tqdm bars.

    Returns:
      The PairSet.

    Raises:
      SequenceError: a path without sequences, a sequence too short for a delay, a frame
        without depth; sequences of different sizes without ``size``.
    """

    seqs = [load_sequence(p) for p in resolve_sequences(config.data)]
    for s in seqs:  # every refusal before anything is decoded
        check_delays(s, config.delays)
        if not s.has_depth:
            missing = next(i for i in range(len(s)) if s.depth_path(i) is None)
            raise SequenceError(f"{s.path}: frame {missing} has no depth image; the training "
                                "renders lift frames with the sensor depth")
    sizes = {config.size or (s.meta.width, s.meta.height) for s in seqs}
    if len(sizes) > 1:
        shown = ", ".join(f"{w}x{h}" for w, h in sorted(sizes))
        raise SequenceError(f"train inpaint: sequences of different sizes ({shown}); give "
                            "--size WxH")
    (width, height), = sizes
    rgbs, depths, poses, Ks = [], [], [], []
    src, dst, sid, delay = [], [], [], []
    offset = 0
    for i, s in enumerate(tqdm(seqs, desc="load sequences", unit="seq", disable=not progress)):
        rgb, depth, K = load_frames(s, config.size)
        rgbs.append(rgb)
        depths.append(depth)
        poses.append(np.asarray(s.poses, np.float32))
        Ks.append(K)
        for t in range(0, len(s), config.stride):
            for k in config.delays:
                if t + k < len(s):
                    src.append(offset + t)
                    dst.append(offset + t + k)
                    sid.append(i)
                    delay.append(k)
        offset += len(s)
    i32 = lambda v: np.asarray(v, np.int32)  # noqa: E731
    pairs = PairSet(rgb=np.concatenate(rgbs), depth=np.concatenate(depths),
                    poses=np.concatenate(poses), K=np.stack(Ks), src=i32(src), dst=i32(dst),
                    seq=i32(sid), delay=i32(delay), renders=None, holes=None,
                    render_depth=None, names=[s.meta.name for s in seqs], height=height,
                    width=width)
    if cache:
        render_pairs(pairs, config.gamma, depth_input, progress)
    return pairs


def render_pairs(pairs: PairSet, gamma: float | None, depth_input: bool = False,
                 progress: bool = True) -> None:
    """Renders every pair once (in place: fills ``renders``, ``holes``, ``render_depth`` and
    drops the frames' depth, no longer needed).

    All delays of a source frame go through one ``compensate`` call, padded to the most
    delays a frame has (the pose repeated) so that it compiles once.
    """

    params = pipeline.default_params(resolve_gamma(gamma)[0])
    pcfg = render_config(pairs.height, pairs.width)
    n, h, w = len(pairs), pairs.height, pairs.width
    renders = np.empty((n, h, w, 3), np.float16)
    holes = np.empty((n, h, w), bool)
    rdepth = np.empty((n, h, w), np.float16) if depth_input else None
    order = np.argsort(pairs.src, kind="stable")
    groups = np.split(order, np.flatnonzero(np.diff(pairs.src[order])) + 1)
    width_f = max(len(g) for g in groups)
    for j, g in enumerate(tqdm(groups, desc="render pairs", unit="frame",
                               disable=not progress)):
        if j == 0:
            interrupts.point("compile")  # the first render compiles compensate
        else:
            interrupts.checkpoint("work")
        t = int(pairs.src[g[0]])
        target = pairs.poses[pairs.dst[np.concatenate([g, np.repeat(g[-1:], width_f - len(g))])]]
        out, info = pipeline.compensate(params, pcfg, pairs.rgb[t], pairs.depth[t],
                                        pairs.K[pairs.seq[g[0]]], pairs.poses[t],
                                        pipeline.PoseTarget(jnp.asarray(target)),
                                        return_info=True)
        renders[g] = np.asarray(out.images[:len(g)], np.float16)
        holes[g] = np.asarray(out.holes[:len(g)])
        if rdepth is not None:
            rdepth[g] = np.asarray(info.depth[:len(g)], np.float16)
    pairs.renders, pairs.holes, pairs.render_depth = renders, holes, rdepth
    pairs.depth = None


def batch_rows(n_pairs: int, step: int, batch: int, seed: int) -> np.ndarray:
    """The pair indices of a step: drawn without replacement within the batch, a pure function
    of (seed, step), so that a resumed run sees the batches an uninterrupted one does."""
    rng = np.random.default_rng([seed, step])
    return rng.choice(n_pairs, size=batch, replace=batch > n_pairs)


def make_batch(pairs: PairSet, idx: np.ndarray) -> dict:
    """The batch dict of pairs ``idx``: frame and target (uint8), and either the cached
    render, holes (and depth) or what the step renders from (depth, K, poses)."""
    b = {"frame": pairs.rgb[pairs.src[idx]], "target": pairs.rgb[pairs.dst[idx]]}
    if pairs.renders is not None:
        b["render"] = pairs.renders[idx]
        b["holes"] = pairs.holes[idx]
        if pairs.render_depth is not None:
            b["render_depth"] = pairs.render_depth[idx]
    else:
        b["depth"] = pairs.depth[pairs.src[idx]]
        b["K"] = pairs.K[pairs.seq[idx]]
        b["pose"] = pairs.poses[pairs.src[idx]]
        b["target_pose"] = pairs.poses[pairs.dst[idx]]
    return b


# ------------------------------------------------------------------------------- the loss
def loss_scales(height: int, width: int) -> int:
    """MS-SSIM scales of the loss: 5, or the documented fallback for small images (the most
    that fit, :func:`jaxcomp.metrics.ms_ssim_max_scales`).

    Raises:
      ConfigError: the images are too small for SSIM (a side < 11 px).
    """

    fits = metrics.ms_ssim_max_scales(height, width)
    if fits < 1:
        raise ConfigError(f"train inpaint: {width}x{height} images are too small for the "
                          "MS-SSIM loss (both sides must be >= 11 px)")
    return fits


def image_loss(pred, target, weight, loss: str, scales: int):
    """The loss of predictions against targets.

    Args:
      pred: float32 (B, H, W, 3) in [0, 1].
      target: float32 (B, H, W, 3) in [0, 1].
      weight: None (every pixel) or bool (B, H, W), the pixels of the L1 term.
      loss: "l1", "ms-ssim" or "l1+ms-ssim".
      scales: MS-SSIM scales (:func:`loss_scales`).

    Returns:
      (scalar loss, {"l1", "ms_ssim"}: the terms computed, batch means).
    """

    terms = {}
    total = 0.0
    if "l1" in loss.split("+"):
        err = jnp.abs(pred - target)
        if weight is None:
            l1 = jnp.mean(err)
        else:
            m = weight.astype(jnp.float32)[..., None]
            # The batch's touched pixels together: a row with few holes counts by its pixels.
            l1 = jnp.sum(err * m) / jnp.maximum(3.0 * jnp.sum(m), 1.0)
        terms["l1"] = l1
        total = total + l1
    if "ms-ssim" in loss.split("+"):
        ms = jnp.mean(metrics.ms_ssim(pred, target, scales=scales))
        terms["ms_ssim"] = ms
        total = total + (1.0 - ms)
    return total, terms


def _render_rows(log_gamma, pcfg, batch, depth_input: bool):
    """Renders a batch's rows in the step (``learn_gamma``): the raw render, holes and depth
    of each row's frame at its target pose, as a function of log gamma."""

    params = {**pipeline.default_params(), "log_gamma": log_gamma}

    def one(rgb, depth, K, pose, target_pose):
        target = pipeline.PoseTarget(target_pose[None])
        if not depth_input:  # no depth accumulated: a smaller graph to compile and run
            out = pipeline.compensate(params, pcfg, rgb, depth, K, pose, target)
            return out.images[0], out.holes[0], None
        out, info = pipeline.compensate(params, pcfg, rgb, depth, K, pose, target,
                                        return_info=True)
        return out.images[0], out.holes[0], info.depth[0]

    return jax.vmap(one)(batch["frame"], batch["depth"], batch["K"], batch["pose"],
                         batch["target_pose"])


def _blur(x: jax.Array, sigma: jax.Array) -> jax.Array:
    """Separable 5-tap Gaussian blur of (H, W, C) with a traced sigma [px] (0: identity)."""
    taps = jnp.arange(-2.0, 3.0)
    k = jnp.exp(-0.5 * (taps / jnp.maximum(sigma, 1e-3)) ** 2)
    k = jnp.where(sigma > 1e-3, k, (taps == 0).astype(k.dtype))
    k = k / jnp.sum(k)
    pad = jnp.pad(x, ((2, 2), (2, 2), (0, 0)), mode="edge")
    y = sum(k[i] * pad[:, i:i + x.shape[1]] for i in range(5))
    return sum(k[i] * y[i:i + x.shape[0]] for i in range(5))


def augment_pairs(rng: jax.Array, frame: jax.Array, render: jax.Array, holes: jax.Array,
                  target: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One random appearance per pair, applied alike to its frame, render and target.

    Per row: brightness x [0.6, 1.5], contrast x [0.6, 1.4] about the image mean, gamma
    exp(U(-0.4, 0.4)), white balance x [0.8, 1.25] per channel, saturation x [0.4, 1.5], the
    channels permuted with probability 0.3 (no world keeps green plants), a Gaussian blur of
    sigma U(0, 1.2) px with probability 0.5 (the render blurred within its covered pixels, by
    normalised convolution, so that no hole colour leaks in), and Gaussian sensor noise of
    sigma U(0, 0.03) drawn independently for each image. Colour maps are per pixel, so the
    render of the changed frame is the changed render (exactly for the affine ones; gamma
    and the clip commute with the blend up to the blend's own smoothing).

    Args:
      rng: a PRNG key.
      frame, render, target: float32 (B, H, W, 3) in [0, 1].
      holes: bool (B, H, W) the render's holes.

    Returns:
      (frame, render, target), float32 (B, H, W, 3) in [0, 1].
    """
    b = frame.shape[0]
    ks = jax.random.split(rng, 12)
    u = lambda k, lo, hi, shape=(b,): jax.random.uniform(k, shape, minval=lo, maxval=hi)  # noqa: E731
    bright, contrast = u(ks[0], 0.6, 1.5), u(ks[1], 0.6, 1.4)
    gamma = jnp.exp(u(ks[2], -0.4, 0.4))
    wb = u(ks[3], 0.8, 1.25, (b, 3))
    sat = u(ks[4], 0.4, 1.5)
    perm = jax.vmap(lambda k: jax.random.permutation(k, 3))(jax.random.split(ks[5], b))
    perm = jnp.where(u(ks[6], 0, 1)[:, None] < 0.3, perm, jnp.arange(3))
    sigma = jnp.where(u(ks[7], 0, 1) < 0.5, u(ks[8], 0.0, 1.2), 0.0)
    noise = u(ks[9], 0.0, 0.03)
    valid = (~holes).astype(jnp.float32)[..., None]

    def one(i, k):
        # The contrast pivot: the frame's mean colour, mapped like the pixels (one per pair).
        pivot = jnp.take(jnp.mean(frame[i], axis=(0, 1)), perm[i]) * wb[i]

        def colour(x):
            x = jnp.take(x, perm[i], axis=-1) * wb[i]
            grey = jnp.mean(x, axis=-1, keepdims=True)
            x = grey + sat[i] * (x - grey)
            x = pivot + contrast[i] * (x - pivot)
            return jnp.clip(bright[i] * x, 0.0, 1.0) ** gamma[i]

        kf, kr, kt = jax.random.split(k, 3)
        f = _blur(colour(frame[i]), sigma[i])
        t = _blur(colour(target[i]), sigma[i])
        v = valid[i]
        r = colour(render[i]) * v
        r = jnp.where(v > 0, _blur(r, sigma[i]) / jnp.maximum(_blur(v, sigma[i]), 1e-3), r)
        add = lambda x, kk: jnp.clip(x + noise[i] * jax.random.normal(kk, x.shape), 0.0, 1.0)  # noqa: E731
        return add(f, kf), add(r, kr), add(t, kt)

    return jax.vmap(one)(jnp.arange(b), jax.random.split(ks[10], b))


def make_loss(config: InpaintTrainConfig, model, height: int, width: int):
    """``loss_fn(params, model_state, batch, rng) -> (loss, (metrics, new_state))`` for
    :func:`jaxcomp.training.fit` (the model-state form).

    Args:
      config: the settings (loss, loss_region, refine_band, learn_gamma, freeze_encoder).
      model: the InpaintConfig the network computes with (its dtype the compute dtype).
      height, width: the image size.

    Returns:
      The loss function; ``params`` is the flax params tree, or ``{"inpaint", "log_gamma"}``
      with ``learn_gamma``; ``model_state`` is ``{"batch_stats"}``; metrics: the loss terms,
      the batch's hole fraction, and gamma with ``learn_gamma``.
    """

    scales = loss_scales(height, width) if "ms-ssim" in config.loss else 0
    pcfg = render_config(height, width)
    band = config.refine_band

    def loss_fn(params, model_state, batch, rng):
        if config.learn_gamma:
            net = params["inpaint"]
            render, holes, rdepth = _render_rows(params["log_gamma"], pcfg, batch,
                                                 model.depth_input)
        else:
            net = params
            render = batch["render"].astype(jnp.float32)
            holes = batch["holes"]
            rdepth = batch["render_depth"].astype(jnp.float32) if model.depth_input else None
        if config.freeze_encoder:
            net = {**net, "encoder": jax.lax.stop_gradient(net["encoder"])}
        frame = batch["frame"].astype(jnp.float32) / 255.0
        target = batch["target"].astype(jnp.float32) / 255.0
        if config.augment:
            frame, render, target = augment_pairs(rng, frame, render, holes, target)
        variables = {"params": net, "batch_stats": model_state["batch_stats"]}
        out, aux = apply_inpaint(variables, model, frame, render, holes, rdepth, train=True)
        if config.loss_region == "whole":
            loss, terms = image_loss(out, target, None, config.loss, scales)
        else:
            shown = composite(render, out, holes, band)
            touched = holes if band == 0 else band_weights(holes, band) > 0
            loss, terms = image_loss(shown, target, touched, config.loss, scales)
        metrics = {**terms, "holes": jnp.mean(holes.astype(jnp.float32))}
        if model.refine:  # how much of the network's own image the holes take
            m = holes.astype(jnp.float32)
            metrics["blend"] = jnp.sum(aux["blend"] * m) / jnp.maximum(jnp.sum(m), 1.0)
        if config.learn_gamma:
            metrics["gamma"] = jnp.exp(params["log_gamma"])
        return loss, (metrics, {"batch_stats": aux["batch_stats"]})

    return loss_fn


def make_optimizer(config: InpaintTrainConfig, params):
    """Adam with L2 weight decay for the network (the encoder zeroed when frozen), Adam at
    ``gamma_lr`` for log gamma; a step with a non-finite gradient (MS-SSIM at a scale whose
    contrast-structure term is <= 0) is skipped, up to :data:`MAX_SKIPPED` in a row.

    Args:
      config: the settings.
      params: the parameter tree (for the labels).

    Returns:
      An optax GradientTransformation.
    """

    net_tx = optax.chain(optax.add_decayed_weights(config.weight_decay),
                         optax.adam(config.lr))
    net_params = params["inpaint"] if config.learn_gamma else params
    if config.freeze_encoder:
        labels = {k: ("frozen" if k == "encoder" else "train") for k in net_params}
        net_tx = optax.multi_transform({"train": net_tx, "frozen": optax.set_to_zero()}, labels)
    tx = net_tx
    if config.learn_gamma:
        tx = optax.multi_transform({"net": net_tx, "gamma": optax.adam(config.gamma_lr)},
                                   {"inpaint": "net", "log_gamma": "gamma"})
    return optax.apply_if_finite(tx, MAX_SKIPPED)


# ----------------------------------------------------------------------- the trained filler
def export_inpainter(workdir: str | os.PathLike, out: str | os.PathLike,
                     source: dict | None = None) -> Path:
    """Writes a training workdir's latest state as a standalone inpaint checkpoint.

    The result (``config.json`` + orbax ``params``: the flax variables ``{"params",
    "batch_stats"}``, no optimizer state) loads with :func:`load_inpainter` like the workdir:
    same model, gamma (a joint run's learned value, fixed), refine band, training size and
    step. This is how the package's shipped weights are made (``eval/ship_inpainter.py``).

    Args:
      workdir: a ``jaxcomp train inpaint`` workdir.
      out: the checkpoint directory to write (replaced atomically when it exists).
      source: JSON-able facts recorded under ``"source"`` (commit, command, results file).

    Returns:
      ``out``.

    Raises:
      CheckpointError: ``workdir`` is not an inpaint workdir (one line).
    """

    inp = load_inpainter(workdir)
    pipe = {"gamma": inp.gamma, "learn_gamma": False, "refine_band": inp.refine_band,
            "image_size": list(inp.image_size) if inp.image_size else None, "step": inp.step}
    model = dataclasses.replace(inp.model, dtype="float32")  # stored and served in float32
    return save_checkpoint(out, inp.variables, {
        "kind": "inpaint", "model": model.to_dict(), "pipeline": pipe,
        "source": {"workdir": os.fspath(workdir), **(source or {})}})


def plot_curve(metrics_path: Path, out_png: Path) -> None:
    """curve.png: the training loss against the step (and gamma, when it was learned)."""
    # local: start-up time (matplotlib: `jaxcomp train inpaint --help` imports this)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: start-up time (as matplotlib above)

    rows = [json.loads(x) for x in metrics_path.read_text().splitlines() if x.strip()]
    steps = [r["step"] for r in rows]
    with_gamma = "gamma" in rows[0]
    fig, axes = plt.subplots(1, 2 if with_gamma else 1, figsize=(10 if with_gamma else 6, 3.4),
                             squeeze=False)
    ax = axes[0, 0]
    ax.plot(steps, [r["loss"] for r in rows])
    ax.set_title("training loss")
    ax.set_xlabel("step")
    ax.set_yscale("log")
    if with_gamma:
        axes[0, 1].plot(steps, [r["gamma"] for r in rows])
        axes[0, 1].set_title("gamma")
        axes[0, 1].set_xlabel("step")
        axes[0, 1].set_yscale("log")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(out_png, buf.getvalue())


def _model_config(config: InpaintTrainConfig):
    """(float32 InpaintConfig, init variables or None) of a run."""

    if config.init is None:
        return variant_config(config.config or DEFAULT_CONFIG, depth_input=config.depth_input,
                              refine=config.refine), None

    # "shipped": the package's own weights, to finetune on the user's data.
    init = inpainter_path(config.init, what="--init")
    if init is None or not init.exists():
        raise CheckpointError(f"{config.init}: --init checkpoint not found")
    variables, model = load_inpaint_model(init)
    model = model.replace(dtype="float32")
    if config.config is not None:
        named = variant_config(config.config, depth_input=model.depth_input,
                               refine=model.refine)
        if named != model:
            raise ConfigError(f"train inpaint: --init {config.init} is not a {config.config} "
                              "model (leave --config out to train the init's)")
    if config.refine != model.refine:
        raise ConfigError(f"train inpaint: --init {config.init} is "
                          f"{'a' if model.refine else 'not a'} refine model; "
                          f"{'give' if model.refine else 'leave out'} --refine")
    if config.depth_input and not model.depth_input:
        raise ConfigError(f"train inpaint: --init {config.init} takes no depth input (convert "
                          "it with --depth-input)")
    return model, variables


OUTPUTS = (CURVE_NAME,)  # what a run adds to its workdir besides fit's
# Keys of config.json the run itself updates after training (not compared on resume).
RESUME_IGNORE = ("pipeline.gamma", "pipeline.step")


def _init_source(init: str | None) -> str | None:
    """config.json's ``source.init``: the init checkpoint's absolute path ("shipped": the
    package's, wherever the command runs)."""
    path = inpainter_path(init, what="--init") if init is not None else None
    return None if path is None else str(Path(path).resolve())


def train_inpaint(config: InpaintTrainConfig, out: str | os.PathLike, *,
                  progress: bool = True, force_new: bool = False, argv=None):
    """Trains the inpainter on the sequences' renders; resumes ``out`` if it holds a run of
    the same settings (:func:`jaxcomp.training.check_resume`: the data compared by content,
    before any render).

    Writes ``out/config.json``, ``checkpoints/``, ``metrics.jsonl`` (through
    :func:`jaxcomp.training.fit`), then the final ``pipeline.gamma`` into config.json and
    ``curve.png``.

    Args:
      config: the training settings (:class:`InpaintTrainConfig`).
      out: the workdir to write, or to resume when it holds a run.
      progress: whether to show the rendering and training progress bars.
      force_new: remove the workdir's previous run (:func:`jaxcomp.training.start_afresh`,
        once the pairs are rendered) and start afresh instead of resuming it.
      argv: the command line recorded in config.json's history.

    Returns:
      (the final TrainState, the metrics rows logged by this call).

    Raises:
      JaxcompError: a bad workdir, sequence or init checkpoint (one line, before any
        render), a batch that does not divide over the devices, or a non-finite loss.
    """

    out = Path(out)
    check_output(out, "dir", what="--out")
    digests = data_digests(resolve_sequences(config.data))
    model, init = _model_config(config)
    train_cfg = {**dataclasses.asdict(config), "data": list(config.data),
                 "delays": list(config.delays)}
    source = {"init": _init_source(config.init)}
    if not force_new:  # refused before any render; fit compares the whole config again
        check_resume(out, {"kind": "inpaint", "model": model.to_dict(), "source": source,
                           "train": train_cfg, "data_sha256": digests}, ignore=RESUME_IGNORE)
    if config.batch % jax.device_count():
        raise JaxcompError(f"--batch {config.batch} does not divide over "
                           f"{jax.device_count()} devices")
    gamma0 = resolve_gamma(config.gamma)[0]
    pairs = prepare_pairs(config, model.depth_input, cache=not config.learn_gamma,
                          progress=progress)
    variables = init if init is not None else init_inpaint_params(model, config.seed)
    params = variables["params"]
    if config.learn_gamma:
        params = {"inpaint": params, "log_gamma": np.log(np.float32(gamma0))}
    compute = model.replace(dtype="bfloat16") if config.bf16 else model
    loss_fn = make_loss(config, compute, pairs.height, pairs.width)

    def get_batch(step: int) -> dict:
        return make_batch(pairs, batch_rows(len(pairs), step, config.batch, config.seed))

    image_size = [pairs.width, pairs.height]
    run_config = {
        "kind": "inpaint",
        "model": model.to_dict(),
        "pipeline": {"gamma": float(gamma0), "learn_gamma": config.learn_gamma,
                     "refine_band": config.refine_band, "image_size": image_size,
                     "depth": "sensor", "step": None},
        "source": source,
        "train": {**train_cfg, "image_size": image_size,
                  "pairs": len(pairs), "sequences": pairs.names,
                  "renders": "in the step" if config.learn_gamma else "cached",
                  "devices": jax.device_count()},
        "data_sha256": digests,
    }
    if force_new:
        start_afresh(out, OUTPUTS)
    state, rows = fit(out, init_params=params, tx=make_optimizer(config, params),
                      loss_fn=loss_fn, get_batch=get_batch, steps=config.steps,
                      config=run_config, ckpt_every=config.ckpt_every,
                      log_every=config.log_every, seed=config.seed, progress=progress,
                      desc="train inpaint", init_model_state={"batch_stats":
                                                              variables["batch_stats"]},
                      resume_ignore=RESUME_IGNORE, argv=argv)
    step = int(jax.device_get(state.step))
    final = json.loads((out / CONFIG_NAME).read_text())
    if config.learn_gamma:
        final["pipeline"]["gamma"] = float(np.exp(jax.device_get(state.params["log_gamma"])))
    final["pipeline"]["step"] = step
    write_json(out / CONFIG_NAME, final)
    metrics_path = out / "metrics.jsonl"
    if metrics_path.exists() and metrics_path.stat().st_size:
        plot_curve(metrics_path, out / CURVE_NAME)
    return state, rows
