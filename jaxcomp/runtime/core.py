"""The operator side of the live feed: events in, a steady stream of compensated frames out.

One :class:`Runtime` holds everything the operator's station knows and does, with no knowledge
of where its inputs come from (a replayed bag, a live ROS topic) or where its outputs go:

* ``on_command(stamp, v, omega)``: an operator command; commands carry no delay, so each is
  known from its own time on.
* ``on_odometry(stamp, T_world_camera, arrival)``: an odometry message (its own, faster
  channel); the rollout starts from the newest one that has arrived.
* ``on_frame(frame, arrival)``: a video frame (JPEG/PNG bytes or decoded RGB, optional sensor
  depth, its odometry pose and stamp). The :class:`Receiver` thread decodes it with OpenCV and
  runs the receiver stage, :func:`jaxcomp.pipeline.prepare_frame` (depth network or sensor
  depth with its fill policy, then the point cloud), one jit.
* ``tick(t)``: the display. It takes the newest prepared frame, rolls the robot forward from
  the newest odometry to ``t`` with every command sent since, and runs the display stage,
  :func:`jaxcomp.pipeline.display_frame` (rollout, render, hole fill), one jit. With no new
  frame it renders the last cloud again with the newer commands: it never waits for the
  receiver (unless ``sync``, below). Every :class:`DisplayFrame` carries its source frame's
  stamp, its age and a staleness flag.

**Age and staleness.** ``age_s`` is the display time minus the shown frame's *arrival*: how
long the display has been extrapolating from it. ``horizon_s`` is the display time minus its
*capture* stamp: how far the prediction reaches (the link's delay plus the age). A frame is
``stale`` when its age exceeds ``stale_factor`` (1.5) times the expected inter-arrival time
(``RuntimeConfig.expected_interval_s``; None: the running median of the arrivals seen so far):
with 5 Hz arrivals a frame is stale once no newer one has come for 300 ms, as in a drop-out.

**Two clocks** (:class:`SimClock`, :class:`WallClock`). With ``sync=True`` (simulated time, the
replay's default) ``tick(t)`` first waits until the receiver has prepared every frame handed
to it, which the caller hands over exactly when their arrival is at or before ``t``: processing
takes no simulated time, so the frames are those a fast enough machine would show at ``t``,
and the same on every run. With ``sync=False`` (``--realtime``, the live node)
frames are usable once the receiver has prepared them on the wall clock: a slow depth network
shows up as older frames, never as a stalled display. When frames arrive faster than the
receiver prepares them it skips to the newest (the others are counted as dropped).

**The ground memory** (``attitude="ground"``, issue 22): the runtime keeps a
:class:`jaxcomp.ground.GroundMemory` as state across frames, in the odometry's world frame
(the frames' own poses register it; the rollout starts from the odometry's newest pose in
that same frame), its clock the seconds since the first fused frame's stamp (float32 cannot
hold absolute ROS times). The receiver fuses every arriving frame into it, in the order it
takes them (stamp order within what waits): a prepared frame inside the receiver stage
(``prepare_frame(..., memory, time)``), and, with sensor depth, a frame it skips (dropped
behind a newer one, or overtaken on the link) by :func:`jaxcomp.pipeline.fuse_ground` alone,
so that the ground the wheels will reach is not lost with the frames the display never
shows. With network depth only prepared frames are fused: the skipped ones have no depth
until the network runs on them, which is what skipping saves. Each display tick's plan
carries the newest memory and the robot's wheel geometry. The memory's shapes are fixed
(one compilation of each stage).

**Online adaptation** (:class:`OnlineAdapter`, ``--adapt``): on the receiver thread, each
prepared frame j updates (mu, eta) by :func:`jaxcomp.adapt.adapt_step`, its prediction made
from the frame prepared before it; the display ticks that follow use the new gains.

A rospy (or rclpy) node is then a thin adapter: its subscriber callbacks call ``on_frame``
(the CompressedImage's bytes, ``T_world_camera=None``: the runtime takes the odometry's pose
at the image stamp), ``on_odometry`` and ``on_command`` with their receive time on the
runtime's clock, and a timer at ``fps`` calls ``tick(clock.now())`` and publishes the frame.
A clock is anything with ``now()`` (seconds on the stamps' clock), ``sleep_until(t)`` and
``wall(t)`` (the ``time.perf_counter()`` at which ``t`` comes, NaN if none), e.g. ROS time.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import _malloc, adapt, ground, pipeline
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError, JaxcompError
from jaxcomp.runtime.adapter import OnlineAdapter
from jaxcomp.runtime.buffers import (
    ODOMETRY_KEEP_S,
    WINDOW_STEP,
    Commands,
    Odometry,
    OdometrySample,
    plan_from_odometry,
    window_need,
    window_size,
)
from jaxcomp.runtime.clocks import SimClock, WallClock
from jaxcomp.runtime.frames import CameraModel, EncodedDepth, SourceFrame, decode_depth, decode_rgb
from jaxcomp.runtime.receiver import Prepared, Receiver
from jaxcomp.runtime.threads import BACKGROUND_NICE, background_thread, freeze_gc, thaw_gc

__all__ = [
    "CameraModel",
    "EncodedDepth",
    "SourceFrame",
    "RuntimeConfig",
    "SimClock",
    "WallClock",
    "OdometrySample",
    "Prepared",
    "DisplayFrame",
    "Receiver",
    "OnlineAdapter",
    "Runtime",
    "decode_rgb",
    "decode_depth",
    "window_size",
    "background_thread",
    "STALE_FACTOR",
    "TIE_S",
    # The pieces now in modules of their own (frames, clocks, buffers, receiver, adapter,
    # threads), re-exported: the runtime's parts are imported from here.
    "ODOMETRY_KEEP_S",
    "WINDOW_STEP",
    "BACKGROUND_NICE",
    "Commands",
    "Odometry",
    "plan_from_odometry",
    "window_need",
    "freeze_gc",
    "thaw_gc",
]

STALE_FACTOR = 1.5  # a frame is stale once its age exceeds this many expected intervals
# A frame arriving exactly at a display tick is shown at that tick; stamps are sums of float64
# multiples of a period, so exact ties can come out a few ulps late.
TIE_S = 1e-9


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """Settings of the operator side.

    Attributes:
      fps: display rate [Hz].
      stale_factor: a frame is stale when its age exceeds this many expected inter-arrival
        times.
      expected_interval_s: the expected time between two arriving frames [s]; None: the
        running median of the arrivals seen so far (a live node that does not know its link).
      command_window: static size of the command window of the rollout (one compile); None:
        grown in steps of 16 as longer horizons need it (each size compiles once).
      sync: ``tick`` waits until every frame handed over has been prepared (simulated time);
        False: it uses what is ready (the wall clock).
    """

    fps: float = setting(30.0, gt=0.0, le=1000.0)
    stale_factor: float = setting(STALE_FACTOR, gt=0.0)
    expected_interval_s: float | None = setting(None, gt=0.0)
    command_window: int | None = setting(None, kind="int", ge=1)
    sync: bool = True

    def __post_init__(self) -> None:
        check_fields(self, prefix="runtime: ")


# ------------------------------------------------------------------------------- the display
@dataclasses.dataclass(eq=False)
class DisplayFrame:
    """What the display emits at one tick.

    Attributes:
      tick: tick number; time: display time [s] (the source's clock).
      image: (H, W, 3) uint8 the compensated frame (black before the first frame arrives).
      raw: (H, W, 3) uint8 the shown source frame as received (the delayed raw feed), or None.
      source_index, source_stamp: the shown frame's number and capture time (None before the
        first).
      arrival: when it arrived [s]; delay_s: its link latency (arrival - stamp).
      age_s: time - arrival (how long the display has extrapolated from it).
      horizon_s: time - source_stamp (how far the prediction reaches).
      stale: age_s > stale_factor x the expected inter-arrival time.
      odom_stamp: the odometry the rollout started from.
      T_world_camera: (4, 4) the pose rendered at (None before the first frame).
      holes: fraction of pixels no sphere covered (before filling).
      mu, eta: the slip gains used.
      plan_ms, display_ms: host plan building and display-stage time [ms].
      due_wall, emitted_wall: perf_counter() when the tick was due and when its frame was
        ready (NaN on simulated time).
      latency_ms: emitted_wall - due_wall [ms] (None on simulated time).
      late: emitted more than one display period after it was due.
      dropped: the display loop reached the tick after the next one was due: nothing was
        rendered, ``image`` repeats the previous one.
    """

    tick: int
    time: float
    image: np.ndarray
    raw: np.ndarray | None = None
    source_index: int | None = None
    source_stamp: float | None = None
    arrival: float | None = None
    delay_s: float | None = None
    age_s: float | None = None
    horizon_s: float | None = None
    stale: bool = False
    odom_stamp: float | None = None
    T_world_camera: np.ndarray | None = None
    holes: float | None = None
    mu: float | None = None
    eta: float | None = None
    plan_ms: float | None = None
    display_ms: float | None = None
    due_wall: float = math.nan
    emitted_wall: float = math.nan
    latency_ms: float | None = None
    late: bool = False
    dropped: bool = False

    def row(self) -> dict[str, Any]:
        """The JSON-able per-tick record (no images)."""
        def f(x):
            return None if x is None or (isinstance(x, float) and not math.isfinite(x)) \
                else float(x)

        return {"tick": self.tick, "time_s": float(self.time),
                "source_index": self.source_index, "source_stamp": f(self.source_stamp),
                "arrival_s": f(self.arrival), "delay_ms": _ms(self.delay_s),
                "age_ms": _ms(self.age_s), "horizon_ms": _ms(self.horizon_s),
                "stale": bool(self.stale), "odom_stamp": f(self.odom_stamp),
                "holes": f(self.holes), "mu": f(self.mu), "eta": f(self.eta),
                "plan_ms": f(self.plan_ms), "display_ms": f(self.display_ms),
                "latency_ms": f(self.latency_ms), "late": bool(self.late),
                "dropped": bool(self.dropped)}


def _ms(s: float | None) -> float | None:
    return None if s is None else float(s) * 1e3


@jax.jit
def _to_u8(images):
    """(F, H, W, 3) float in [0, 1] -> uint8 (what is shown and sent), on the device."""
    return jnp.round(jnp.clip(images, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def _display(params, config: pipeline.PipelineConfig, cloud: pipeline.PreparedFrame,
             plan: pipeline.KinematicPlan) -> tuple[np.ndarray, np.ndarray, float]:
    """The display stage for one tick: (H, W, 3) uint8 frame, (4, 4) pose, hole fraction."""
    res = pipeline.display_frame(params, config, cloud, plan)
    # Indexed on the host: indexing the device arrays would dispatch two more ops per tick.
    image = np.asarray(_to_u8(res.images))[0]
    return (image, np.asarray(res.poses, np.float64)[0],
            float(np.asarray(res.holes)[0].mean()))


class Runtime:
    """The operator side: receiver thread, odometry and commands, and the display.

    Args:
      camera_model: the robot's camera.
      pipeline_config: the graph's static settings (size = the camera's; depth network and
        hole filler as configured).
      params: the graph's learnables (:func:`jaxcomp.pipeline.default_params`).
      config: :class:`RuntimeConfig`.
      use_sensor_depth: lift frames with their sensor depth (False: the depth network of
        ``pipeline_config.depth_model``).
      adapt_from: with (mu, eta), adapt the gains online from there (:class:`OnlineAdapter`);
        None: the gains of ``params`` stay.
      clock: the clock ``on_*`` calls without an ``arrival`` read (default: a
        :class:`SimClock` with ``config.sync``, else a :class:`WallClock`).
      robot: the :class:`jaxcomp.ground.Robot` wheel geometry the base is placed with on the
        ground memory (``pipeline_config.attitude == "ground"``, where it is required;
        :attr:`jaxcomp.graph.Graph.robot`); ignored by the other attitude models.

    Call :meth:`close` (or use it as a context manager) to stop the receiver thread.

    Raises:
      ConfigError: ``attitude="recorded"`` (the offline oracle: a live feed has no recorded
        future), or ``attitude="ground"`` without ``robot`` (one line).
    """

    def __init__(self, camera_model: CameraModel, pipeline_config: pipeline.PipelineConfig,
                 params: dict, config: RuntimeConfig | None = None,
                 use_sensor_depth: bool = True, adapt_from: tuple[float, float] | None = None,
                 clock=None, robot: ground.Robot | None = None) -> None:
        if pipeline_config.attitude == "recorded":
            raise ConfigError("runtime: attitude 'recorded' is the offline evaluation's "
                              "oracle; a live feed has no recorded future")
        if pipeline_config.attitude == "ground" and robot is None:
            raise ConfigError("runtime: attitude 'ground' needs the robot's wheel geometry "
                              "(robot=jaxcomp.ground.Robot(wheelbase, track))")
        self.camera = camera_model
        self.config = config or RuntimeConfig()
        if (pipeline_config.height, pipeline_config.width) != (camera_model.height,
                                                               camera_model.width):
            raise JaxcompError(f"runtime: the pipeline is {pipeline_config.width}x"
                               f"{pipeline_config.height}, the camera {camera_model.width}x"
                               f"{camera_model.height}")
        self.pipeline_config = pipeline_config
        # The display stage never reads the depth network: without it in its static config,
        # sensor and network depth share one compiled display stage.
        self.display_config = dataclasses.replace(pipeline_config, depth_model=None)
        self.params = params
        self.use_sensor_depth = bool(use_sensor_depth)
        self.clock = clock if clock is not None else (SimClock() if self.config.sync
                                                      else WallClock())
        if not self.config.sync:
            # On the wall clock every page fault of XLA's buffers is latency: keep them
            # resident (once per process; JAXCOMP_MALLOC=system opts out). Only fully
            # effective where the entry point tuned before jax started (jaxcomp._malloc).
            _malloc.tune()
        self._K = np.asarray(camera_model.K, np.float32)
        self._commands = Commands()
        self._odometry = Odometry(camera_model.T_base_camera)
        self._window = self.config.command_window or WINDOW_STEP
        self._arrivals: list[float] = []
        # The ground memory (attitude="ground"): written on the receiver thread only, read by
        # the display as one reference (an immutable pytree), so no lock.
        self._robot = None if pipeline_config.attitude != "ground" else ground.Robot(
            np.float32(robot.wheelbase), np.float32(robot.track))
        self._ground: ground.GroundMemory | None = None
        self._ground_t0: float | None = None  # the memory's clock: s since this stamp
        self.ground_updates = 0  # frames fused into the memory so far
        self.adapter = None
        if adapt_from is not None:
            self.adapter = OnlineAdapter(camera_model, params, adapt_from, self._commands,
                                         self._odometry, self.config.command_window)
        # Skipped frames reach the memory only with sensor depth (the module docstring).
        fuse = self._fuse_skipped if self._robot is not None and self.use_sensor_depth else None
        self.receiver = Receiver(self._prepare, sync=self.config.sync, after=self.adapter,
                                 fuse=fuse)
        self._tick = 0
        self._last: DisplayFrame | None = None
        self._gc_frozen = False
        self._gains = tuple(float(x) for x in pipeline.slip_gains(params))

    # ------------------------------------------------------------------ the robot's messages
    def on_command(self, stamp: float, v: float, omega: float) -> None:
        """An operator command (v [m/s], omega [rad/s]) sent at ``stamp``."""
        self._commands.add(float(stamp), float(v), float(omega))

    def on_odometry(self, stamp: float, T_world_camera: np.ndarray,
                    arrival: float | None = None) -> None:
        """An odometry message: the camera pose (4, 4) at ``stamp``, arrived at ``arrival``
        (default: the clock's now)."""
        self._odometry.add(float(stamp), T_world_camera,
                           self.clock.now() if arrival is None else float(arrival))

    def on_frame(self, frame: SourceFrame, arrival: float | None = None) -> bool:
        """A video frame that arrived at ``arrival`` (default: the clock's now); the receiver
        thread takes it from here.

        A frame without a pose (``T_world_camera`` None, as a live camera topic delivers it)
        takes the odometry's at its stamp (interpolated between the arrived messages around
        it, the nearest one outside them).

        Returns:
          False when it was refused: no pose and no odometry yet (recorded, not prepared).
        """
        arrival = self.clock.now() if arrival is None else float(arrival)
        if frame.T_world_camera is None:
            pose = self._odometry.pose_at(float(frame.stamp))
            if pose is None:
                self.receiver.records.append({"index": int(frame.index),
                                              "stamp": float(frame.stamp),
                                              "arrival": arrival, "status": "no_odometry"})
                return False
            frame = dataclasses.replace(frame, T_world_camera=pose)
        self._arrivals.append(arrival)
        self.receiver.submit(frame, arrival)
        return True

    # ----------------------------------------------------------------------- the two stages
    def _prepare(self, frame: SourceFrame, arrival: float) -> Prepared:
        """The receiver stage of an arrived frame (fused into the ground memory)."""
        return self._prepare_with(frame, arrival, commit=True)[0]

    def _prepare_with(self, frame: SourceFrame, arrival: float, commit: bool
                      ) -> tuple[Prepared, ground.GroundMemory | None]:
        """(Prepared, the memory with the frame fused or None): with ``commit`` the memory is
        the runtime's, and the result becomes it; else (the warm-up) a fresh one."""
        where = f"frame {frame.index} (stamp {frame.stamp:.6f} s)"
        t0 = time.perf_counter()
        rgb = decode_rgb(frame.rgb, where)
        depth = decode_depth(frame.depth, where) if self.use_sensor_depth else None
        t1 = time.perf_counter()
        h, w = self.camera.height, self.camera.width
        if rgb.shape != (h, w, 3):
            raise JaxcompError(f"{where}: image is {rgb.shape[1]}x{rgb.shape[0]}, the camera "
                               f"{w}x{h}")
        if self.use_sensor_depth:
            self._check_depth(depth, where)
        T = np.asarray(frame.T_world_camera, np.float32)
        memory = notes = None
        if self._robot is None:
            cloud = pipeline.prepare_frame(self.params, self.pipeline_config, rgb, depth,
                                           self._K, T)
        else:
            memory, t = self._ground_before(frame, commit)
            cloud, memory = pipeline.prepare_frame(self.params, self.pipeline_config, rgb,
                                                   depth, self._K, T, memory, t)
            notes = {"ground": "fused"}
        jax.block_until_ready((cloud, memory))
        if commit and memory is not None:
            self._commit_ground(memory)
        t2 = time.perf_counter()
        return Prepared(int(frame.index), float(frame.stamp), arrival, rgb, depth,
                        np.asarray(frame.T_world_camera, np.float64), cloud,
                        (t1 - t0) * 1e3, (t2 - t1) * 1e3, t2, notes), memory

    def _check_depth(self, depth: np.ndarray | None, where: str) -> None:
        h, w = self.camera.height, self.camera.width
        if depth is None:
            raise JaxcompError(f"{where}: no sensor depth (use the depth network)")
        if depth.shape != (h, w):
            raise JaxcompError(f"{where}: depth is {depth.shape[1]}x{depth.shape[0]}, "
                               f"the camera {w}x{h}")

    # ---------------------------------------------------------------------- the ground memory
    def _ground_before(self, frame: SourceFrame, commit: bool
                       ) -> tuple[ground.GroundMemory, np.float32]:
        """(memory, the frame's time on its clock) to fuse ``frame`` into: the runtime's
        (made at the first frame, centred under it, its clock starting at that stamp) with
        ``commit``, else a fresh one at time 0."""
        if not commit:
            return pipeline.init_ground(self.pipeline_config, frame.T_world_camera), \
                np.float32(0.0)
        if self._ground is None:
            self._ground_t0 = float(frame.stamp)
            self._ground = pipeline.init_ground(self.pipeline_config, frame.T_world_camera)
        # np.float32, not a Python float: one (strongly typed) signature, one compilation.
        return self._ground, np.float32(float(frame.stamp) - self._ground_t0)

    def _commit_ground(self, memory: ground.GroundMemory) -> None:
        self._ground = memory  # one reference swap: the display reads the old or the new
        self.ground_updates += 1

    def _fuse_skipped(self, frame: SourceFrame, arrival: float) -> dict[str, Any]:
        """Fuses a frame the receiver does not prepare (dropped or overtaken) into the ground
        memory from its sensor depth alone (:func:`jaxcomp.pipeline.fuse_ground`); returns
        what its record gains."""
        where = f"frame {frame.index} (stamp {frame.stamp:.6f} s)"
        t0 = time.perf_counter()
        depth = decode_depth(frame.depth, where)
        self._check_depth(depth, where)
        memory, t = self._ground_before(frame, commit=True)
        memory = pipeline.fuse_ground(self.pipeline_config, memory, depth, self._K,
                                      np.asarray(frame.T_world_camera, np.float32), t)
        jax.block_until_ready(memory)
        self._commit_ground(memory)
        return {"ground": "fused", "ground_ms": (time.perf_counter() - t0) * 1e3}

    @property
    def ground_memory(self) -> ground.GroundMemory | None:
        """The newest ground memory (``attitude="ground"``; None before the first frame or
        with another attitude model)."""
        return self._ground

    def _with_ground(self, plan: pipeline.KinematicPlan,
                     memory: ground.GroundMemory | None) -> pipeline.KinematicPlan:
        """The plan with the memory and the robot that ``attitude="ground"`` reads."""
        if self._robot is None:
            return plan
        return plan._replace(ground=memory, robot=self._robot)

    def display_params(self) -> dict:
        """The params the display renders with: the adapter's gains when adapting, and no
        depth weights (the display stage never reads them; without them sensor and network
        depth share one compiled display stage)."""
        params = {**self.params, "depth": None}
        if self.adapter is not None:
            params["dynamics"] = self.adapter.dynamics
        return params

    def expected_interval(self) -> float | None:
        """The expected time between arriving frames [s] (config, else the running median)."""
        if self.config.expected_interval_s is not None:
            return self.config.expected_interval_s
        a = np.sort(np.asarray(self._arrivals[-64:], np.float64))
        d = np.diff(a)
        return float(np.median(d)) if d.size else None

    def warmup(self, frame: SourceFrame) -> dict[str, float]:
        """Compiles both stages (and the adapter) on ``frame``, before the clock starts.

        On the wall clock (``sync`` False) it then freezes the objects that exist into the
        garbage collector's permanent generation until :meth:`close`, so that no full
        collection stalls a display tick.

        Returns:
          {"receiver_s", "display_s"[, "adapt_s"]}: compile (first-call) times.
        """
        t0 = time.perf_counter()
        # The runtime's memory stays as it is: the frame is fused into a fresh one here (it
        # will arrive, and be fused, in its turn).
        got, memory = self._prepare_with(frame, frame.stamp, commit=False)
        if memory is not None and self.use_sensor_depth:  # the skipped frames' fusion
            jax.block_until_ready(pipeline.fuse_ground(
                self.pipeline_config, memory, got.depth, self._K,
                np.asarray(got.T_world_camera, np.float32), np.float32(0.0)))
        t1 = time.perf_counter()
        odom = self._odometry.at_frame(got.stamp, got.T_world_camera, got.stamp)
        plan = plan_from_odometry(odom, got.stamp + 1.0 / self.config.fps,
                                  self._commands.snapshot(), self._window,
                                  self.camera.T_base_camera)
        _display(self.display_params(), self.display_config, got.cloud,
                 self._with_ground(plan, memory))
        t2 = time.perf_counter()
        out = {"receiver_s": t1 - t0, "display_s": t2 - t1}
        if self.adapter is not None:
            cmds = self._commands.snapshot()
            win = self.adapter._window or window_size(window_need(
                cmds, got.stamp, got.stamp + 1.0))
            self.adapter._window = win
            plan = plan_from_odometry(odom, got.stamp + 0.2, cmds, win, self.camera.T_base_camera)
            obs = adapt.Observation(got.rgb, np.asarray(got.T_world_camera, np.float32))
            depth = got.depth if got.depth is not None else np.asarray(got.cloud.depth)
            inp = adapt.PredictionInputs(got.rgb, np.asarray(depth, np.float32), self._K,
                                         np.asarray(got.T_world_camera, np.float32), plan)
            jax.block_until_ready(adapt.adapt_step(self.adapter.config, self.adapter.state,
                                                   obs, inp).params)
            out["adapt_s"] = time.perf_counter() - t2
        if not self.config.sync and not self._gc_frozen:
            freeze_gc()  # on the wall clock from here on: no full collection inside a tick
            self._gc_frozen = True
        return out

    def tick(self, t: float, due_wall: float = math.nan) -> DisplayFrame:
        """Emits the display frame for display time ``t``.

        Args:
          t: the display time [s] (the source's clock).
          due_wall: perf_counter() when the tick was due (for the latency on the wall
            clock; NaN on simulated time).

        Returns:
          The :class:`DisplayFrame` (black, without a source, before the first frame).
        """
        k = self._tick
        self._tick += 1
        shown = self.receiver.newest(wait=self.config.sync)
        h, w = self.camera.height, self.camera.width
        if shown is None:
            out = DisplayFrame(k, float(t), np.zeros((h, w, 3), np.uint8), due_wall=due_wall)
            return self._emitted(out)
        t0 = time.perf_counter()
        odom = self._odometry.newest()
        if odom is None or odom.stamp < shown.stamp:
            # The image's own pose travels with it: newer than any odometry that arrived.
            odom = self._odometry.at_frame(shown.stamp, shown.T_world_camera, shown.arrival)
        cmds = self._commands.snapshot()
        need = window_size(window_need(cmds, odom.stamp, t))
        if need > self._window:
            self._window = need  # a longer horizon than seen so far: one more compile
        plan = plan_from_odometry(odom, float(t), cmds, self._window, self.camera.T_base_camera)
        # The newest memory: every frame fused so far, the shown one and any received after
        # it that the receiver skipped (all arrived by now, so nothing from the future).
        plan = self._with_ground(plan, self._ground)
        params = self.display_params()
        t1 = time.perf_counter()
        image, pose, holes = _display(params, self.display_config, shown.cloud, plan)
        t2 = time.perf_counter()
        mu, eta = self._gains if self.adapter is None else self.adapter.gains
        interval = self.expected_interval()
        age = float(t) - shown.arrival
        out = DisplayFrame(
            k, float(t), image, raw=shown.rgb, source_index=shown.index,
            source_stamp=shown.stamp, arrival=shown.arrival,
            delay_s=shown.arrival - shown.stamp, age_s=age, horizon_s=float(t) - shown.stamp,
            stale=bool(interval is not None and age > self.config.stale_factor * interval),
            odom_stamp=odom.stamp, T_world_camera=pose, holes=holes, mu=mu, eta=eta,
            plan_ms=(t1 - t0) * 1e3, display_ms=(t2 - t1) * 1e3, due_wall=due_wall)
        return self._emitted(out)

    def _emitted(self, out: DisplayFrame) -> DisplayFrame:
        out.emitted_wall = time.perf_counter() if math.isfinite(out.due_wall) else math.nan
        if math.isfinite(out.due_wall):
            out.latency_ms = (out.emitted_wall - out.due_wall) * 1e3
            out.late = out.latency_ms > 1e3 / self.config.fps
        self._last = out
        return out

    def dropped(self, t: float, due_wall: float = math.nan) -> DisplayFrame:
        """A tick the display loop could not render in time: the previous frame again,
        marked ``dropped``."""
        k = self._tick
        self._tick += 1
        prev = self._last
        h, w = self.camera.height, self.camera.width
        if prev is None:
            return DisplayFrame(k, float(t), np.zeros((h, w, 3), np.uint8), dropped=True,
                                due_wall=due_wall)
        out = dataclasses.replace(prev, tick=k, time=float(t), dropped=True,
                                  due_wall=due_wall, emitted_wall=math.nan, latency_ms=None,
                                  late=False, plan_ms=None, display_ms=None)
        if prev.arrival is not None:
            out.age_s = float(t) - prev.arrival
            out.horizon_s = float(t) - prev.source_stamp
        return out

    # ------------------------------------------------------------------------------ the end
    def close(self) -> None:
        """Stops the receiver thread (and lets the collector walk what warmup froze)."""
        self.receiver.close()
        if self._gc_frozen:
            self._gc_frozen = False
            thaw_gc()

    def __enter__(self) -> Runtime:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
