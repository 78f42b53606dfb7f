"""The future-frame losses that learn the slip gains (mu, eta) and gamma through the graph.

The future-frame loss (:func:`future_frame_loss`) predicts I_{t+k} from frame t with
:func:`jaxcomp.pipeline.compensate`, its camera poses rolled out from the recorded commands with
Eq. (1) of :mod:`jaxcomp.kinematics`, and compares it with the recorded I_{t+k} on the pixels
the render covers. The poses are :func:`jaxcomp.pipeline.target_poses` of the sample's plan,
the runtime's one rollout: their (z, roll, pitch) follow ``PipelineConfig.attitude`` (the
recorded attitude reads the plan's ``recorded_zrp``, the ground placement its ground memory
and robot), so what is fitted is the graph that is deployed. Gradients reach mu and eta only
through the camera pose, the rasterizer and the rollout (and, with the ground placement, the
contacts' heights), and gamma directly; the loss is the same for the offline fit
(:mod:`jaxcomp.tasks.dynamics`, ``jaxcomp train dynamics``) and the online adapter
(:mod:`jaxcomp.adapt`).

Per-group parameters: ``params["dynamics"]["log_mu"]`` (and ``log_eta``, and ``log_gamma``
with ``--per-group gamma``) may be arrays of shape (G,), one entry per group (terrain, stage or
sequence); each sample carries its group index and :func:`select_group` picks its scalars.

The fitted values are written to ``dynamics.json``, whose format is
:mod:`jaxcomp.data.gains` (its names here are deprecated aliases, removed in 0.3).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import camera, pipeline

Array = jnp.ndarray

CHARBONNIER_EPS = 1e-3  # robust L1: sqrt(d^2 + eps^2); eps below the 8-bit step (1/255)


class FrameSample(NamedTuple):
    """One training sample: a source frame, its future frames and how to roll out to them.

    Attributes:
      rgb: (H, W, 3) uint8 source frame I_t.
      depth: (H, W) float32 sensor depth [m] (0 = unknown); zeros when the network is used.
      K: (3, 3) float32 intrinsics.
      pose: (4, 4) float32 T_world_camera of frame t.
      plan: a :class:`jaxcomp.pipeline.KinematicPlan` to the F target times.
      targets: (F, H, W, 3) uint8 recorded I_{t+k}.
      target_poses: (F, 4, 4) float32 recorded T_world_camera of frames t + k (for the pose
        term and the ``--fit poses`` reference only; the photometric loss never reads them:
        a recorded attitude comes in the plan's ``recorded_zrp``).
      group: () int32 group index into the (G,) per-group parameters.
    """

    rgb: Array
    depth: Array
    K: Array
    pose: Array
    plan: Any
    targets: Array
    target_poses: Array
    group: Array


def select_group(params: dict, group: Array) -> dict:
    """The pipeline params of one group: (G,) leaves of ``dynamics`` (and a (G,) ``log_gamma``)
    indexed at ``group``; scalar leaves are shared."""
    def pick(x):
        x = jnp.asarray(x)
        return x[group] if x.ndim == 1 else x

    return {**params, "log_gamma": pick(params["log_gamma"]),
            "dynamics": jax.tree.map(pick, params["dynamics"])}


def _pool(x: Array, s: int) -> Array:
    """Sum-pools the two axes before the last of (..., H, W, C) by s (truncating the edge)."""
    if s == 1:
        return x
    window = (1,) * (x.ndim - 3) + (s, s, 1)
    return jax.lax.reduce_window(x, 0.0, jax.lax.add, window, window, "VALID")


def photometric_loss(pred: Array, target: Array, covered: Array, level_weights: Array,
                     eps: float = CHARBONNIER_EPS) -> tuple[Array, Array]:
    """Charbonnier L1 on the covered pixels, over a coarse-to-fine pyramid.

    Level l compares the mask-weighted 2^l x 2^l block means of the prediction and the target
    (the target averaged over the same covered pixels, so that a block half in a hole compares
    like with like). Coarse levels see shifts of several pixels, where the soft z-buffer's
    gradient at level 0 is local to edges: that is what lets a fit start far from the truth.

    Args:
      pred: (..., H, W, 3) predicted frames in [0, 1].
      target: (..., H, W, 3) recorded frames in [0, 1].
      covered: (..., H, W) bool, pixels some sphere covered.
      level_weights: (L,) weight of each level (2^l pooling), summing to 1.

    Returns:
      (loss, coverage): () the weighted loss and () the covered fraction at level 0.
    """
    m = covered.astype(pred.dtype)[..., None]
    total = jnp.zeros((), pred.dtype)
    for lev in range(level_weights.shape[0]):
        s = 2 ** lev
        w = _pool(m, s)
        p = _pool(pred * m, s) / jnp.maximum(w, 1e-6)
        t = _pool(target * m, s) / jnp.maximum(w, 1e-6)
        keep = (w > 0.5 * s * s).astype(pred.dtype)  # blocks mostly covered
        err = jnp.sqrt((p - t) ** 2 + eps**2) - eps
        lv = jnp.sum(err * keep) / jnp.maximum(3.0 * jnp.sum(keep), 1.0)
        total = total + level_weights[lev] * lv
    return total, jnp.mean(m)


def pose_loss(poses: Array, target_poses: Array, T_base_camera: Array,
              heading_scale: float = 1.0) -> Array:
    """Mean squared planar pose error of the base: dx^2 + dy^2 + (L dtheta)^2, L = 1 m.

    Args:
      poses: (F, 4, 4) predicted camera poses; target_poses: (F, 4, 4) recorded ones.
      T_base_camera: (4, 4).

    Returns:
      () the loss [m^2].
    """
    inv_bc = camera.inverse(T_base_camera)
    a = camera.planar_from_pose(poses @ inv_bc)
    b = camera.planar_from_pose(target_poses @ inv_bc)
    dth = jnp.angle(jnp.exp(1j * (a[..., 2] - b[..., 2])))  # wrapped to (-pi, pi]
    return jnp.mean((a[..., 0] - b[..., 0]) ** 2 + (a[..., 1] - b[..., 1]) ** 2
                    + (heading_scale * dth) ** 2)


def future_frame_loss(params: dict, config: pipeline.PipelineConfig, sample: FrameSample,
                      level_weights: Array, photometric: bool = True,
                      pose_weight: float = 0.0) -> tuple[Array, dict]:
    """The loss of one sample: photometric (and optionally a pose term).

    Args:
      params: pipeline params, possibly with (G,) per-group leaves (:func:`select_group`).
      config: static settings; ``hole_fill="none"`` (holes are excluded from the loss, so no
        fill is computed). Its ``attitude`` is the rollout's
        (:func:`jaxcomp.pipeline.target_poses`), which reads what the sample's plan carries
        ("recorded": its ``recorded_zrp``; "ground": its ``ground`` memory and ``robot``).
      sample: a :class:`FrameSample` (unbatched).
      level_weights: (L,) pyramid weights of :func:`photometric_loss`.
      photometric: include the photometric term (False: the pose-only ``--fit poses``
        reference, no rendering at all).
      pose_weight: weight of :func:`pose_loss` (0: none; photometric only).

    Returns:
      (loss, aux) with aux {"photo", "pose", "coverage", "psnr_covered"} (zeros where not
      computed).
    """
    p = select_group(params, sample.group)
    zero = jnp.zeros((), pipeline.compute_dtype(p))
    aux = {"photo": zero, "pose": zero, "coverage": zero, "psnr_covered": zero}
    loss = zero
    poses = None
    if photometric:
        depth = None if config.depth_model is not None else sample.depth
        out = pipeline.compensate(p, config, sample.rgb, depth, sample.K, sample.pose,
                                  sample.plan)
        target = pipeline.as_float_image(sample.targets, out.images.dtype)
        photo, cov = photometric_loss(out.images, target, ~out.holes, level_weights)
        m = (~out.holes).astype(out.images.dtype)[..., None]
        mse = jnp.sum(m * (out.images - target) ** 2) / jnp.maximum(3.0 * jnp.sum(m), 1.0)
        aux.update(photo=photo, coverage=cov,
                   psnr_covered=-10.0 * jnp.log10(jnp.maximum(mse, 1e-10)))
        loss = loss + photo
        poses = out.poses
    if not photometric or pose_weight > 0:
        if poses is None:
            poses = pipeline.target_poses(p, config, sample.plan, zero.dtype)
        pl = pose_loss(poses, jnp.asarray(sample.target_poses, zero.dtype),
                       jnp.asarray(sample.plan.T_base_camera, zero.dtype))
        aux["pose"] = pl
        loss = loss + (pl if not photometric else pose_weight * pl)
    return loss, aux


def level_weights(progress: float, levels: int, coarse_fraction: float = 0.6) -> np.ndarray:
    """Coarse-to-fine schedule of the pyramid weights at a point of the fit.

    Over the first ``coarse_fraction`` of the steps the weight moves from the coarsest level
    (2^(L-1) pooling) to the finest, one level at a time with a linear cross-fade; after it,
    all weight is on level 0 (full resolution).

    Args:
      progress: step / total steps, in [0, 1].
      levels: L >= 1.
      coarse_fraction: the part of the fit spent coarse-to-fine, in [0, 1].

    Returns:
      (L,) float32 weights summing to 1.
    """
    w = np.zeros(levels, np.float32)
    if levels == 1 or coarse_fraction <= 0 or progress >= coarse_fraction:
        w[0] = 1.0
        return w
    pos = (levels - 1) * (1.0 - progress / coarse_fraction)  # L-1 at the start -> 0
    lo = int(np.floor(pos))
    frac = pos - lo
    w[lo] = 1.0 - frac
    if lo + 1 < levels:
        w[lo + 1] = frac
    return w
