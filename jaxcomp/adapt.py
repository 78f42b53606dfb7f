"""Online adaptation of the slip gains (mu, eta) while driving.

When frame j arrives over the link, the operator's station still holds an earlier received
frame i and every command sent since t_i. :func:`adapt_step` predicts I_j from frame i as the
display did (:func:`jaxcomp.pipeline.compensate` with a :class:`~jaxcomp.pipeline.KinematicPlan`
to t_j, ``F = 1``), compares it with the arrived I_j by the future-frame loss of
:func:`jaxcomp.losses.future_frame_loss` (photometric, no pose term), and takes a fixed
number of optax steps on (log mu, log eta). The display ticks that follow use the new gains.

Bounded cost per frame: fixed shapes and a fixed number of steps, one compilation per
:class:`AdaptConfig` and input shapes (``chex.assert_max_traces`` in the tests). The adapter
works at a reduced resolution (``downsample``, default 2: image and depth block means, K scaled
with them); a frame costs ``5 * steps`` renders at that size with the default central
differences (the loss at the gains and at +-``fd_step`` in each), ``steps`` forward-backward
passes with ``gradient="autodiff"``, and one render when it is rejected. On the shared 2-core
development CPU a 320x180 frame (160x90 inside) took 20 ms median, 31 ms p95
(``eval/dynamics_online.py``); ``downsample=4, steps=2`` took 13 ms and converged about as
fast but less precisely (see below). An update runs once per arriving frame (5 Hz), not per
30 Hz display tick.

Robust to a bad frame: a frame is rejected, and the gains, the optimizer state and the loss
statistics are left as they were, when

* it is **corrupt**: non-finite values, or the arrived (or source) image has almost no contrast
  (luminance standard deviation below ``min_contrast``: a black, white or frozen-exposure
  frame);
* the prediction covers less than ``min_coverage`` of the frame (nothing to compare);
* its loss is **non-finite**, above the absolute ceiling ``max_loss``, or an **outlier**
  against the running statistic of the accepted frames' losses (after ``warmup`` accepted
  frames: above ``mean + outlier_k * max(dev, outlier_rel * mean)``, dev the running mean
  absolute deviation): an occluded lens, a person walking through the view. A relative outlier
  still moves the statistic, clipped to the threshold, so that a lasting change of scene (a
  loss level that stays higher) is accepted after a few frames instead of locking the adapter.

Every step's update is clipped to ``max_step`` in log space and the gains are kept inside the
trust range [``trust_low``, ``trust_high``]. :func:`init_state` starts (or restarts) the
adapter; :func:`reset` restarts it from the current gains (a new field: fresh statistics).

Gradient. The soft z-buffer's gradient in pose is local to edges. On 31 frame pairs of a
turning drive (``SynthConfig(mu=0.8, eta=0.6, turning=True, seed=100)``, 160x90, arrived frame
3 frames of 16 Hz after the source) the autodiff gradient pointed towards the truth for mu on
18/31 pairs at mu = eta = 1 and 26/31 at (0.9, 0.7), and for eta on 17/20 of the turning ones;
central differences with a probe of 5% in log space on 29/31, 31/31 and 20/20. The loss is the
same differentiable graph either way; ``gradient="central"`` is the default.

Optimizer, chosen by ``eval/dynamics_online.py`` (turning drives with mu = 0.8, eta = 0.6,
320x180 at 16 Hz, 4 s, from mu = eta = 1, 250 ms delay and 5.3 Hz arrivals). First on seeds
100-101 of each stage with 5% probes: within 5% of the truth at 2 s of drive time on 6/6 drives
with "newton" (one damped Newton step a frame), 1/6 with sign-SGD (lr 0.05), 0/6 with Adam
(lr 0.05; 0/6 on autodiff gradients too): Adam's normalised steps move eta by a whole step on
straight stretches, where its gradient is noise. The photometric loss is close to L1 in the
pose, so its curvature sits near the minimum: with 5% probes Newton's step could stay clipped
and swing across the truth frame after frame (eta 0.54 <-> 0.70 on a middle-stage drive);
15% probes (``fd_step``) straddle it. ``memory`` 0.3 kept the late-stage drives inside the
band once there. With these defaults, on seeds 100-105 of each stage (18 drives) both gains
stayed within 5% from 1.69 s of drive time on (median; at most 2.06 s, 11 frames arrived),
16/18 were within 5% at 2.0 s; the final errors were 0.8% (mu) and 0.6% (eta) on average.
``downsample=4, steps=2``: median 1.69 s, at most 2.44 s, 15/18 at 2.0 s, final errors 1.3%.
With ``outlier_rel`` 0.3 none of their frames was rejected (at 0.15, the first frame of the
turn on 2 of the 18 drives was: its loss rose 1.7x over the running mean, eta still at 0.8); a
leaf over 20% of the view doubles the loss and is rejected (tests/test_adapt.py's drive).

Attitude. No planar model predicts the terrain's roll, pitch and bob between frames, and at
0.2 s that error is as large as the slip gains' (on the drive above, with the source frame's
attitude the loss's minimum on a 0.1 grid lay off the truth on 12 of 16 frame pairs, with the
arrived frame's on 3, each in eta on the straight start). The arrived frame carries its
odometry, whose attitude (an IMU's gravity direction, with no wheel slip in it) is known, so
with ``attitude="recorded"`` (the default) the prediction the adapter scores uses the arrived
frame's (z, roll, pitch), and only (x, y, theta) are rolled out with mu and eta;
``attitude="hold"`` holds the source frame's, as the display's ``hold`` does. Both are modes
of :func:`jaxcomp.pipeline.target_poses`, the runtime's rollout (the plan's ``recorded_zrp``
is the arrived frame's attitude). The spellings before issue 22, "target" and "source", are
read as "recorded" and "hold".
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxcomp import camera, losses, pipeline
from jaxcomp._io import atomic_write_bytes
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError

Array = jnp.ndarray

__all__ = [
    "AdaptConfig",
    "AdaptState",
    "Observation",
    "PredictionInputs",
    "VERDICTS",
    "adapt_step",
    "converged_at",
    "gains",
    "init_state",
    "inputs_from_sequence",
    "plot_gains",
    "reset",
    "scale_by_curvature",
    "downsample_image",
    "downsample_depth",
]

# What happened to the last frame (AdaptState.verdict).
VERDICTS = ("accepted", "corrupt", "low_coverage", "outlier", "non_finite")
ACCEPTED, CORRUPT, LOW_COVERAGE, OUTLIER, NON_FINITE = range(len(VERDICTS))
OPTIMIZERS = ("adam", "sign_sgd", "sgd", "newton")
GRADIENTS = ("central", "autodiff")
# The pipeline's attitude models the adapter scores with (jaxcomp.pipeline.ATTITUDES' words).
ATTITUDES = ("recorded", "hold")
OLD_ATTITUDES = {"target": "recorded", "source": "hold"}  # before issue 22


@dataclasses.dataclass(frozen=True)
class AdaptConfig:
    """Static settings of the online adapter (a jit static argument).

    Attributes:
      height, width: size [px] of the frames given to :func:`adapt_step`.
      downsample: the adapter works at (height // d, width // d) (block means).
      steps: optimizer steps per arrived frame.
      optimizer: "adam", "sign_sgd", "sgd" (optax, on the gradient in (log mu, log eta)) or
        "newton" (:func:`scale_by_curvature`: damped diagonal Newton steps on the central
        differences' curvature).
      learning_rate: its step size (1: a whole Newton step).
      gradient: "central" (central differences of ``fd_step``) or "autodiff".
      fd_step: probe half-width of the central differences, in log mu / log eta.
      damping: Levenberg-Marquardt damping of "newton" (loss per log-gain squared).
      memory: forgetting factor of "newton"'s accumulated curvature (0: each step's own).
      max_step: each step's update is clipped to this, in log space.
      trust_low, trust_high: the gains are kept inside [trust_low, trust_high].
      levels: pyramid weights of :func:`jaxcomp.losses.photometric_loss` (level l pools
        2^l x 2^l blocks).
      attitude: "recorded": score the prediction at the arrived frame's (z, roll, pitch);
        "hold": hold the source frame's (see the module docstring). "target" and "source"
        (the spellings before issue 22) are read as these.
      gamma: blending temperature of the renderer.
      warmup: accepted frames before the outlier test applies.
      outlier_k, outlier_rel: the outlier threshold, mean + k * max(dev, rel * mean).
      stats_rate: rate of the running mean and deviation of the loss (EMA weight).
      max_loss: frames with a loss above it are rejected (even during the warm-up).
      min_coverage: frames whose prediction covers less of the image are rejected.
      min_contrast: frames whose luminance standard deviation (in [0, 1]) is below it are
        corrupt.
    """

    height: int = setting(180, ge=2)
    width: int = setting(320, ge=2)
    downsample: int = setting(2, ge=1, le=16)
    steps: int = setting(1, ge=1, le=64)
    optimizer: str = setting("newton", choices=OPTIMIZERS)
    learning_rate: float = setting(1.0, gt=0.0)
    gradient: str = setting("central", choices=GRADIENTS)
    fd_step: float = setting(0.15, gt=0.0, le=1.0)
    damping: float = setting(0.05, gt=0.0)
    memory: float = setting(0.3, ge=0.0, lt=1.0)
    max_step: float = setting(0.25, gt=0.0)
    trust_low: float = setting(0.3, gt=0.0)
    trust_high: float = setting(3.0, gt=0.0)
    levels: tuple[float, ...] = setting((1.0,), ge=0.0, sequence=True)
    attitude: str = setting("recorded", choices=ATTITUDES)
    gamma: float = setting(pipeline.DEFAULT_GAMMA, gt=0.0)
    warmup: int = setting(3, ge=0)
    outlier_k: float = setting(3.0, gt=0.0)
    outlier_rel: float = setting(0.3, ge=0.0)
    stats_rate: float = setting(0.2, gt=0.0, le=1.0)
    max_loss: float = setting(0.15, gt=0.0)
    min_coverage: float = setting(0.3, ge=0.0, le=1.0)
    min_contrast: float = setting(0.02, ge=0.0)

    def __post_init__(self) -> None:
        if self.attitude in OLD_ATTITUDES:
            object.__setattr__(self, "attitude", OLD_ATTITUDES[self.attitude])
        check_fields(self, prefix="adapt: ")
        if self.trust_low >= self.trust_high:
            raise ConfigError(f"adapt: trust_low ({self.trust_low:g}) must be below trust_high "
                              f"({self.trust_high:g})")
        if self.optimizer == "newton" and self.gradient != "central":
            raise ConfigError("adapt: optimizer newton needs gradient central (its curvature)")
        if sum(self.levels) <= 0:
            raise ConfigError("adapt: levels must have a positive sum")
        if self.height // self.downsample < 2 or self.width // self.downsample < 2:
            raise ConfigError(f"adapt: downsample {self.downsample} leaves less than 2x2 px of "
                              f"{self.width}x{self.height}")
        object.__setattr__(self, "levels", tuple(float(x) for x in self.levels))

    @property
    def size(self) -> tuple[int, int]:
        """(h, w) the adapter renders at."""
        return self.height // self.downsample, self.width // self.downsample

    def pipeline_config(self) -> pipeline.PipelineConfig:
        """The compensation graph the adapter scores with: reduced size, no hole fill (holes
        are excluded from the loss), the attitude model ``attitude`` ("recorded" reads the
        arrived frame's, which :func:`adapt_step` puts in the plan's ``recorded_zrp``)."""
        h, w = self.size
        return pipeline.PipelineConfig(height=h, width=w, hole_fill="none",
                                       attitude=self.attitude)

    def level_weights(self) -> np.ndarray:
        """(L,) float32 pyramid weights, normalised to sum 1."""
        w = np.asarray(self.levels, np.float32)
        return w / w.sum()

    def transform(self) -> optax.GradientTransformationExtraArgs:
        """The optax optimizer, its updates clipped to ``max_step`` per step; its ``update``
        takes the curvature as the extra argument ``curvature`` (read by "newton" only)."""
        if self.optimizer == "newton":
            base = optax.chain(scale_by_curvature(self.damping, self.memory),
                               optax.scale(-self.learning_rate))
        else:
            base = {"adam": optax.adam, "sign_sgd": optax.sign_sgd,
                    "sgd": optax.sgd}[self.optimizer](self.learning_rate)
        return optax.chain(base, optax.clip(self.max_step))


class AdaptState(NamedTuple):
    """The adapter's state, a pytree (carried from frame to frame).

    Attributes:
      params: {"log_mu": (), "log_eta": ()} float32, the layout of
        ``pipeline.default_params()["dynamics"]``.
      opt_state: the optax state of :meth:`AdaptConfig.transform`.
      loss_mean, loss_dev: () float32 running mean and mean absolute deviation of the accepted
        frames' losses.
      frames, accepted, rejected: () int32 counters.
      loss: () float32 the last frame's loss at the gains it arrived to (NaN if not computed).
      coverage: () float32 the covered fraction of the last frame's prediction.
      verdict: () int32 index into :data:`VERDICTS` for the last frame.
    """

    params: dict
    opt_state: Any
    loss_mean: Array
    loss_dev: Array
    frames: Array
    accepted: Array
    rejected: Array
    loss: Array
    coverage: Array
    verdict: Array


class Observation(NamedTuple):
    """The frame that arrived.

    Attributes:
      rgb: (H, W, 3) uint8 (or float in [0, 1]) image.
      pose: (4, 4) float32 T_world_camera its odometry gives (its attitude is read with
        ``attitude="recorded"``).
    """

    rgb: Array
    pose: Array


class PredictionInputs(NamedTuple):
    """How the arrived frame was predicted: the earlier frame and the plan to its time.

    Attributes:
      rgb: (H, W, 3) uint8 (or float) source image I_i.
      depth: (H, W) float32 sensor depth [m] of frame i (0 = unknown).
      K: (3, 3) float32 intrinsics at (H, W).
      pose: (4, 4) float32 T_world_camera of frame i.
      plan: a :class:`jaxcomp.pipeline.KinematicPlan` from frame i to the arrived frame's
        time (display_times of shape (1,)).
    """

    rgb: Array
    depth: Array
    K: Array
    pose: Array
    plan: Any


class CurvatureState(NamedTuple):
    """State of :func:`scale_by_curvature`: the accumulated curvature, shaped like params."""

    information: Any


def scale_by_curvature(damping: float, memory: float = 0.0
                       ) -> optax.GradientTransformationExtraArgs:
    """An optax transformation: the damped diagonal Newton direction g / (A + damping).

    A is the curvature accumulated over the updates, A <- memory A + max(c, 0), c the
    curvature passed to ``update`` as the extra argument ``curvature``. With ``memory`` 0 it
    is one Levenberg-Marquardt step on this frame's loss; with ``memory`` > 0 it is a
    recursive least-squares estimate over the frames' quadratic models, each weighted by how
    sharply it pins the gain down, so that a frame where the loss does not curve in a gain
    (eta on a straight drive) barely moves it.

    Args:
      damping: added to the curvature (> 0): a step is at most |g| / damping.
      memory: forgetting factor in [0, 1).
    """
    def init(params):
        return CurvatureState(jax.tree.map(jnp.zeros_like, params))

    def update(updates, state, params=None, *, curvature, **extra):
        del params, extra
        info = jax.tree.map(lambda a, c: memory * a + jnp.maximum(c, 0.0), state.information,
                            curvature)
        out = jax.tree.map(lambda g, a: g / (a + damping), updates, info)
        return out, CurvatureState(info)

    return optax.GradientTransformationExtraArgs(init, update)


def init_state(config: AdaptConfig, mu: float = 1.0, eta: float = 1.0) -> AdaptState:
    """A fresh adapter at (mu, eta) (clipped to the trust range): also how to reset it.

    Raises:
      ValueError: mu or eta is not a finite number > 0.
    """
    for name, v in (("mu", mu), ("eta", eta)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {float(v)}")
    lo, hi = config.trust_low, config.trust_high
    f32 = jnp.float32
    params = {"log_mu": jnp.log(jnp.asarray(min(max(mu, lo), hi), f32)),
              "log_eta": jnp.log(jnp.asarray(min(max(eta, lo), hi), f32))}
    zero_i = jnp.zeros((), jnp.int32)
    return AdaptState(params=params, opt_state=config.transform().init(params),
                      loss_mean=jnp.zeros((), f32), loss_dev=jnp.zeros((), f32),
                      frames=zero_i, accepted=zero_i, rejected=zero_i,
                      loss=jnp.full((), jnp.nan, f32), coverage=jnp.zeros((), f32),
                      verdict=zero_i)


def reset(config: AdaptConfig, state: AdaptState, mu: float | None = None,
          eta: float | None = None) -> AdaptState:
    """Restarts the adapter (optimizer, loss statistics, counters) from the given gains, by
    default the current ones."""
    cur_mu, cur_eta = gains(state)
    return init_state(config, cur_mu if mu is None else mu, cur_eta if eta is None else eta)


def gains(state: AdaptState) -> tuple[float, float]:
    """(mu, eta) of a state, as Python floats."""
    return (float(jnp.exp(state.params["log_mu"])), float(jnp.exp(state.params["log_eta"])))


def downsample_image(rgb: Array, d: int) -> Array:
    """(H, W, 3) float image -> (H // d, W // d, 3) block means (the edge past a whole block
    is cropped, which leaves K's principal point as :func:`camera.scale_intrinsics` gives)."""
    if d == 1:
        return rgb
    h, w = rgb.shape[0] // d, rgb.shape[1] // d
    return rgb[:h * d, :w * d].reshape(h, d, w, d, -1).mean(axis=(1, 3))


def downsample_depth(depth: Array, d: int) -> Array:
    """(H, W) depth [m] (0 = unknown) -> (H // d, W // d), the mean of each block's known
    depths (0 where none is known)."""
    if d == 1:
        return depth
    h, w = depth.shape[0] // d, depth.shape[1] // d
    blocks = depth[:h * d, :w * d].reshape(h, d, w, d)
    known = (blocks > 0).astype(depth.dtype)
    n = known.sum(axis=(1, 3))
    return jnp.where(n > 0, (blocks * known).sum(axis=(1, 3)) / jnp.maximum(n, 1.0), 0.0)


def _luma_std(rgb: Array) -> Array:
    y = rgb @ jnp.asarray([0.299, 0.587, 0.114], rgb.dtype)
    return jnp.std(y)


def _all_finite(*xs) -> Array:
    ok = jnp.asarray(True)
    for x in jax.tree.leaves(xs):
        x = jnp.asarray(x)
        if jnp.issubdtype(x.dtype, jnp.floating):
            ok = ok & jnp.all(jnp.isfinite(x))
    return ok


def _zero_nonfinite(x: Array) -> Array:
    return jnp.where(jnp.isfinite(x), x, 0.0)


def _step(config: AdaptConfig, state: AdaptState, frame: Observation,
          inputs: PredictionInputs) -> AdaptState:
    f32 = jnp.float32
    d = config.downsample
    pcfg = config.pipeline_config()
    lw = jnp.asarray(config.level_weights())
    plan = inputs.plan
    if plan.display_times.shape != (1,):
        raise ValueError(f"adapt: the plan must predict one frame (display_times of shape (1,)),"
                         f" got {plan.display_times.shape}")
    # Only what hold and recorded read: a plan that carries a ground memory (the runtime's,
    # with attitude ground) or a recorded attitude gives the same jitted step.
    plan = plan._replace(recorded_zrp=None, ground=None, robot=None)
    finite = _all_finite(frame.pose, inputs.K, inputs.pose, plan,
                         *(x for x in (frame.rgb, inputs.rgb)
                           if not jnp.issubdtype(jnp.asarray(x).dtype, jnp.integer)))
    # Non-finite inputs are zeroed so that the (discarded) computation stays finite.
    tgt = _zero_nonfinite(downsample_image(pipeline.as_float_image(jnp.asarray(frame.rgb), f32),
                                           d))
    src = _zero_nonfinite(downsample_image(pipeline.as_float_image(jnp.asarray(inputs.rgb),
                                                                   f32), d))
    depth = downsample_depth(_zero_nonfinite(jnp.asarray(inputs.depth, f32)), d)
    K = _zero_nonfinite(camera.scale_intrinsics(jnp.asarray(inputs.K, f32), 1.0 / d))
    K = jnp.where(finite, K, jnp.eye(3, dtype=f32))
    src_pose = jnp.where(finite, jnp.asarray(inputs.pose, f32), jnp.eye(4, dtype=f32))
    tgt_pose = jnp.where(finite, jnp.asarray(frame.pose, f32), jnp.eye(4, dtype=f32))
    plan = jax.tree.map(lambda x: jnp.where(finite, jnp.asarray(x, f32), 0.0), plan)
    plan = plan._replace(T_base_camera=jnp.where(finite, plan.T_base_camera, jnp.eye(4)))
    if config.attitude == "recorded":
        plan = plan._replace(recorded_zrp=pipeline.recorded_attitude(
            tgt_pose[None], plan.T_base_camera))
    contrast_ok = ((_luma_std(tgt) >= config.min_contrast)
                   & (_luma_std(src) >= config.min_contrast))
    sample = losses.FrameSample(src, depth, K, src_pose, plan, tgt[None], tgt_pose[None],
                                  jnp.zeros((), jnp.int32))
    log_gamma = jnp.log(jnp.asarray(config.gamma, f32))

    def loss_fn(theta):
        params = {"log_gamma": log_gamma, "dynamics": theta, "depth": None}
        return losses.future_frame_loss(params, pcfg, sample, lw)

    lo, hi = math.log(config.trust_low), math.log(config.trust_high)
    h = config.fd_step
    eye = jnp.eye(2, dtype=f32)
    probes_at = jnp.concatenate([jnp.zeros((1, 2), f32), h * eye, -h * eye])

    def evaluate(theta):
        """(loss, coverage, gradient, curvature) at theta; gradient and curvature as (2,)
        vectors in (log mu, log eta); the curvature is zero for autodiff."""
        if config.gradient == "autodiff":
            (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(theta)
            g = jnp.stack([g["log_mu"], g["log_eta"]])
            return loss, aux["coverage"], g, jnp.zeros(2, f32)
        vec = jnp.stack([theta["log_mu"], theta["log_eta"]])
        ls, aux = jax.vmap(lambda v: loss_fn({"log_mu": v[0], "log_eta": v[1]}))(
            vec + probes_at)
        g = (ls[1:3] - ls[3:5]) / (2.0 * h)
        c = (ls[1:3] + ls[3:5] - 2.0 * ls[0]) / h**2
        return ls[0], aux["coverage"][0], g, c

    loss0, cov, g0, c0 = evaluate(state.params)
    mean, dev = state.loss_mean, state.loss_dev
    spread = jnp.maximum(dev, config.outlier_rel * mean)
    threshold = mean + config.outlier_k * spread
    warm = state.accepted >= config.warmup
    rel_outlier = warm & (loss0 > threshold)
    verdict = jnp.select(
        [~finite | ~contrast_ok, cov < config.min_coverage,
         ~(jnp.isfinite(loss0) & jnp.all(jnp.isfinite(g0)) & jnp.all(jnp.isfinite(c0))),
         rel_outlier | (loss0 > config.max_loss)],
        [CORRUPT, LOW_COVERAGE, NON_FINITE, OUTLIER], ACCEPTED).astype(jnp.int32)
    tx = config.transform()

    def apply(theta, opt, g, c):
        as_tree = lambda v: {"log_mu": v[0], "log_eta": v[1]}  # noqa: E731
        updates, opt = tx.update(as_tree(g), opt, theta, curvature=as_tree(c))
        theta = jax.tree.map(lambda p, u: jnp.clip(p + u, lo, hi), theta, updates)
        return theta, opt

    def optimize(carry):
        theta, opt = apply(*carry, g0, c0)

        def body(c, _):
            theta, opt = c
            _, _, g, curv = evaluate(theta)
            return apply(theta, opt, g, curv), None

        if config.steps > 1:
            (theta, opt), _ = jax.lax.scan(body, (theta, opt), None, length=config.steps - 1)
        return theta, opt

    accept = verdict == ACCEPTED
    theta, opt = jax.lax.cond(accept, optimize, lambda c: c, (state.params, state.opt_state))
    stepped_ok = _all_finite(theta)
    verdict = jnp.where(accept & ~stepped_ok, NON_FINITE, verdict).astype(jnp.int32)
    accept = verdict == ACCEPTED
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(accept, a, b), new, old)  # noqa: E731
    # The statistic: accepted losses, and relative outliers clipped to the threshold.
    first = state.accepted == 0
    moves = accept | ((verdict == OUTLIER) & rel_outlier & (loss0 <= config.max_loss))
    x = jnp.where(accept, loss0, jnp.minimum(loss0, threshold))
    a = config.stats_rate
    new_mean = jnp.where(first, x, mean + a * (x - mean))
    new_dev = jnp.where(first, 0.0, dev + a * (jnp.abs(x - mean) - dev))
    return AdaptState(
        params=keep(theta, state.params), opt_state=keep(opt, state.opt_state),
        loss_mean=jnp.where(moves, new_mean, mean).astype(f32),
        loss_dev=jnp.where(moves, new_dev, dev).astype(f32),
        frames=state.frames + 1, accepted=state.accepted + accept.astype(jnp.int32),
        rejected=state.rejected + (~accept).astype(jnp.int32),
        loss=jnp.where(finite, loss0, jnp.nan).astype(f32), coverage=cov.astype(f32),
        verdict=verdict)


@functools.partial(jax.jit, static_argnames=("config",))
def adapt_step(config: AdaptConfig, state: AdaptState, frame: Observation,
               inputs: PredictionInputs) -> AdaptState:
    """Updates (mu, eta) from one arrived frame: a fixed number of optimizer steps, or none
    when the frame is rejected (see the module docstring).

    Args:
      config: static settings.
      state: the adapter's state (:func:`init_state`).
      frame: the arrived frame and its odometry pose.
      inputs: the earlier frame and the plan to the arrived frame's time.

    Returns:
      The new state; ``verdict`` says whether the frame was used, ``loss`` its loss at the
      gains it arrived to.
    """
    return _step(config, state, frame, inputs)


def inputs_from_sequence(seq, source: int, target: int, window: int | None = None,
                         commands: tuple[np.ndarray, np.ndarray] | None = None
                         ) -> tuple[Observation, PredictionInputs]:
    """The arrived frame ``target`` and its prediction inputs from frame ``source`` of a
    recorded sequence (commands known up to the target's time).

    Args:
      seq: a :class:`jaxcomp.data.Sequence` with depth.
      source, target: frame indices, source < target.
      window: static command window size (:func:`jaxcomp.pipeline.command_window_size`).
      commands: ``seq.commands()`` if already read.

    Returns:
      (Observation, PredictionInputs), numpy leaves.

    Raises:
      ValueError: source is not before target, or frame ``source`` has no depth.
    """
    if not 0 <= source < target < len(seq):
        raise ValueError(f"adapt: need 0 <= source < target < {len(seq)}, got {source}, "
                         f"{target}")
    ts = seq.timestamps
    rel = np.array([ts[target] - ts[source]], np.float64)
    plan = pipeline.plan_from_sequence(seq, source, rel, window=window, commands=commands)
    depth = seq.depth(source)
    if depth is None:
        raise ValueError(f"{seq.path}: frame {source} has no depth")
    f32 = np.float32
    obs = Observation(seq.rgb(target), np.asarray(seq.poses[target], f32))
    inp = PredictionInputs(seq.rgb(source), np.asarray(depth, f32),
                           np.asarray(seq.meta.K, f32), np.asarray(seq.poses[source], f32), plan)
    return obs, inp


def converged_at(mu: np.ndarray, eta: np.ndarray, true_mu: float, true_eta: float,
                 tol: float = 0.05) -> int | None:
    """The first index from which both gains stay within ``tol`` (relative) of the truth.

    Args:
      mu, eta: (N,) the gains after each update (or at each tick).
      true_mu, true_eta: the truth.
      tol: relative tolerance (0.05: within 5%).

    Returns:
      The index, or None if they are not both within it at the end.
    """
    ok = ((np.abs(np.asarray(mu) / true_mu - 1.0) <= tol)
          & (np.abs(np.asarray(eta) / true_eta - 1.0) <= tol))
    if ok.size == 0 or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return 0 if bad.size == 0 else int(bad[-1]) + 1


def plot_gains(path, runs: list[dict], truth: tuple[float, float] | None = None,
               tol: float = 0.05, title: str | None = None) -> None:
    """Writes a PNG of mu and eta against time, the truth dashed (and its +-tol band).

    Args:
      path: the PNG to write (atomically).
      runs: one dict per line: {"t": (N,) seconds, "mu": (N,), "eta": (N,), "label": str}.
      truth: (mu, eta) of the world, or None.
      tol: the band drawn around the truth.
      title: the figure's title.
    """
    # local: start-up time (matplotlib: the runtime imports this; only the demo plots)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: start-up time (as matplotlib above)

    fig, axes = plt.subplots(1, 2, figsize=(9.5, 3.4), sharex=True)
    for ax, key, k in ((axes[0], "mu", 0), (axes[1], "eta", 1)):
        for r in runs:
            ax.plot(r["t"], r[key], drawstyle="steps-post", lw=1.2, label=r.get("label"))
        if truth is not None:
            ax.axhline(truth[k], ls="--", lw=1.0, color="k", label="truth")
            ax.axhspan(truth[k] * (1 - tol), truth[k] * (1 + tol), color="k", alpha=0.07)
        ax.set_title("μ" if key == "mu" else "η")
        ax.set_xlabel("drive time [s]")
        ax.grid(alpha=0.3)
    if any(r.get("label") for r in runs) or truth is not None:
        axes[1].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
