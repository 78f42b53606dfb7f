"""The compensation graph: last frame -> depth -> point cloud -> future poses -> render -> fill.

``compensate`` is one ``jax.jit``: the depth network (or the sensor depth and its fill policy),
the unprojection y = K^-1 X D, the future camera poses (recorded, or rolled out from the
operator's commands with the skid-steer model), the sphere rasterizer vmapped over the future
display times, and the hole filler run without a host round trip between them.

Every learnable quantity of the graph lives in ``params``, one plain dict pytree
(:func:`default_params`)::

    {"log_gamma": (),                          # blending temperature, gamma = exp(log_gamma)
     "dynamics": {"log_mu": (), "log_eta": ()},  # slip gains of Eq. (1) of kinematics
     "depth": network weights or None,
     "inpaint": {"params", "batch_stats"}}      # the learned hole filler (only when given)

The log parametrisation keeps gamma, mu and eta positive under any optimiser step (a gamma
<= 0 has no meaning in the Pulsar blend) and makes their steps scale-free. The inputs are data
only: a :class:`KinematicPlan` holds times, commands and states, never a learnable. Everything
static (image size, lowering, policies) is in the frozen :class:`PipelineConfig`, a jit static
argument.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import camera, fill, ground, kinematics, render
from jaxcomp.errors import SequenceError

Array = jnp.ndarray

DEFAULT_GAMMA = 1e-5  # the paper's value for depth comparison and the real-time node
HOLE_FILLS = ("push_pull", "net", "none")
# Every attitude model of the rollout: kinematics' extrapolations, the recorded oracle (the
# plan's recorded_zrp) and the ground memory's placement (the plan's ground and robot). The one
# vocabulary of every command (issue 22).
ATTITUDES = kinematics.ATTITUDES + ("recorded", "ground")
GROUND_FALLBACKS = ("hold", "damped")


class PoseTarget(NamedTuple):
    """Future camera poses given directly (recorded poses, for offline evaluation).

    Attributes:
      T_world_camera: (F, 4, 4) camera-to-world poses of the frames to predict.
    """

    T_world_camera: Array


class KinematicPlan(NamedTuple):
    """Future poses from the operator's commands, rolled out with Eq. (1) of kinematics.

    Data only: the slip gains it is rolled out with are ``params["dynamics"]``.

    Attributes:
      state0: (6,) base state (x, y, theta, z, roll, pitch) at the last frame, in the world.
      command_times: (M,) command times [s] relative to the last frame (sorted).
      commands: (M, 2) (v [m/s], omega [rad/s]).
      display_times: (F,) display times [s] relative to the last frame (non-decreasing).
      T_base_camera: (4, 4) camera pose in the base frame.
      rates0: (3,) rates of (z, roll, pitch) at the last frame [m/s, rad/s], from the
        odometry (:func:`jaxcomp.kinematics.attitude_rates`; zeros where unknown); read by
        ``PipelineConfig.attitude`` "rate" and "damped".

      recorded_zrp: (F, 3) the base's recorded (z, roll, pitch) at the display times, read
        by ``attitude="recorded"`` (the offline oracle, and the recorded-attitude fit of
        ``train dynamics``), else None.
      ground: the :class:`jaxcomp.ground.GroundMemory` of the frames received up to the last
        one (never later ones), read by ``attitude="ground"``, else None.
      robot: the :class:`jaxcomp.ground.Robot` wheel geometry the base is placed with (for
        ``attitude="ground"``), else None.

    "The last frame" is the odometry the rollout starts from: the image's frame, or a later
    one where odometry arrives ahead of the video (``plan_from_sequence(odom_frame=...)``).
    """

    state0: Array
    command_times: Array
    commands: Array
    display_times: Array
    T_base_camera: Array
    rates0: Array
    recorded_zrp: Array | None = None
    ground: ground.GroundMemory | None = None
    robot: ground.Robot | None = None


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Static settings of the compensation graph.

    Attributes:
      height, width: image size [px].
      radius_rule: how sphere radii are chosen, "pixel" (each sphere s source pixels in radius,
        the default) or "paper" (R = 3e-3 of the paper); see
        :func:`jaxcomp.render.sphere_radii`.
      footprint_px: s, the "pixel" rule's radius in source pixels.
      paper_R: R of the "paper" rule.
      cover: how the radii follow the display pose: "neighbors" (the default) grows each
        sphere at each display pose until it covers the gaps to its source-grid neighbours on
        the same surface, Eq. (F1) of :func:`jaxcomp.render.cover_radii` (the source view's
        grid, stretched by the motion, otherwise opens into pinholes); "none" keeps the
        source-view radius of ``radius_rule`` at every pose (the rule before issue 23).
      cover_tol: the "neighbors" rule's same-surface test: neighbours whose source depths
        differ by more than this fraction are an occlusion edge, whose gap stays a hole.
      cover_max: the "neighbors" rule's largest growth factor.
      depth_fill: policy for unknown sensor depth.
      hole_fill: "push_pull" (pyramid fill of the render's holes), "net" (the learned
        inpainter, ``inpaint_model`` with weights ``params["inpaint"]``) or "none".
      substeps: integration steps per display interval of the kinematic rollout.
      integrator: "arc" (exact per step) or "euler".
      kinematics: the planar rollout, one of :data:`jaxcomp.kinematics.KINEMATICS`:
        "skid-steer" (Eq. (1) with the slip gains of ``params["dynamics"]``, the default) or
        "decomp-node" (the reference node's hand-tuned Euler scheme,
        :func:`jaxcomp.kinematics.rollout_decomp_node`, a baseline: it reads no slip gains,
        ``substeps`` nor ``integrator``, and holds z, roll and pitch as the node does, so it
        needs ``attitude="hold"``).
      attitude: how the rollout predicts (z, roll, pitch), one of :data:`ATTITUDES`: "hold"
        the last odometry's (the default), "rate" extrapolate its rates, "damped" a rate
        decaying with time constant ``attitude_tau`` (see
        :func:`jaxcomp.kinematics.extrapolate_attitude`), "recorded" the plan's recorded
        attitude (an oracle), "ground" the base placed on the plan's ground memory
        (:func:`ground_attitude`).
      attitude_tau: tau [s] of "damped", > 0.
      ground: the :class:`jaxcomp.ground.GroundConfig` of the memory ``attitude="ground"``
        reads and :func:`prepare_frame` fuses (None: the default one, set when the attitude
        is "ground").
      ground_fallback: what ``attitude="ground"`` blends towards where the memory has not
        seen the ground under the wheels: "hold" or "damped".
      near, far: renderer depth normalisation [m] (far >= 1.8 depth_fill.far_depth).
      bg_color: colour of holes when ``hole_fill="none"``.
      lowering: rasterizer lowering ("auto", "scatter" or "tiled").
      window, tile, capacity: rasterizer capacities (see RenderConfig).
      depth_model: a :class:`jaxcomp.models.depth.DepthConfig` when depth comes from the
        network (params["depth"] then holds its weights), else None.
      inpaint_model: a :class:`jaxcomp.models.inpaint.InpaintConfig` for ``hole_fill="net"``
        (params["inpaint"] then holds its variables), else None.
      refine_band: with ``hole_fill="net"``, a ring of this many pixels around the holes is
        blended towards the network's output too (weight falling linearly from 1 at the hole
        to 0 past the ring; see :func:`jaxcomp.models.inpaint.composite`); 0: only hole
        pixels change.
      inpaint_scale: with ``hole_fill="net"``, the network runs at 1/s of the image's sides
        (inputs area-averaged over s x s blocks, its output bilinearly upsampled and
        composited into the full-size holes): a network trained at 320x180 sees a 1280x720
        render at the scale it learned (its receptive field is in pixels) at 1/16 of the
        cost (issue 23). 1: the full size. :func:`jaxcomp.graph.inpaint_scale_for` picks it
        from the size the network was trained at.
    """

    height: int
    width: int
    radius_rule: str = "pixel"
    footprint_px: float = render.DEFAULT_FOOTPRINT
    paper_R: float = render.PAPER_R
    cover: str = "neighbors"
    cover_tol: float = render.DEFAULT_COVER_TOL
    cover_max: float = render.DEFAULT_COVER_MAX
    depth_fill: fill.DepthFill = fill.DepthFill()
    hole_fill: str = "push_pull"
    substeps: int = 8
    integrator: str = "arc"
    attitude: str = "hold"
    attitude_tau: float = kinematics.DEFAULT_ATTITUDE_TAU
    # After every default that reads the kinematics module: in the class body this name is
    # the field's from here on.
    kinematics: str = "skid-steer"
    ground: Any = None
    ground_fallback: str = "hold"
    near: float = 0.05
    far: float = 100.0
    bg_color: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lowering: str = "auto"
    window: int = 0  # 0: derived from the radius rule (see render_config)
    tile: int = 16
    capacity: int = 768
    depth_model: Any = None
    inpaint_model: Any = None
    refine_band: int = 0
    inpaint_scale: int = 1

    def __post_init__(self):
        # The far plane's corner rays are up to ~1.7x longer than its depth; past `far` the
        # normalised depth of (B3) leaves [0, 1] and the blend misorders the sky.
        if self.far < 1.8 * self.depth_fill.far_depth:
            raise ValueError(f"PipelineConfig.far ({self.far}) must be at least 1.8x "
                             f"depth_fill.far_depth ({self.depth_fill.far_depth})")
        if self.hole_fill not in HOLE_FILLS:
            raise ValueError(f"unknown hole_fill {self.hole_fill!r}; one of "
                             f"{', '.join(HOLE_FILLS)}")
        if isinstance(self.inpaint_scale, bool) or not isinstance(
                self.inpaint_scale, int | np.integer) or not 1 <= self.inpaint_scale <= 16:
            raise ValueError(f"PipelineConfig.inpaint_scale must be an integer in 1..16, got "
                             f"{self.inpaint_scale!r}")
        if self.hole_fill == "net" and self.inpaint_model is None:
            raise ValueError("hole_fill='net' needs PipelineConfig.inpaint_model (an "
                             "InpaintConfig; its weights go in params['inpaint'])")
        if isinstance(self.refine_band, bool) or not isinstance(self.refine_band,
                                                                int | np.integer) \
                or self.refine_band < 0:
            raise ValueError(f"PipelineConfig.refine_band must be an integer >= 0, got "
                             f"{self.refine_band!r}")
        if self.radius_rule not in ("pixel", "paper"):
            raise ValueError(f"unknown radius rule {self.radius_rule!r}")
        if self.cover not in render.COVER_RULES:
            raise ValueError(f"unknown cover rule {self.cover!r}; one of "
                             f"{', '.join(render.COVER_RULES)}")
        if not (math.isfinite(self.cover_tol) and self.cover_tol >= 0):
            raise ValueError(f"PipelineConfig.cover_tol must be a finite number >= 0, got "
                             f"{self.cover_tol}")
        if not (math.isfinite(self.cover_max) and self.cover_max >= 1):
            raise ValueError(f"PipelineConfig.cover_max must be a finite number >= 1, got "
                             f"{self.cover_max}")
        if self.attitude not in ATTITUDES:
            raise ValueError(f"unknown attitude model {self.attitude!r}; one of "
                             f"{', '.join(ATTITUDES)}")
        if self.kinematics not in kinematics.KINEMATICS:
            raise ValueError(f"unknown kinematics {self.kinematics!r}; one of "
                             f"{', '.join(kinematics.KINEMATICS)}")
        if self.kinematics == "decomp-node" and self.attitude != "hold":
            raise ValueError(f"kinematics='decomp-node' holds z, roll and pitch (the reference "
                             f"node's rollout); attitude must be 'hold', got {self.attitude!r}")
        if self.attitude == "ground" and self.ground is None:
            object.__setattr__(self, "ground", ground.GroundConfig())
        if self.ground is not None and not isinstance(self.ground, ground.GroundConfig):
            raise ValueError(f"PipelineConfig.ground must be a GroundConfig or None, got "
                             f"{type(self.ground).__name__}")
        if self.ground_fallback not in GROUND_FALLBACKS:
            raise ValueError(f"unknown ground_fallback {self.ground_fallback!r}; one of "
                             f"{', '.join(GROUND_FALLBACKS)}")
        if not (math.isfinite(self.attitude_tau) and self.attitude_tau > 0):
            raise ValueError(f"PipelineConfig.attitude_tau must be a finite number > 0, got "
                             f"{self.attitude_tau}")

    def render_config(self, with_depth: bool = False) -> render.RenderConfig:
        """The rasterizer settings this pipeline uses."""
        window = self.window or default_window(self.radius_rule, self.footprint_px, self.paper_R,
                                               self.width)
        # Wider tiers for the spheres the camera approaches (see rasterize_scatter); what
        # overflows a tier spills into the wider ones, and a sphere clipped to a block keeps
        # its middle. Spheres that grow to cover their neighbours (F1) need more room, most
        # of all those spaced over 2 px apart (a clipped 2 px block leaves gaps there), so the
        # 3 px tier stays and two wider ones are added (docs/renderer.md: a larger 3 px tier
        # gained ~0.5% of hole area at 0.6 s of driving for ~8% of the render's time).
        if self.radius_rule == "pixel" and self.cover == "neighbors":
            tiers = ((window + 1, 16), (2 * window + 1, 64), (5 * window, 512))
        elif self.radius_rule == "pixel":
            tiers = ((window + 1, 16), (4 * window, 256))
        else:
            tiers = ((2 * window, 16), (4 * window, 256))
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


def command_window(cmd_times: np.ndarray, cmd_values: np.ndarray, t_now: float, t_end: float,
                   size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The commands a rollout from ``t_now`` to ``t_end`` reads, with one static shape.

    The command in effect at ``t_now`` (the last one sent at or before it, or the first) and
    every later one sent up to ``t_end`` (what the operator knows at ``t_end``: commands carry
    no delay), with times relative to ``t_now``. Padding repeats the last command at its own
    time, which a zero-order hold reads the same, so that every window has one shape (one
    compilation).

    Args:
      cmd_times: (M,) float64 absolute command times [s], sorted.
      cmd_values: (M, 2) float64 (v, omega).
      t_now: time of the frame the rollout starts from [s].
      t_end: the latest display time [s].
      size: pad to this many commands (None: no padding).

    Returns:
      (times, values): (S,) float64 relative times and (S, 2) float64 commands.

    Raises:
      ValueError: the window holds more than ``size`` commands, or there are no commands.
    """
    if len(cmd_times) == 0:
        raise ValueError("no commands to roll the robot forward with")
    i0 = max(int(np.searchsorted(cmd_times, t_now, side="right")) - 1, 0)
    i1 = max(int(np.searchsorted(cmd_times, t_end, side="right")), i0 + 1)
    times = np.asarray(cmd_times[i0:i1], np.float64) - t_now
    values = np.asarray(cmd_values[i0:i1], np.float64)
    if size is not None:
        if size < len(times):
            raise ValueError(f"command window of {len(times)} does not fit size {size}")
        pad = size - len(times)
        times = np.concatenate([times, np.repeat(times[-1:], pad)])
        values = np.concatenate([values, np.repeat(values[-1:], pad, axis=0)])
    return times, values


def command_window_size(cmd_times: np.ndarray, spans) -> int:
    """The static window size that holds the :func:`command_window` of every (t_now, t_end)
    in ``spans``, rounded up to a multiple of 8 so that similar command rates share one
    compilation."""
    n = 1
    for t_now, t_end in spans:
        i0 = max(int(np.searchsorted(cmd_times, t_now, side="right")) - 1, 0)
        i1 = max(int(np.searchsorted(cmd_times, t_end, side="right")), i0 + 1)
        n = max(n, i1 - i0)
    return int(8 * math.ceil(n / 8))


def plan_from_sequence(seq, frame: int, display_times: np.ndarray,
                       t_known: float | None = None, window: int | None = None,
                       commands: tuple[np.ndarray, np.ndarray] | None = None,
                       odom_frame: int | None = None, recorded_poses: np.ndarray | None = None,
                       memory=None, robot=None) -> KinematicPlan:
    """The :class:`KinematicPlan` that rolls a recorded robot forward from one of its frames.

    The rollout starts from the odometry of ``odom_frame`` (default: ``frame``, the image's):
    its base state ``planar_from_pose(T_world_camera @ inv(T_base_camera))`` (x, y, theta
    integrated; z, roll, pitch held or extrapolated), the rates of (z, roll, pitch) there as
    the backward difference from the frame before it (zeros at frame 0), and the
    :func:`command_window` from its time to ``t_known``. A later ``odom_frame`` is odometry that
    arrived ahead of the video: the image, and its pose as :func:`compensate`'s source pose,
    stay those of ``frame``.

    Args:
      seq: a :class:`jaxcomp.data.Sequence` (poses, timestamps, meta.T_base_camera, commands).
      frame: index of the image frame.
      display_times: (F,) display times [s] relative to ``frame``'s time, non-decreasing; none
        before ``odom_frame``'s time.
      t_known: absolute time [s] up to which commands are known (default: the last display
        time).
      window: static command window size (None: no padding).
      commands: ``seq.commands()`` if already read, to avoid copying them per call.
      odom_frame: index of the odometry the rollout starts from (default ``frame``).
      recorded_poses: (F, 4, 4) the recorded camera poses at the display times, for
        ``attitude="recorded"`` (the plan's ``recorded_zrp``), or None.
      memory: the :class:`jaxcomp.ground.GroundMemory` of the frames up to ``odom_frame``, for
        ``attitude="ground"``, or None.
      robot: the :class:`jaxcomp.ground.Robot` geometry (with ``memory``), or None.

    Returns:
      The plan, float32 numpy leaves; its times are relative to ``odom_frame``'s time.

    Raises:
      ValueError: a display time before ``odom_frame``'s time, or ``odom_frame`` outside the
        sequence.
      SequenceError: the sequence has no commands (sequence.json's ``"has_commands": false``).
    """
    if not getattr(seq, "has_commands", True):
        raise SequenceError(f"{seq.path}: the sequence has no commands (sequence.json: "
                            "has_commands false); kinematic poses roll the robot forward with "
                            "them")
    odom = frame if odom_frame is None else int(odom_frame)
    if not 0 <= odom < len(seq.timestamps):
        raise ValueError(f"odom_frame {odom} outside the sequence's {len(seq.timestamps)} "
                         "frames")
    cmd_times, cmd_values = seq.commands() if commands is None else commands
    ts = np.asarray(seq.timestamps, np.float64)
    lead = float(ts[odom] - ts[frame])
    display_times = np.asarray(display_times, np.float64) - lead
    if display_times.size and display_times[0] < 0:
        raise ValueError(f"display time {display_times[0] + lead:g} s is before the odometry "
                         f"of frame {odom} ({lead:g} s after frame {frame})")
    t_odom = float(ts[odom])
    t_known = t_odom + float(display_times[-1]) if t_known is None else float(t_known)
    ctimes, cvals = command_window(cmd_times, cmd_values, t_odom, t_known, window)
    T_bc = np.asarray(seq.meta.T_base_camera, np.float64)
    inv_bc = np.linalg.inv(T_bc)
    f32 = np.float32

    def state(i: int) -> np.ndarray:
        T_wb = np.asarray(seq.poses[i], np.float64) @ inv_bc
        return np.asarray(camera.planar_from_pose(np.asarray(T_wb, f32)), f32)

    state0 = state(odom)
    rates0 = np.zeros(3, f32) if odom == 0 else np.asarray(
        kinematics.attitude_rates(state(odom - 1), state0, f32(ts[odom] - ts[odom - 1])), f32)
    zrp = None
    if recorded_poses is not None:
        T_wb = np.asarray(recorded_poses, np.float64) @ inv_bc
        zrp = np.asarray(camera.planar_from_pose(np.asarray(T_wb, f32)), f32)[:, 3:]
    return KinematicPlan(state0=state0, command_times=ctimes.astype(f32),
                         commands=cvals.astype(f32), display_times=display_times.astype(f32),
                         T_base_camera=T_bc.astype(f32), rates0=rates0, recorded_zrp=zrp,
                         ground=memory, robot=robot)


class SequenceGround:
    """The ground memory of a recorded sequence, fused frame by frame in order: causal.

    ``upto(t)`` is the memory of frames 0..t exactly (each frame's own recorded pose and raw
    depth, its time relative to frame 0), whatever was asked before: later frames are never
    read, so a prediction from frame t sees only what had been received by then. Calls with
    a non-decreasing t fuse each frame once; an earlier t starts again from an empty memory.

    Args:
      config: a :class:`PipelineConfig` with ``ground`` set.
      seq: a :class:`jaxcomp.data.Sequence` (timestamps, poses, meta.K, depth(i)).
      depth: callable i -> (H, W) depth of frame i (default: ``seq.depth(i)``, the sensor's;
        a network's depth for sequences without one).
      dtype: the memory's float dtype.

    Raises:
      SequenceError: a frame has no depth.
    """

    def __init__(self, config: PipelineConfig, seq, depth=None, dtype=np.float32):
        if config.ground is None:
            raise ValueError("a ground memory needs PipelineConfig.ground (attitude='ground')")
        self.config, self.seq, self.dtype = config, seq, dtype
        self._depth = depth if depth is not None else seq.depth
        self._ts = np.asarray(seq.timestamps, np.float64)
        self._K = np.asarray(seq.meta.K, dtype)
        self._next = 0
        self._memory = None

    def upto(self, t: int) -> ground.GroundMemory:
        """The memory after fusing frames 0..t (device arrays)."""
        t = int(t)
        if not 0 <= t < len(self._ts):
            raise ValueError(f"frame {t} outside the sequence's {len(self._ts)} frames")
        if t < self._next - 1:
            self._next, self._memory = 0, None
        while self._next <= t:
            i = self._next
            T = np.asarray(self.seq.poses[i], self.dtype)
            if self._memory is None:
                self._memory = init_ground(self.config, T, 0.0, self.dtype)
            d = self._depth(i)
            if d is None:
                raise SequenceError(f"{getattr(self.seq, 'path', 'the sequence')}: frame {i} "
                                    "has no depth for the ground memory")
            self._memory = fuse_ground(self.config, self._memory, np.asarray(d, self.dtype),
                                       self._K, T, self.dtype(self._ts[i] - self._ts[0]))
            self._next += 1
        return self._memory


class Compensated(NamedTuple):
    """Output of :func:`compensate` (F = number of future frames).

    Attributes:
      images: (F, H, W, 3) predicted frames, holes filled (float32; float64 with float64
        params).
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


def default_params(gamma: float | None = DEFAULT_GAMMA, depth_params=None, mu: float = 1.0,
                   eta: float = 1.0, inpaint_params=None) -> dict:
    """The pipeline's learnable parameters, as a plain dict pytree (see the module docstring).

    Args:
      gamma: blending temperature (> 0); None is :data:`DEFAULT_GAMMA`. Which gamma a graph
        runs at (given, the filler's, a dynamics file's) is :func:`jaxcomp.graph.build`'s rule.
      depth_params: the depth network's weights, or None for sensor depth.
      mu, eta: slip gains of Eq. (1) (> 0); 1, 1 is the paper's Dubins car.
      inpaint_params: the inpainter's variables ``{"params", "batch_stats"}`` (for
        ``hole_fill="net"``), or None.

    Returns:
      {"log_gamma": () float32, "dynamics": {"log_mu", "log_eta"}: () float32, "depth": ...},
      and "inpaint" only when ``inpaint_params`` is given (so that the tree of a pipeline
      without the network stays the same).

    Raises:
      ValueError: gamma, mu or eta is not a finite positive number.
    """
    gamma = DEFAULT_GAMMA if gamma is None else gamma
    for name, v in (("gamma", gamma), ("mu", mu), ("eta", eta)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {float(v)}")
    f32 = jnp.float32
    params = {"log_gamma": jnp.log(jnp.asarray(gamma, f32)),
              "dynamics": {"log_mu": jnp.log(jnp.asarray(mu, f32)),
                           "log_eta": jnp.log(jnp.asarray(eta, f32))},
              "depth": depth_params}
    if inpaint_params is not None:
        params["inpaint"] = inpaint_params
    return params


def gamma_of(params) -> Array:
    """() the blending temperature gamma = exp(params["log_gamma"])."""
    return jnp.exp(params["log_gamma"])


def slip_gains(params) -> tuple[Array, Array]:
    """() mu and () eta of Eq. (1), from params["dynamics"]."""
    dyn = params["dynamics"]
    return jnp.exp(dyn["log_mu"]), jnp.exp(dyn["log_eta"])


def as_float_image(rgb: Array, dtype=jnp.float32) -> Array:
    """uint8 [0, 255] or float [0, 1] image -> ``dtype`` in [0, 1]."""
    if jnp.issubdtype(rgb.dtype, jnp.integer):
        return rgb.astype(dtype) / 255.0
    return rgb.astype(dtype)


def ground_attitude(config: PipelineConfig, plan: KinematicPlan, planar: Array,
                    fallback: Array) -> Array:
    """(F, 3) (z, roll, pitch) of the base placed on the plan's ground memory.

    The odometry's attitude at the last frame is measured; what the ground predicts best is
    its change. With P(s) = :func:`jaxcomp.ground.place` of the base at planar state s (its
    z, roll, pitch and confidences c), s0 the last frame's and s(t) the rolled-out one,

        zrp(t) = zrp0 + c (P(s(t)) - P(s0)) + (1 - c) (fallback(t) - zrp0),         (G1)

    c = c(s0) c(s(t)) per term. Where both placements are seen the change is added to the
    measured attitude: on flat ground P is constant and (G1) is ``hold``, and on a world whose
    attitude does not follow its ground (the flat synthetic world's random terrain motion) the
    ground's change is still its own, so (G1) still holds what the odometry measured. Where
    either is unseen (the first metre of a drive: the camera sees the ground from about 0.6 m
    ahead, so the ground under the present wheels was seen a second before), the fallback.
    Finite and differentiable in s (so in mu and eta) everywhere.

    Tried and not used (issue 22): reading roll and pitch from the memory absolutely where
    only the future contacts are seen (it helps at a drive's start on uneven ground and loses
    to hold by decibels on a flat world whose attitude the ground does not set), and a trust
    factor from how well the memory explained the recorded attitude changes of the last
    frames (it moved the flat world only part of the way back to hold and cost uneven ground
    much of its gain).

    Args:
      config: the pipeline's settings (``ground``: the memory's).
      plan: the plan (its ``ground`` memory, ``robot`` geometry and state0).
      planar: (F, 3) the rolled-out base (x, y, theta) at the display times.
      fallback: (F, 3) the fallback model's (z, roll, pitch) at the display times.

    Returns:
      (F, 3) in ``planar``'s dtype.
    """
    if plan.ground is None or plan.robot is None:
        raise ValueError("attitude='ground' needs the plan's ground memory and robot geometry "
                         "(KinematicPlan.ground, KinematicPlan.robot)")
    dtype = planar.dtype
    mem = jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(
        jnp.asarray(a).dtype, jnp.floating) else jnp.asarray(a), plan.ground)
    robot = ground.Robot(*(jnp.asarray(v, dtype) for v in plan.robot))
    s0 = jnp.asarray(plan.state0, dtype)
    z0, r0, p0, c0 = ground.place(config.ground, mem, s0[:3], robot)
    z1, r1, p1, c1 = ground.place(config.ground, mem, planar, robot)
    zrp0 = s0[3:]
    delta = jnp.stack([z1 - z0, r1 - r0, p1 - p0], -1)
    conf = c1 * c0
    return zrp0 + conf * delta + (1.0 - conf) * (fallback - zrp0)


def target_poses(params, config: PipelineConfig, target, dtype=jnp.float32) -> Array:
    """(F, 4, 4) camera poses of a :class:`PoseTarget` or of a :class:`KinematicPlan` rolled
    out with the slip gains of ``params["dynamics"]``.

    The one rollout of every front end (training, adaptation, evaluation, the live feed): the
    base's (x, y, theta) by Eq. (1) of :mod:`jaxcomp.kinematics`, its (z, roll, pitch) by
    ``config.attitude``: extrapolated from the plan's state0 and rates0 ("hold", "rate",
    "damped"), the plan's ``recorded_zrp`` ("recorded"), or :func:`ground_attitude`
    ("ground"). With ``config.kinematics="decomp-node"`` the (x, y, theta) are the reference
    node's hand-tuned rollout instead (:func:`jaxcomp.kinematics.rollout_decomp_node`; the
    slip gains are not read) and the attitude is held.
    """
    if isinstance(target, PoseTarget):
        return jnp.asarray(target.T_world_camera, dtype)
    if not isinstance(target, KinematicPlan):
        raise TypeError(f"target must be a PoseTarget or KinematicPlan, got {type(target)}")
    mu, eta = slip_gains(params)
    dtype_r = jnp.result_type(float)  # the rollout's float (float64 under x64), as before
    state0 = jnp.asarray(target.state0, dtype_r)
    times = jnp.asarray(target.display_times, dtype_r)
    if config.kinematics == "decomp-node":
        planar = kinematics.rollout_decomp_node(state0[:3], target.command_times,
                                                target.commands, times).astype(dtype_r)
    else:
        planar = kinematics.rollout_planar(state0[:3], target.command_times, target.commands,
                                           times, mu, eta, config.substeps,
                                           config.integrator).astype(dtype_r)
    rates0 = jnp.asarray(target.rates0, dtype_r)
    att = config.attitude
    if att in kinematics.ATTITUDES:
        zrp = kinematics.extrapolate_attitude(state0[3:], rates0, times, att,
                                              config.attitude_tau)
    elif att == "recorded":
        if target.recorded_zrp is None:
            raise ValueError("attitude='recorded' needs the plan's recorded_zrp (the recorded "
                             "target frames' z, roll, pitch)")
        zrp = jnp.asarray(target.recorded_zrp, dtype_r)
    else:  # "ground"
        fallback = kinematics.extrapolate_attitude(state0[3:], rates0, times,
                                                   config.ground_fallback,
                                                   config.attitude_tau)
        zrp = ground_attitude(config, target, planar, fallback)
    T_wb = camera.pose_from_planar(planar[:, 0], planar[:, 1], planar[:, 2], zrp[:, 0],
                                   zrp[:, 1], zrp[:, 2])
    return camera.camera_pose(T_wb, jnp.asarray(target.T_base_camera, T_wb.dtype)).astype(dtype)


def recorded_attitude(poses: Array, T_base_camera: Array) -> Array:
    """(..., 3) the base's (z, roll, pitch) of recorded camera poses (..., 4, 4): what
    ``KinematicPlan.recorded_zrp`` holds for the "recorded" attitude."""
    poses = jnp.asarray(poses)
    T_bc = jnp.asarray(T_base_camera, poses.dtype)
    return camera.planar_from_pose(poses @ camera.inverse(T_bc))[..., 3:]


def source_depth(params, config: PipelineConfig, rgb: Array, depth: Array | None,
                 K: Array, T_world_camera: Array) -> tuple[Array, Array]:
    """Depth to lift the frame with: the sensor's (filled by policy) or the network's.

    Returns:
      (depth, keep): (H, W) metric depth and (H, W) bool of pixels to lift.
    """
    if depth is not None:
        return fill.fill_depth(jnp.asarray(depth, K.dtype), config.depth_fill, K,
                               T_world_camera[:3, :3])
    if config.depth_model is None or params.get("depth") is None:
        raise ValueError("no depth given and no depth network configured "
                         "(PipelineConfig.depth_model and params['depth'])")
    # local: start-up time (flax: only a network depth or fill needs the models)
    from jaxcomp.models.depth import predict_depth

    d = predict_depth(params["depth"], config.depth_model, rgb)
    d = jnp.clip(d, config.depth_fill.min_depth, config.depth_fill.max_depth)
    return d, jnp.ones(d.shape, bool)


class PreparedFrame(NamedTuple):
    """The receiver stage's output: one frame lifted to spheres, ready to render from any pose.

    What :func:`prepare_frame` computes once per received frame (the depth network or the sensor
    depth and its fill policy, then y = K^-1 X D) so that :func:`display_frame` can render it
    at every display tick without redoing it (N = H W, one sphere per pixel).

    Attributes:
      points: (N, 3) sphere centres in the source camera frame [m] (rendering forms the
        source-to-target transform first, so world coordinates never cost float32 precision).
      colors: (N, 3) colours in [0, 1] (the source image, row-major; its (H, W, 3) view is
        what the learned hole filler sees as I_t).
      radii: (N,) sphere radii [m].
      valid: (N,) bool, spheres that exist (depth known and kept by the fill policy).
      depth: (H, W) the depth the cloud was lifted from, after filling.
      K: (3, 3) intrinsics (the source and the display cameras share them).
      T_world_camera: (4, 4) camera-to-world pose of the source frame.
      frame_features: with the learned hole filler, the frame stream's encoder levels of
        the source image (:func:`jaxcomp.models.inpaint.encode_frame`), which every display
        tick of this frame shares; else None.
    """

    points: Array
    colors: Array
    radii: Array
    valid: Array
    depth: Array
    K: Array
    T_world_camera: Array
    frame_features: tuple[Array, ...] | None = None


def lift_cloud(config: PipelineConfig, rgb: Array, depth: Array, keep: Array, K: Array,
               T_world_src: Array) -> PreparedFrame:
    """(rgb, depth) to one sphere per pixel: centres y = K^-1 X D, colours, radii, validity.

    Args:
      config: static settings (the radius rule).
      rgb: (H, W, 3) float colours in [0, 1].
      depth: (H, W) metric depth; keep: (H, W) bool of pixels to lift.
      K: (3, 3) intrinsics.
      T_world_src: (4, 4) pose of the source camera.

    Returns:
      The :class:`PreparedFrame`.
    """
    w = depth.shape[1]
    pts = camera.unproject(depth, K).reshape(-1, 3)  # y = K^-1 X D
    radii = render.sphere_radii(pts, K, w, config.radius_rule, config.footprint_px,
                                config.paper_R)
    cols = rgb.reshape(-1, 3)
    valid = keep.reshape(-1) & (depth.reshape(-1) > 0)
    return PreparedFrame(pts, cols, radii, valid, depth, K, T_world_src)


def render_cloud(params, config: PipelineConfig, cloud: PreparedFrame, poses: Array,
                 with_depth: bool = False):
    """Renders a prepared cloud at each pose (vmapped over poses).

    With ``config.cover = "neighbors"`` the radii follow each pose (Eq. (F1) of
    :func:`jaxcomp.render.cover_radii`); with "none" they are the cloud's.

    Args:
      params: pipeline params (uses "log_gamma").
      config: static settings.
      cloud: the :class:`PreparedFrame`.
      poses: (F, 4, 4) target camera-to-world poses.
      with_depth: also accumulate expected depth.

    Returns:
      A RenderOutput with a leading F axis.
    """
    rcfg = config.render_config(with_depth)
    shape = cloud.depth.shape

    def one(T_world_dst):
        # X~ = [K|0] T_dst^-1 T_src Y, with the relative transform formed first so that large
        # world coordinates do not cost float32 precision.
        T = camera.relative_transform(cloud.T_world_camera, T_world_dst)
        pts = camera.transform_points(T, cloud.points)
        radii = cloud.radii
        if config.cover == "neighbors":
            # The source grid as the display sees it: close its gaps (F1).
            radii = render.cover_radii(pts, radii, cloud.valid, cloud.points[:, 2], shape,
                                       config.cover_tol, config.cover_max)
        return render.rasterize(rcfg, gamma_of(params), pts, cloud.colors, radii, cloud.valid,
                                cloud.K)

    return jax.vmap(one)(poses)


def render_frames(params, config: PipelineConfig, rgb: Array, depth: Array, keep: Array,
                  K: Array, T_world_src: Array, poses: Array, with_depth: bool = False):
    """Lifts (rgb, depth) to spheres and renders them at each pose (vmapped).

    Args:
      params: pipeline params (uses "log_gamma").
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
    cloud = lift_cloud(config, rgb, depth, keep, K, T_world_src)
    return render_cloud(params, config, cloud, poses, with_depth)


def fill_holes(config: PipelineConfig, images: Array, holes: Array, params=None,
               rgb: Array | None = None, depth: Array | None = None,
               frame_features=None) -> Array:
    """The inpainter slot: push-pull or the learned network fills the holes (or nothing).

    Args:
      config: static settings (``hole_fill``, ``inpaint_model``, ``refine_band``).
      images: (F, H, W, 3) raw renders.
      holes: (F, H, W) bool.
      params: pipeline params (``params["inpaint"]`` for "net").
      rgb: (H, W, 3) the source frame I_t in [0, 1] (for "net").
      depth: (F, H, W) expected depth of the renders (for a net with ``depth_input``).
      frame_features: :func:`frame_features` of ``rgb`` (for "net"; optional, the same
        result).

    Returns:
      (F, H, W, 3) filled images, in ``images``' dtype.
    """
    if config.hole_fill == "none":
        return images
    if config.hole_fill == "push_pull":
        return jax.vmap(lambda im, ho: push_pull_rgb(im, ho))(images, holes)
    if config.hole_fill == "net":
        return net_fill(params, config, rgb, images, holes, depth, frame_features)
    raise ValueError(f"unknown hole_fill {config.hole_fill!r}")


def _inpaint_variables(params):
    variables = params.get("inpaint") if params is not None else None
    if variables is None:
        raise ValueError("hole_fill='net' needs the inpainter's variables in "
                         "params['inpaint'] (default_params(inpaint_params=...))")
    return variables


def frame_features(params, config: PipelineConfig, rgb: Array) -> tuple[Array, ...] | None:
    """What the hole filler needs of the source frame alone, once per frame.

    Args:
      params: pipeline params (``params["inpaint"]`` for "net").
      config: static settings.
      rgb: (H, W, 3) the source frame I_t in [0, 1].

    Returns:
      The learned filler's frame-stream encoder levels
      (:func:`jaxcomp.models.inpaint.encode_frame`); None for the other fillers.
    """
    if config.hole_fill != "net":
        return None
    # local: start-up time (flax: only a network depth or fill needs the models)
    from jaxcomp.models.inpaint import encode_frame

    return encode_frame(_inpaint_variables(params), config.inpaint_model,
                        _area_down(rgb[None], config.inpaint_scale)[0])


def _area_down(x: Array, s: int) -> Array:
    """(B, H, W, C) -> (B, ceil(H/s), ceil(W/s), C): the mean of each s x s block (the last
    blocks edge-padded); ``s`` static, 1 returns ``x``."""
    if s == 1:
        return x
    b, h, w, c = x.shape
    x = jnp.pad(x, ((0, 0), (0, -h % s), (0, -w % s), (0, 0)), mode="edge")
    return x.reshape(b, x.shape[1] // s, s, x.shape[2] // s, s, c).mean((2, 4))


def net_inputs(config: PipelineConfig, rgb: Array, images: Array, holes: Array,
               depth: Array | None = None):
    """What the learned filler sees, at 1/s of the size (s = ``config.inpaint_scale``).

    Covered pixels' colours (and depths) are averaged over each s x s block (a
    coverage-weighted box filter), and a block is a hole when more than half of it is.

    Args:
      config: static settings (``inpaint_scale``, ``inpaint_model``).
      rgb: (H, W, 3) the source frame; images: (F, H, W, 3) renders; holes: (F, H, W) bool;
      depth: (F, H, W) render depth or None (only kept for a model with ``depth_input``).

    Returns:
      (rgb (1, h, w, 3), images (F, h, w, 3), holes (F, h, w), depth (F, h, w) or None),
      h = ceil(H / s), w = ceil(W / s).
    """
    s = config.inpaint_scale
    if depth is not None and not (config.inpaint_model is not None
                                  and config.inpaint_model.depth_input):
        depth = None
    if s == 1:
        return rgb[None], images, holes, depth
    cov = (~holes).astype(images.dtype)[..., None]
    n = _area_down(cov, s)
    img = _area_down(images * cov, s) / jnp.maximum(n, 1e-6)
    ho = n[..., 0] < 0.5
    if depth is not None:
        depth = (_area_down(depth[..., None] * cov, s) / jnp.maximum(n, 1e-6))[..., 0]
    return _area_down(rgb[None], s), img, ho, depth


def net_fill(params, config: PipelineConfig, rgb: Array, images: Array, holes: Array,
             depth: Array | None = None, frame_features=None, return_aux: bool = False):
    """The learned inpainter on F renders of one frame, composited into the renders.

    The network (inference mode: BatchNorm's running statistics) sees I_t once, broadcast
    over the renders; hole pixels take its output, and a ``config.refine_band`` ring around
    them is blended (:func:`jaxcomp.models.inpaint.composite`); other pixels stay the
    render's, bit for bit.

    Args:
      params: pipeline params holding ``"inpaint"``: {"params", "batch_stats"}.
      config: static settings (``inpaint_model``, ``refine_band``).
      rgb: (H, W, 3) source frame in [0, 1].
      images: (F, H, W, 3) raw renders; holes: (F, H, W) bool.
      depth: (F, H, W) render depth, for a model with ``depth_input``.
      frame_features: the frame stream's encoder levels (:func:`frame_features` of ``rgb``),
        or None to encode ``rgb`` here.
      return_aux: also return what the network saw and said, at its own size
        (``inpaint_scale``): {"holes": (F, h, w) bool, "blend": (F, h, w) a refine network's
        confidence, or None}.

    Returns:
      (F, H, W, 3) in ``images``' dtype; with ``return_aux``, (that, aux).
    """
    # local: start-up time (flax: only a network depth or fill needs the models)
    from jaxcomp.models.inpaint import composite, predict_inpaint

    variables = _inpaint_variables(params)
    model = config.inpaint_model
    rgb_in, img_in, holes_in, depth_in = net_inputs(config, rgb, images, holes, depth)
    out, aux = predict_inpaint(variables, model, rgb_in, img_in, holes_in, depth_in,
                               frame_features, return_aux=True)
    if config.inpaint_scale > 1:  # back to full size; only the holes (and the band) take it
        out = jax.image.resize(out, (*images.shape[:3], 3), "linear")
    filled = composite(images, out, holes, config.refine_band)
    if not return_aux:
        return filled
    return filled, {"holes": holes_in, "blend": aux.get("blend")}


def push_pull_rgb(image: Array, holes: Array) -> Array:
    """Push-pull fill of an (H, W, 3) image's holes (H, W), with the smooth (bilinear) pull:
    the nearest pull's square blocks show in wide holes (issue 23)."""
    return fill.push_pull(image, ~holes, smooth=True)


def compute_dtype(params) -> jnp.dtype:
    """The graph's float dtype: float64 when params hold float64 leaves (x64, for gradient
    checks), else float32."""
    # Dtypes, not values: a weakly typed float64 leaf would otherwise yield to float32.
    dtypes = [jnp.asarray(x).dtype for x in jax.tree.leaves(params)]
    return jnp.result_type(jnp.float32, *[d for d in dtypes if jnp.issubdtype(d, jnp.floating)])


def _prepare_frame(params, config: PipelineConfig, rgb_t, depth_t, K, T_world_cam_t,
                   memory=None, time=None):
    dtype = compute_dtype(params)
    rgb = as_float_image(jnp.asarray(rgb_t), dtype)
    K = jnp.asarray(K, dtype)
    T_src = jnp.asarray(T_world_cam_t, dtype)
    depth, keep = source_depth(params, config, rgb, depth_t, K, T_src)
    cloud = lift_cloud(config, rgb, depth, keep, K, T_src)
    # The filler's frame stream depends on the source frame alone: in the receiver stage,
    # once per frame, not at every display tick.
    cloud = cloud._replace(frame_features=frame_features(params, config, rgb))
    if memory is None:
        return cloud
    return cloud, _fuse(config, memory, ground_depth(config, depth_t, depth), K, T_src, time)


def ground_depth(config: PipelineConfig, depth_t, lifted: Array) -> Array:
    """(H, W) the depth a frame's ground observation is made of: the raw sensor depth (0 or
    non-finite unknown; never the depth fill's invented sky or holes), else the network's,
    less what it clipped to the far limit (the sky)."""
    if depth_t is not None:
        return jnp.asarray(depth_t, lifted.dtype)
    return jnp.where(lifted < config.depth_fill.max_depth, lifted, 0.0)


def _fuse(config: PipelineConfig, memory, depth, K, T_world_cam, time):
    if config.ground is None:
        raise ValueError("a ground memory needs PipelineConfig.ground (attitude='ground')")
    return ground.update(config.ground, memory, depth, K, T_world_cam, time)


@functools.partial(jax.jit, static_argnames=("config",))
def fuse_ground(config: PipelineConfig, memory, depth, K, T_world_cam, time):
    """Fuses one received frame's sensor depth into the ground memory, without the rest of
    the receiver stage: the frames the display skips (dropped behind a newer one, or
    overtaken on the link) still show the ground the wheels will reach.

    Args:
      config: the pipeline's settings (``config.ground`` the memory's).
      memory: the :class:`jaxcomp.ground.GroundMemory`.
      depth: (H, W) the frame's raw sensor depth [m], 0 or non-finite unknown.
      K: (3, 3) intrinsics.
      T_world_cam: (4, 4) the frame's own recorded pose.
      time: () its time [s] on the memory's clock.

    Returns:
      The updated memory.
    """
    dtype = memory.height.dtype
    return _fuse(config, memory, jnp.asarray(depth, dtype), jnp.asarray(K, dtype),
                 jnp.asarray(T_world_cam, dtype), time)


def init_ground(config: PipelineConfig, T_world_cam, time=0.0, dtype=jnp.float32):
    """An empty ground memory for ``config.ground``, centred under the camera pose (4, 4)."""
    if config.ground is None:
        raise ValueError("a ground memory needs PipelineConfig.ground (attitude='ground')")
    return ground.init(config.ground, jnp.asarray(T_world_cam, dtype)[:2, 3], time, dtype=dtype)


def _display_frame(params, config: PipelineConfig, cloud: PreparedFrame, target,
                   return_info: bool = False):
    dtype = cloud.points.dtype
    poses = target_poses(params, config, target, dtype)
    net_depth = config.hole_fill == "net" and config.inpaint_model.depth_input
    out = render_cloud(params, config, cloud, poses, with_depth=return_info or net_depth)
    rgb = cloud.colors.reshape(config.height, config.width, 3)
    images = fill_holes(config, out.image, out.holes, params, rgb, out.depth,
                        cloud.frame_features)
    result = Compensated(images, out.holes, poses)
    if return_info:
        return result, CompensatedInfo(out.image, out.depth, cloud.depth, out.overflow)
    return result


def _compensate(params, config: PipelineConfig, rgb_t, depth_t, K, T_world_cam_t, target,
                return_info: bool = False):
    # Exactly the runtime's two stages, in one jit: one code path for the offline graph and
    # the live feed.
    cloud = _prepare_frame(params, config, rgb_t, depth_t, K, T_world_cam_t)
    return _display_frame(params, config, cloud, target, return_info)


@functools.partial(jax.jit, static_argnames=("config",))
def prepare_frame(params, config: PipelineConfig, rgb_t, depth_t, K, T_world_cam_t,
                  memory=None, time=None):
    """The receiver stage of :func:`compensate`, as its own jit: depth, fill, point cloud
    (and the learned filler's encoding of the frame).

    The live runtime (:mod:`jaxcomp.runtime`) runs it once per received frame on its receiver
    thread, so that the display (:func:`display_frame`) never waits on the depth network, nor
    re-encodes the same source frame at every tick.
    ``display_frame(params, config, prepare_frame(params, config, rgb, depth, K, T), target)``
    equals ``compensate(params, config, rgb, depth, K, T, target)``.

    Args:
      params: the learnables (uses "depth" for network depth); see :func:`default_params`.
      config: static :class:`PipelineConfig`.
      rgb_t: (H, W, 3) the frame, uint8 or float32 in [0, 1].
      depth_t: (H, W) sensor depth [m] (0 = unknown), or None to run the depth network.
      K: (3, 3) intrinsics.
      T_world_cam_t: (4, 4) camera-to-world pose of the frame.
      memory: a :class:`jaxcomp.ground.GroundMemory` to fuse the frame into
        (``attitude="ground"``; :func:`init_ground` makes an empty one), or None.
      time: () the frame's time [s] on the memory's clock (with ``memory``).

    Returns:
      The :class:`PreparedFrame` (float32; float64 with float64 params); with ``memory``,
      ``(PreparedFrame, memory)``, the memory with this frame's ground fused
      (:func:`ground_depth`: its raw sensor depth, or the network's).
    """
    return _prepare_frame(params, config, rgb_t, depth_t, K, T_world_cam_t, memory, time)


@functools.partial(jax.jit, static_argnames=("config", "return_info"))
def display_frame(params, config: PipelineConfig, cloud: PreparedFrame, target,
                  return_info: bool = False):
    """The display stage of :func:`compensate`, as its own jit: rollout, render, hole fill.

    Args:
      params: the learnables (uses "log_gamma", "dynamics" and, for the learned filler,
        "inpaint").
      config: static :class:`PipelineConfig` (the one the cloud was prepared with).
      cloud: a :class:`PreparedFrame` of :func:`prepare_frame`.
      target: a :class:`PoseTarget` or a :class:`KinematicPlan` (F future frames).
      return_info: also return a :class:`CompensatedInfo`.

    Returns:
      :class:`Compensated` (images, holes, poses), and the info when asked.
    """
    return _display_frame(params, config, cloud, target, return_info)


@functools.partial(jax.jit, static_argnames=("config", "return_info"))
def compensate(params, config: PipelineConfig, rgb_t, depth_t, K, T_world_cam_t,
               target, return_info: bool = False):
    """Predicts the frames at future poses from the last received frame, in one jit.

    Args:
      params: the learnables, {"log_gamma", "dynamics": {"log_mu", "log_eta"}, "depth"[,
        "inpaint"]}; see :func:`default_params`. Float64 leaves (with x64 enabled) run the
        graph in float64.
      config: static :class:`PipelineConfig`.
      rgb_t: (H, W, 3) last frame, uint8 or float32 in [0, 1].
      depth_t: (H, W) sensor depth [m] (0 = unknown), or None to run the depth network.
      K: (3, 3) intrinsics.
      T_world_cam_t: (4, 4) camera-to-world pose of the last frame.
      target: a :class:`PoseTarget` or a :class:`KinematicPlan`.
      return_info: also return a :class:`CompensatedInfo`.

    Returns:
      :class:`Compensated` (images, holes, poses), and the info when asked.
    """
    return _compensate(params, config, rgb_t, depth_t, K, T_world_cam_t, target, return_info)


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
        kwargs = {"radius_rule": "pixel", "footprint_px": float(radius)}
    elif radius == "paper":
        kwargs = {"radius_rule": "paper"}
    elif isinstance(radius, tuple) and len(radius) == 2 and radius[0] == "paper":
        kwargs = {"radius_rule": "paper", "paper_R": float(radius[1])}
    else:
        raise ValueError(f"radius must be None, a float, 'paper' or ('paper', R); got {radius!r}")
    config = PipelineConfig(height=h, width=w, hole_fill="none", **kwargs)
    T_dst = jnp.asarray(T_dst, jnp.float32)
    batched = T_dst.ndim == 3
    poses = T_dst if batched else T_dst[None]
    params = default_params(gamma)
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
