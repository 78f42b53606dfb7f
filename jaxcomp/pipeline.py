"""The compensation graph: last frame -> depth -> point cloud -> future poses -> render -> fill.

``compensate`` is one ``jax.jit``: the depth network (or the sensor depth and its fill policy),
the unprojection y = K^-1 X D, the future camera poses (recorded, or rolled out from the
operator's commands with the skid-steer model), the sphere rasterizer vmapped over the future
display times, and the hole filler run without a host round trip between them.

Learnable quantities live in ``params`` (a plain dict pytree): the blending temperature
``gamma``, the depth network's weights, and, inside a :class:`KinematicPlan`, the slip gains
mu and eta. Everything static (image size, lowering, policies) is in the frozen
:class:`PipelineConfig`, which is a jit static argument.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import camera, fill, kinematics, render

Array = jnp.ndarray

DEFAULT_GAMMA = 1e-5  # the paper's value for depth comparison and the real-time node


class PoseTarget(NamedTuple):
    """Future camera poses given directly (recorded poses, for offline evaluation).

    Attributes:
      T_world_camera: (F, 4, 4) camera-to-world poses of the frames to predict.
    """

    T_world_camera: Array


class KinematicPlan(NamedTuple):
    """Future poses from the operator's commands, rolled out with Eq. (1) of kinematics.

    Attributes:
      state0: (6,) base state (x, y, theta, z, roll, pitch) at the last frame, in the world.
      command_times: (M,) command times [s] relative to the last frame (sorted).
      commands: (M, 2) (v [m/s], omega [rad/s]).
      display_times: (F,) display times [s] relative to the last frame (non-decreasing).
      T_base_camera: (4, 4) camera pose in the base frame.
      mu, eta: () slip gains (differentiable).
    """

    state0: Array
    command_times: Array
    commands: Array
    display_times: Array
    T_base_camera: Array
    mu: Array
    eta: Array


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Static settings of the compensation graph.

    Attributes:
      height, width: image size [px].
      radius: sphere radius rule, "pixel" (s px footprint, the default) or "paper"
        (R = 3e-3 of the paper; see :func:`jaxcomp.render.sphere_radii`).
      footprint: s of the "pixel" rule.
      paper_R: R of the "paper" rule.
      depth_fill: policy for unknown sensor depth.
      hole_fill: "push_pull" (pyramid fill of the render's holes) or "none".
      substeps: integration steps per display interval of the kinematic rollout.
      integrator: "arc" (exact per step) or "euler".
      near, far: renderer depth normalisation [m] (far >= 1.8 depth_fill.far_depth).
      bg_color: colour of holes when ``hole_fill="none"``.
      lowering: rasterizer lowering ("auto", "scatter" or "tiled").
      window, tile, capacity: rasterizer capacities (see RenderConfig).
      depth_model: a :class:`jaxcomp.models.depth.DepthConfig` when depth comes from the
        network (params["depth"] then holds its weights), else None.
    """

    height: int
    width: int
    radius: str = "pixel"
    footprint: float = render.DEFAULT_FOOTPRINT
    paper_R: float = render.PAPER_R
    depth_fill: fill.DepthFill = fill.DepthFill()
    hole_fill: str = "push_pull"
    substeps: int = 8
    integrator: str = "arc"
    near: float = 0.05
    far: float = 100.0
    bg_color: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lowering: str = "auto"
    window: int = 0  # 0: derived from the radius rule (see render_config)
    tile: int = 16
    capacity: int = 768
    depth_model: Any = None

    def __post_init__(self):
        # The far plane's corner rays are up to ~1.7x longer than its depth; past `far` the
        # normalised depth of (B3) leaves [0, 1] and the blend misorders the sky.
        if self.far < 1.8 * self.depth_fill.far_depth:
            raise ValueError(f"PipelineConfig.far ({self.far}) must be at least 1.8x "
                             f"depth_fill.far_depth ({self.depth_fill.far_depth})")
        if self.hole_fill not in ("push_pull", "none"):
            raise ValueError(f"unknown hole_fill {self.hole_fill!r}")
        if self.radius not in ("pixel", "paper"):
            raise ValueError(f"unknown radius rule {self.radius!r}")

    def render_config(self, with_depth: bool = False) -> render.RenderConfig:
        """The rasterizer settings this pipeline uses."""
        window = self.window or default_window(self.radius, self.footprint, self.paper_R,
                                               self.width)
        # Wider tiers for the spheres the camera approaches (see rasterize_scatter).
        tiers = ((window + 1, 16), (4 * window, 256)) if self.radius == "pixel" else \
            ((2 * window, 16), (4 * window, 256))
        return render.RenderConfig(
            height=self.height, width=self.width, near=self.near, far=self.far,
            bg_color=self.bg_color, lowering=self.lowering, window=window, big_tiers=tiers,
            tile=self.tile, capacity=self.capacity, with_depth=with_depth)


def default_window(radius: str, footprint: float, paper_R: float, width: int) -> int:
    """Scatter window (px per axis) that holds a sphere grown 1.4x over its source-view size.

    A sphere's reach at the source view is max(1.02 s, 0.75) px for the "pixel" rule (0.75 px
    from Pulsar's tiny-sphere rule; 2% margin for off-axis ellipses), and about
    R W / 2 / cos(theta) px for the "paper" rule. For the pixel rule the window also holds a
    1.4x growth (a camera that moves 30% of the way to the point). A reach r touches at most
    ceil(2 r) pixels per axis. Spheres that outgrow the window go to the rasterizer's wider
    tiers; what fits no tier is clipped and counted in its overflow.
    """
    if radius == "pixel":
        reach = max(1.02 * footprint * 1.4, 0.75)
    else:  # the paper's rule: ~R W / 2 px at the source view, x1.7 in the corners of a
        # ~100 degree lens; the scatter lowering's wider tiers take the spheres that grow
        reach = max(1.02 * paper_R * width / 2 * 1.7, 0.75)
    return max(2, math.ceil(2 * reach - 1e-9))


class Compensated(NamedTuple):
    """Output of :func:`compensate` (F = number of future frames).

    Attributes:
      images: (F, H, W, 3) float32 predicted frames, holes filled.
      holes: (F, H, W) bool, pixels that no point covered.
      poses: (F, 4, 4) camera-to-world poses the frames were rendered at.
    """

    images: Array
    holes: Array
    poses: Array


class CompensatedInfo(NamedTuple):
    """Everything :func:`compensate` computed, for inspection (``return_info=True``).

    Attributes:
      raw: (F, H, W, 3) renders before hole filling.
      depth: (F, H, W) expected depth of each render (0 in holes).
      source_depth: (H, W) depth the cloud was lifted from, after filling.
      overflow: (F,) rasterizer overflow counts.
    """

    raw: Array
    depth: Array
    source_depth: Array
    overflow: Array


def default_params(gamma: float = DEFAULT_GAMMA, depth_params=None) -> dict:
    """The pipeline's learnable parameters, as a plain dict pytree."""
    return {"gamma": jnp.asarray(gamma, jnp.float32), "depth": depth_params}


def as_float_image(rgb: Array) -> Array:
    """uint8 [0, 255] or float [0, 1] image -> float32 [0, 1]."""
    if jnp.issubdtype(rgb.dtype, jnp.integer):
        return rgb.astype(jnp.float32) / 255.0
    return rgb.astype(jnp.float32)


def target_poses(config: PipelineConfig, target) -> Array:
    """(F, 4, 4) camera poses of a :class:`PoseTarget` or :class:`KinematicPlan`."""
    if isinstance(target, PoseTarget):
        return jnp.asarray(target.T_world_camera, jnp.float32)
    if isinstance(target, KinematicPlan):
        return kinematics.rollout_cameras(
            target.state0, target.command_times, target.commands, target.display_times,
            target.T_base_camera, target.mu, target.eta, config.substeps, config.integrator
        ).astype(jnp.float32)
    raise TypeError(f"target must be a PoseTarget or KinematicPlan, got {type(target)}")


def source_depth(params, config: PipelineConfig, rgb: Array, depth: Array | None,
                 K: Array, T_world_camera: Array) -> tuple[Array, Array]:
    """Depth to lift the frame with: the sensor's (filled by policy) or the network's.

    Returns:
      (depth, keep): (H, W) metric depth and (H, W) bool of pixels to lift.
    """
    if depth is not None:
        return fill.fill_depth(jnp.asarray(depth, jnp.float32), config.depth_fill, K,
                               T_world_camera[:3, :3])
    if config.depth_model is None or params.get("depth") is None:
        raise ValueError("no depth given and no depth network configured "
                         "(PipelineConfig.depth_model and params['depth'])")
    from jaxcomp.models.depth import predict_depth

    d = predict_depth(params["depth"], config.depth_model, rgb)
    d = jnp.clip(d, config.depth_fill.min_depth, config.depth_fill.max_depth)
    return d, jnp.ones(d.shape, bool)


def render_frames(params, config: PipelineConfig, rgb: Array, depth: Array, keep: Array,
                  K: Array, T_world_src: Array, poses: Array, with_depth: bool = False):
    """Lifts (rgb, depth) to spheres and renders them at each pose (vmapped).

    Args:
      params: pipeline params (uses "gamma").
      config: static settings.
      rgb: (H, W, 3) float32 colours.
      depth: (H, W) metric depth; keep: (H, W) bool.
      K: (3, 3) intrinsics (source and target cameras share them).
      T_world_src: (4, 4) pose of the source camera.
      poses: (F, 4, 4) target poses.
      with_depth: also accumulate expected depth.

    Returns:
      A RenderOutput with a leading F axis.
    """
    h, w = depth.shape
    pts = camera.unproject(depth, K).reshape(-1, 3)  # y = K^-1 X D
    radii = render.sphere_radii(pts, K, w, config.radius, config.footprint, config.paper_R)
    cols = rgb.reshape(-1, 3)
    valid = keep.reshape(-1) & (depth.reshape(-1) > 0)
    rcfg = config.render_config(with_depth)

    def one(T_world_dst):
        # X~ = [K|0] T_dst^-1 T_src Y, with the relative transform formed first so that large
        # world coordinates do not cost float32 precision.
        T = camera.relative_transform(T_world_src, T_world_dst)
        return render.rasterize(rcfg, params["gamma"], camera.transform_points(T, pts), cols,
                                radii, valid, K)

    return jax.vmap(one)(poses)


def fill_holes(config: PipelineConfig, images: Array, holes: Array) -> Array:
    """The inpainter slot: push-pull fill of the holes (or none)."""
    if config.hole_fill == "none":
        return images
    if config.hole_fill == "push_pull":
        return jax.vmap(lambda im, ho: push_pull_rgb(im, ho))(images, holes)
    raise ValueError(f"unknown hole_fill {config.hole_fill!r}")


def push_pull_rgb(image: Array, holes: Array) -> Array:
    """Push-pull fill of an (H, W, 3) image's holes (H, W)."""
    return fill.push_pull(image, ~holes)


def _compensate(params, config: PipelineConfig, rgb_t, depth_t, K, T_world_cam_t, target,
                return_info: bool = False):
    rgb = as_float_image(jnp.asarray(rgb_t))
    K = jnp.asarray(K, jnp.float32)
    T_src = jnp.asarray(T_world_cam_t, jnp.float32)
    depth, keep = source_depth(params, config, rgb, depth_t, K, T_src)
    poses = target_poses(config, target)
    out = render_frames(params, config, rgb, depth, keep, K, T_src, poses,
                        with_depth=return_info)
    images = fill_holes(config, out.image, out.holes)
    result = Compensated(images, out.holes, poses)
    if return_info:
        return result, CompensatedInfo(out.image, out.depth, depth, out.overflow)
    return result


@functools.partial(jax.jit, static_argnames=("config", "return_info"))
def compensate(params, config: PipelineConfig, rgb_t, depth_t_or_None, K, T_world_cam_t,
               target, return_info: bool = False):
    """Predicts the frames at future poses from the last received frame, in one jit.

    Args:
      params: dict with "gamma" () and "depth" (network weights, or None); see
        :func:`default_params`.
      config: static :class:`PipelineConfig`.
      rgb_t: (H, W, 3) last frame, uint8 or float32 in [0, 1].
      depth_t_or_None: (H, W) sensor depth [m] (0 = unknown), or None to run the network.
      K: (3, 3) intrinsics.
      T_world_cam_t: (4, 4) camera-to-world pose of the last frame.
      target: a :class:`PoseTarget` or a :class:`KinematicPlan`.
      return_info: also return a :class:`CompensatedInfo`.

    Returns:
      :class:`Compensated` (images, holes, poses), and the info when asked.
    """
    return _compensate(params, config, rgb_t, depth_t_or_None, K, T_world_cam_t, target,
                       return_info)


def _to_like(x, like, is_uint8: bool):
    x = jnp.clip(x, 0.0, 1.0)
    if is_uint8:
        x = jnp.round(x * 255.0).astype(jnp.uint8)
    if isinstance(like, np.ndarray):
        return np.asarray(x)
    return x


def reproject(rgb, depth, K, T_src, T_dst, gamma=None, radius=None, return_info: bool = False):
    """Renders an RGB-D frame from another camera pose: the one-call API.

    Args:
      rgb: (H, W, 3) uint8 or float image (numpy or jax).
      depth: (H, W) metric z-depth [m], 0 = unknown (filled by the default DepthFill policy).
      K: (3, 3) intrinsics.
      T_src: (4, 4) camera-to-world pose of the frame.
      T_dst: (4, 4) or (F, 4, 4) pose(s) to render from.
      gamma: blending temperature; None means DEFAULT_GAMMA (1e-5).
      radius: None (the default "pixel" rule with its measured footprint), a float (the
        "pixel" rule's footprint s in source pixels), "paper", or ("paper", R).
      return_info: also return a dict with "overflow", "depth" (expected depth of the render)
        and "coverage" (fraction of covered pixels).

    Returns:
      (image, holes) with the input's array type, image in the input's dtype (uint8 in, uint8
      out) and holes bool; leading F axis when T_dst is batched. With return_info, a third
      item: the info dict.
    """
    is_uint8 = np.asarray(rgb).dtype == np.uint8 if isinstance(rgb, np.ndarray) else \
        jnp.asarray(rgb).dtype == jnp.uint8
    rgb_j = jnp.asarray(rgb)
    h, w = rgb_j.shape[:2]
    kwargs: dict = {}
    if radius is None:
        kwargs = {}
    elif isinstance(radius, int | float):
        kwargs = {"radius": "pixel", "footprint": float(radius)}
    elif radius == "paper":
        kwargs = {"radius": "paper"}
    elif isinstance(radius, tuple) and len(radius) == 2 and radius[0] == "paper":
        kwargs = {"radius": "paper", "paper_R": float(radius[1])}
    else:
        raise ValueError(f"radius must be None, a float, 'paper' or ('paper', R); got {radius!r}")
    config = PipelineConfig(height=h, width=w, hole_fill="none", **kwargs)
    T_dst = jnp.asarray(T_dst, jnp.float32)
    batched = T_dst.ndim == 3
    poses = T_dst if batched else T_dst[None]
    params = default_params(DEFAULT_GAMMA if gamma is None else gamma)
    res, info = compensate(params, config, rgb_j, jnp.asarray(depth, jnp.float32), K, T_src,
                           PoseTarget(poses), return_info=True)
    image = res.images if batched else res.images[0]
    holes = res.holes if batched else res.holes[0]
    image = _to_like(image, rgb, is_uint8)
    holes = np.asarray(holes) if isinstance(rgb, np.ndarray) else holes
    if not return_info:
        return image, holes
    cov = 1.0 - res.holes.mean(axis=(-1, -2))
    extra = {"overflow": info.overflow if batched else info.overflow[0],
             "depth": info.depth if batched else info.depth[0],
             "coverage": cov if batched else cov[0]}
    if isinstance(rgb, np.ndarray):
        extra = {k: np.asarray(v) for k, v in extra.items()}
    return image, holes, extra
