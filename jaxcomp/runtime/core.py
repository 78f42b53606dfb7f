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

import bisect
import dataclasses
import gc
import math
import os
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import adapt, camera, kinematics, pipeline
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import JaxcompError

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
]

STALE_FACTOR = 1.5  # a frame is stale once its age exceeds this many expected intervals
# Odometry older than this behind the newest message is dropped (once twice as much has
# gathered), so that a node running for hours holds minutes of it, not all: frames, however
# late, are seconds old. [s]
ODOMETRY_KEEP_S = 600.0
WINDOW_STEP = 16  # command windows grow in steps of this many commands (one compile each)
# A frame arriving exactly at a display tick is shown at that tick; stamps are sums of float64
# multiples of a period, so exact ties can come out a few ulps late.
TIE_S = 1e-9
# The receiver, the link and the output threads run this much nicer than the display, so that
# on a small CPU decoding, scoring and video encoding wait for the display's tick, not it for
# them (10: the kernel then gives them about a tenth of a contended core).
BACKGROUND_NICE = 10


def background_thread(nice: int = BACKGROUND_NICE) -> bool:
    """Lowers the calling thread's CPU priority by ``nice`` (Linux: niceness is per thread,
    and threads the caller starts afterwards, e.g. a video encoder's, inherit it).

    The display thread is the one with a deadline every period; the others only need to keep
    up on average. Lowering them needs no privilege, unlike raising the display.

    Args:
      nice: how much nicer, 0 to 19.

    Returns:
      Whether the priority was lowered (False where the platform has no per-thread niceness).
    """
    try:
        tid = threading.get_native_id()
        now = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, now + int(nice)))
    except (AttributeError, OSError):  # no per-thread niceness (not Linux): keep going
        return False
    return True


# A full (generation-2) collection walks every object the collector tracks. With jax, flax and
# the graph loaded that took 45-72 ms on a 2-core VM, inside a display tick: one late and two
# dropped ticks per 20 s at 320x180 (measured, gc.callbacks). What exists after warmup lives
# as long as the run, so a wall-clock runtime freezes it out of the collector's walk
# (gc.freeze); objects made afterwards are still collected, and close() thaws it.
_GC_LOCK = threading.Lock()
_GC_HOLDERS = [0]


def _freeze_gc() -> None:
    with _GC_LOCK:
        if _GC_HOLDERS[0] == 0:
            gc.collect()  # what is garbage now is freed, not frozen
            gc.freeze()
        _GC_HOLDERS[0] += 1


def _thaw_gc() -> None:
    with _GC_LOCK:
        _GC_HOLDERS[0] -= 1
        if _GC_HOLDERS[0] == 0:
            gc.unfreeze()


# ------------------------------------------------------------------------------ the inputs
@dataclasses.dataclass(frozen=True, eq=False)
class CameraModel:
    """The robot's camera: image size, intrinsics and mount.

    Attributes:
      width, height: image size [px].
      K: (3, 3) float64 pinhole intrinsics.
      T_base_camera: (4, 4) float64 pose of the optical frame in the base frame.
    """

    width: int
    height: int
    K: np.ndarray
    T_base_camera: np.ndarray


@dataclasses.dataclass(frozen=True)
class EncodedDepth:
    """A depth image as the robot sends it: a 16-bit PNG, metres = value / scale, 0 unknown.

    Attributes:
      data: the PNG file's bytes.
      scale: units per metre (1000: millimetres).
    """

    data: bytes
    scale: float


@dataclasses.dataclass(frozen=True, eq=False)
class SourceFrame:
    """One video frame as the robot captures and sends it.

    Attributes:
      index: frame number in the source stream.
      stamp: capture time [s] (float64, the source's clock).
      rgb: the image as sent: JPEG or PNG bytes (decoded by the receiver), or (H, W, 3) uint8
        RGB.
      depth: sensor depth: (H, W) float32 metres (0 = unknown), an :class:`EncodedDepth`, or
        None.
      T_world_camera: (4, 4) float64 camera pose at the stamp (the frame's odometry, which
        travels with it), or None: the runtime takes the odometry's at the stamp
        (:meth:`Runtime.on_frame`).
    """

    index: int
    stamp: float
    rgb: bytes | np.ndarray
    depth: np.ndarray | EncodedDepth | None
    T_world_camera: np.ndarray | None = None


def decode_rgb(data: bytes | np.ndarray, where: str = "frame") -> np.ndarray:
    """JPEG/PNG bytes (or an RGB array, returned as it is) -> (H, W, 3) uint8 RGB.

    Raises:
      JaxcompError: the bytes are not a decodable image (one line naming ``where``).
    """
    if isinstance(data, np.ndarray):
        return data
    from jaxcomp.data.sequence.reader import quiet_cv2

    with quiet_cv2():
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise JaxcompError(f"{where}: cannot decode the image ({len(data)} bytes)")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def decode_depth(depth: np.ndarray | EncodedDepth | None, where: str = "frame"
                 ) -> np.ndarray | None:
    """Sensor depth as sent -> (H, W) float32 metres (0 = unknown), or None.

    Raises:
      JaxcompError: an encoded depth that is not a 16-bit single-channel PNG.
    """
    if depth is None or isinstance(depth, np.ndarray):
        return depth
    from jaxcomp.data.sequence.reader import quiet_cv2

    with quiet_cv2():
        img = cv2.imdecode(np.frombuffer(depth.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise JaxcompError(f"{where}: depth is not a 16-bit single-channel PNG")
    return img.astype(np.float32) / np.float32(depth.scale)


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


def window_size(n: int) -> int:
    """A command window that holds ``n`` commands, rounded up to a multiple of 16."""
    return int(WINDOW_STEP * math.ceil(max(n, 1) / WINDOW_STEP))


# ----------------------------------------------------------------------------------- clocks
class SimClock:
    """Simulated time: it moves only when told (``sleep_until``), never by processing."""

    realtime = False

    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        self._t = max(self._t, float(t))

    def wall(self, t: float) -> float:  # noqa: ARG002 - no wall clock behind it
        return math.nan


class WallClock:
    """The wall clock, mapped onto the stream's time: ``now() = t0 + (perf_counter() - w0)``.

    Args:
      t0: the stream time [s] that the moment of construction (or ``start``) maps to.
    """

    realtime = True

    def __init__(self, t0: float = 0.0) -> None:
        self.start(t0)

    def start(self, t0: float) -> None:
        """Restarts the mapping: now() is ``t0`` at this moment."""
        self.t0 = float(t0)
        self.w0 = time.perf_counter()

    def now(self) -> float:
        return self.t0 + (time.perf_counter() - self.w0)

    def wall(self, t: float) -> float:
        """The perf_counter() value at which stream time ``t`` comes."""
        return self.w0 + (float(t) - self.t0)

    def sleep_until(self, t: float) -> None:
        while True:
            dt = self.wall(t) - time.perf_counter()
            if dt <= 0:
                return
            time.sleep(min(dt, 0.05))


# ------------------------------------------------------------------------------- the buffers
class OdometrySample(NamedTuple):
    """One odometry pose, with what the rollout reads of it (computed once, on arrival).

    Attributes:
      stamp: its time [s].
      T_world_camera: (4, 4) float64 camera pose.
      state: (6,) float32 base state (x, y, theta, z, roll, pitch).
      rates: (3,) float32 rates of (z, roll, pitch), the backward difference from the sample
        before it (zeros for the first).
      arrival: when it arrived [s].
    """

    stamp: float
    T_world_camera: np.ndarray
    state: np.ndarray
    rates: np.ndarray
    arrival: float


class _Commands:
    """Operator commands as they are sent, in a growing buffer (thread-safe)."""

    def __init__(self) -> None:
        self._t = np.zeros(256, np.float64)
        self._v = np.zeros((256, 2), np.float64)
        self._n = 0
        self._lock = threading.Lock()

    def add(self, stamp: float, v: float, omega: float) -> None:
        with self._lock:
            if self._n and stamp < self._t[self._n - 1]:
                raise JaxcompError(f"command at {stamp:.6f} s is before the previous one "
                                   f"({self._t[self._n - 1]:.6f} s)")
            if self._n == len(self._t):
                self._t = np.concatenate([self._t, np.zeros_like(self._t)])
                self._v = np.concatenate([self._v, np.zeros_like(self._v)])
            self._t[self._n] = stamp
            self._v[self._n] = (v, omega)
            self._n += 1

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """(times (M,), values (M, 2)) of every command so far (views; appends do not move
        what they show)."""
        with self._lock:
            return self._t[: self._n], self._v[: self._n]


@jax.jit
def _odom_terms(T_world_base, prev_state, dt):
    """(6,) float32 base state of a base pose and (3,) attitude rates from the previous state
    (zeros where ``dt`` is 0), as :func:`jaxcomp.pipeline.plan_from_sequence` computes them;
    one jit, so that an odometry message costs one call, not a dozen eager ops."""
    state = camera.planar_from_pose(T_world_base)
    ok = dt > 0
    rates = kinematics.attitude_rates(prev_state, state, jnp.where(ok, dt, 1.0))
    return state, jnp.where(ok, rates, 0.0).astype(jnp.float32)


def _terms(T_world_camera: np.ndarray, inv_bc: np.ndarray, prev: OdometrySample | None,
           stamp: float) -> tuple[np.ndarray, np.ndarray]:
    """(state, rates) float32 numpy of an odometry pose (rates zero without a previous
    sample)."""
    f32 = np.float32
    # The product in float64 on the host, then float32, as plan_from_sequence does.
    T_wb = np.asarray(np.asarray(T_world_camera, np.float64) @ inv_bc, f32)
    prev_state = prev.state if prev is not None else np.zeros(6, f32)
    dt = f32(stamp - prev.stamp) if prev is not None and stamp > prev.stamp else f32(0)
    state, rates = _odom_terms(T_wb, prev_state, dt)
    return np.asarray(state, f32), np.asarray(rates, f32)


class _Odometry:
    """Arrived odometry, sorted by stamp (thread-safe); the last ``ODOMETRY_KEEP_S`` (to
    twice that) behind the newest message are kept."""

    def __init__(self, T_base_camera: np.ndarray) -> None:
        self.inv_bc = np.linalg.inv(np.asarray(T_base_camera, np.float64))
        self._stamps: list[float] = []
        self._samples: list[OdometrySample] = []
        self._lock = threading.Lock()

    def add(self, stamp: float, T_world_camera: np.ndarray, arrival: float) -> None:
        with self._lock:
            # bisect on the list: np.searchsorted would copy it into an array on every call
            k = bisect.bisect_left(self._stamps, stamp)
            if k < len(self._stamps) and self._stamps[k] == stamp:
                return  # the same message twice
            prev = self._samples[k - 1] if k > 0 else None
            state, rates = _terms(T_world_camera, self.inv_bc, prev, stamp)
            s = OdometrySample(float(stamp), np.asarray(T_world_camera, np.float64), state,
                               rates, float(arrival))
            self._stamps.insert(k, float(stamp))
            self._samples.insert(k, s)
            if k + 1 < len(self._samples):  # a late message: its successor's rate changes
                nxt = self._samples[k + 1]
                _, r = _terms(nxt.T_world_camera, self.inv_bc, s, nxt.stamp)
                self._samples[k + 1] = nxt._replace(rates=r)
            if self._stamps[-1] - self._stamps[0] > 2 * ODOMETRY_KEEP_S:
                cut = bisect.bisect_left(self._stamps, self._stamps[-1] - ODOMETRY_KEEP_S)
                del self._stamps[:cut], self._samples[:cut]

    def newest(self) -> OdometrySample | None:
        with self._lock:
            return self._samples[-1] if self._samples else None

    def pose_at(self, stamp: float) -> np.ndarray | None:
        """(4, 4) camera pose at ``stamp``: interpolated between the arrived samples around it
        (linear in translation, slerp in rotation), the nearest end outside them, None
        without any."""
        from jaxcomp.data.poses import interpolate_poses

        with self._lock:
            if not self._samples:
                return None
            k = bisect.bisect_left(self._stamps, stamp)
            if k < len(self._stamps) and self._stamps[k] == stamp:
                return self._samples[k].T_world_camera
            if k == 0 or k == len(self._samples):
                return self._samples[min(k, len(self._samples) - 1)].T_world_camera
            a, b = self._samples[k - 1], self._samples[k]
        return interpolate_poses(np.array([a.stamp, b.stamp]),
                                 np.stack([a.T_world_camera, b.T_world_camera]),
                                 np.array([stamp]))[0]

    def at_frame(self, stamp: float, T_world_camera: np.ndarray, arrival: float
                 ) -> OdometrySample:
        """The pose a frame carries, as a sample (rates from the odometry before it)."""
        with self._lock:
            k = bisect.bisect_left(self._stamps, stamp)
            prev = self._samples[k - 1] if k > 0 else None
        state, rates = _terms(T_world_camera, self.inv_bc, prev, stamp)
        return OdometrySample(float(stamp), np.asarray(T_world_camera, np.float64), state,
                              rates, float(arrival))


def _plan(odom: OdometrySample, t_end: float, commands: tuple[np.ndarray, np.ndarray],
          window: int, T_base_camera: np.ndarray) -> pipeline.KinematicPlan:
    """The rollout from ``odom`` to display time ``t_end`` (one future frame), as
    :func:`jaxcomp.pipeline.plan_from_sequence` builds it from a recorded sequence."""
    ct, cv = commands
    if len(ct) == 0:
        # Nothing sent yet: the robot is taken to stand still.
        ct, cv = np.array([odom.stamp]), np.zeros((1, 2))
    times, values = pipeline.command_window(ct, cv, odom.stamp, t_end, window)
    f32 = np.float32
    return pipeline.KinematicPlan(
        state0=odom.state, command_times=times.astype(f32), commands=values.astype(f32),
        display_times=np.array([max(t_end - odom.stamp, 0.0)], f32),
        T_base_camera=np.asarray(T_base_camera, f32), rates0=odom.rates)


def _window_need(commands: tuple[np.ndarray, np.ndarray], t0: float, t1: float) -> int:
    ct = commands[0]
    i0 = max(int(np.searchsorted(ct, t0, side="right")) - 1, 0)
    i1 = max(int(np.searchsorted(ct, t1, side="right")), i0 + 1)
    return i1 - i0


# ------------------------------------------------------------------------------ the receiver
@dataclasses.dataclass(eq=False)
class Prepared:
    """A received frame after the receiver stage.

    Attributes:
      index, stamp, arrival: the source frame's number, capture time and arrival time [s].
      rgb: (H, W, 3) uint8 the decoded image (the delayed raw feed).
      depth: (H, W) float32 sensor depth as received (None with network depth).
      T_world_camera: (4, 4) float64 its pose.
      cloud: the :class:`jaxcomp.pipeline.PreparedFrame` (device arrays).
      decode_ms, prepare_ms: host decode time and receiver-stage time [ms].
      ready_wall: perf_counter() when it was ready.
    """

    index: int
    stamp: float
    arrival: float
    rgb: np.ndarray
    depth: np.ndarray | None
    T_world_camera: np.ndarray
    cloud: Any
    decode_ms: float
    prepare_ms: float
    ready_wall: float


class Receiver:
    """The receiver thread: decodes each arriving frame and runs the receiver stage.

    Args:
      prepare: SourceFrame -> Prepared (decode and :func:`jaxcomp.pipeline.prepare_frame`).
      sync: see :class:`RuntimeConfig` (True: no frame is ever skipped).
      after: called on the thread with (previous newest Prepared or None, new Prepared) once
        each frame is the newest (the online adapter); what it returns is added to the
        frame's record. With ``sync`` the frame counts as handled only after it.
    """

    def __init__(self, prepare: Callable[[SourceFrame, float], Prepared], sync: bool = True,
                 after: Callable[[Prepared | None, Prepared], None] | None = None) -> None:
        self._prepare, self._sync, self._after = prepare, sync, after
        self._queue: queue.Queue = queue.Queue()
        self._cond = threading.Condition()
        self._submitted = 0
        self._handled = 0
        self._newest: Prepared | None = None
        self._error: BaseException | None = None
        self.records: list[dict[str, Any]] = []  # one per frame handed over
        self._thread = threading.Thread(target=self._work, name="jaxcomp-receiver", daemon=True)
        self._thread.start()

    def submit(self, frame: SourceFrame, arrival: float) -> None:
        """Hands over an arrived frame (returns at once)."""
        self.check()
        with self._cond:
            self._submitted += 1
        self._queue.put((frame, float(arrival)))

    def _record(self, frame: SourceFrame, arrival: float, **kw) -> None:
        self.records.append({"index": int(frame.index), "stamp": float(frame.stamp),
                             "arrival": float(arrival), **kw})

    def _work(self) -> None:
        background_thread()
        while True:
            item = self._queue.get()
            if item is None:
                return
            items = [item]
            if not self._sync:  # the wall clock: skip to the newest waiting frame
                while True:
                    try:
                        nxt = self._queue.get_nowait()
                    except queue.Empty:
                        break
                    if nxt is None:
                        self._queue.put(None)
                        break
                    items.append(nxt)
            items.sort(key=lambda fa: fa[0].stamp)
            for frame, arrival in items[:-1]:
                self._record(frame, arrival, status="dropped")
            frame, arrival = items[-1]
            try:
                newest = self._newest
                if newest is not None and frame.stamp <= newest.stamp:
                    # Overtaken on the link: a newer frame is already shown.
                    self._record(frame, arrival, status="overtaken")
                else:
                    got = self._prepare(frame, arrival)
                    with self._cond:  # shown from now on (on the wall clock)
                        self._newest = got
                    rec = {"status": "prepared", "decode_ms": got.decode_ms,
                           "prepare_ms": got.prepare_ms}
                    if self._after is not None:
                        rec.update(self._after(newest, got) or {})
                    self._record(frame, arrival, **rec)
            except BaseException as e:  # re-raised on the caller's thread
                with self._cond:
                    self._error = e
                    self._handled += len(items)
                    self._cond.notify_all()
                return
            with self._cond:
                self._handled += len(items)
                self._cond.notify_all()

    def check(self) -> None:
        """Re-raises an error of the receiver thread on the caller's thread."""
        if self._error is not None:
            raise self._error

    def newest(self, wait: bool) -> Prepared | None:
        """The newest prepared frame; with ``wait``, once every frame handed over is done."""
        with self._cond:
            if wait:
                while self._handled < self._submitted and self._error is None:
                    self._cond.wait()
            newest = self._newest
        self.check()
        return newest

    def close(self) -> None:
        """Stops the thread (after the frame it is preparing)."""
        self._queue.put(None)
        self._thread.join(timeout=600)


# ------------------------------------------------------------------------ online adaptation
class OnlineAdapter:
    """(mu, eta) adapted from each prepared frame, predicted from the one before it
    (:func:`jaxcomp.adapt.adapt_step`; see :mod:`jaxcomp.adapt`).

    Args:
      camera_model: the camera.
      params: the pipeline params (gamma; the dynamics it starts from are ``start``).
      start: (mu, eta) to start from.
      commands: the runtime's command buffer.
      odometry: the runtime's odometry buffer (the rates of the source pose).
      window: static command window (None: grown in steps of 16).
    """

    def __init__(self, camera_model: CameraModel, params: dict, start: tuple[float, float],
                 commands: _Commands, odometry: _Odometry, window: int | None = None) -> None:
        self.camera = camera_model
        self.config = adapt.AdaptConfig(height=camera_model.height, width=camera_model.width,
                                        gamma=float(pipeline.gamma_of(params)))
        self.start = (float(start[0]), float(start[1]))
        self.state = adapt.init_state(self.config, *self.start)
        self._commands, self._odometry = commands, odometry
        self._window = window
        self.updates: list[dict[str, Any]] = []

    @property
    def dynamics(self) -> dict:
        """The current ``params["dynamics"]``."""
        return self.state.params

    @property
    def gains(self) -> tuple[float, float]:
        return adapt.gains(self.state)

    def inputs(self, prev: Prepared, new: Prepared):
        """(Observation, PredictionInputs) of ``new`` predicted from ``prev``."""
        cmds = self._commands.snapshot()
        need = window_size(_window_need(cmds, prev.stamp, new.stamp))
        self._window = max(self._window or 0, need)
        src = self._odometry.at_frame(prev.stamp, prev.T_world_camera, prev.arrival)
        plan = _plan(src, new.stamp, cmds, self._window, self.camera.T_base_camera)
        depth = prev.depth if prev.depth is not None else np.asarray(prev.cloud.depth)
        f32 = np.float32
        obs = adapt.Observation(new.rgb, np.asarray(new.T_world_camera, f32))
        inp = adapt.PredictionInputs(prev.rgb, np.asarray(depth, f32),
                                     np.asarray(self.camera.K, f32),
                                     np.asarray(prev.T_world_camera, f32), plan)
        return obs, inp

    def __call__(self, prev: Prepared | None, new: Prepared) -> dict[str, Any]:
        """Updates the gains with ``new`` (nothing for the first frame); returns what the
        receiver records of it."""
        if prev is None:
            return {}
        obs, inp = self.inputs(prev, new)
        t0 = time.perf_counter()
        state = adapt.adapt_step(self.config, self.state, obs, inp)
        jax.block_until_ready(state.params)
        ms = (time.perf_counter() - t0) * 1e3
        self.state = state
        mu, eta = self.gains
        loss = float(state.loss)
        rec = {"adapt_ms": ms, "mu": mu, "eta": eta,
               "adapt_loss": loss if math.isfinite(loss) else None,
               "adapt_verdict": adapt.VERDICTS[int(state.verdict)], "adapt_source": prev.index}
        self.updates.append({"frame": new.index, **rec})
        return rec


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

    Call :meth:`close` (or use it as a context manager) to stop the receiver thread.
    """

    def __init__(self, camera_model: CameraModel, pipeline_config: pipeline.PipelineConfig,
                 params: dict, config: RuntimeConfig | None = None,
                 use_sensor_depth: bool = True, adapt_from: tuple[float, float] | None = None,
                 clock=None) -> None:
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
            from jaxcomp import _malloc

            _malloc.tune()
        self._K = np.asarray(camera_model.K, np.float32)
        self._commands = _Commands()
        self._odometry = _Odometry(camera_model.T_base_camera)
        self._window = self.config.command_window or WINDOW_STEP
        self._arrivals: list[float] = []
        self.adapter = None
        if adapt_from is not None:
            self.adapter = OnlineAdapter(camera_model, params, adapt_from, self._commands,
                                         self._odometry, self.config.command_window)
        self.receiver = Receiver(self._prepare, sync=self.config.sync, after=self.adapter)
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
            if depth is None:
                raise JaxcompError(f"{where}: no sensor depth (use the depth network)")
            if depth.shape != (h, w):
                raise JaxcompError(f"{where}: depth is {depth.shape[1]}x{depth.shape[0]}, "
                                   f"the camera {w}x{h}")
        cloud = pipeline.prepare_frame(self.params, self.pipeline_config, rgb,
                                       depth, self._K, np.asarray(frame.T_world_camera,
                                                                  np.float32))
        jax.block_until_ready(cloud)
        t2 = time.perf_counter()
        return Prepared(int(frame.index), float(frame.stamp), arrival, rgb, depth,
                        np.asarray(frame.T_world_camera, np.float64), cloud,
                        (t1 - t0) * 1e3, (t2 - t1) * 1e3, t2)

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
        got = self._prepare(frame, frame.stamp)
        t1 = time.perf_counter()
        odom = self._odometry.at_frame(got.stamp, got.T_world_camera, got.stamp)
        plan = _plan(odom, got.stamp + 1.0 / self.config.fps, self._commands.snapshot(),
                     self._window, self.camera.T_base_camera)
        _display(self.display_params(), self.display_config, got.cloud, plan)
        t2 = time.perf_counter()
        out = {"receiver_s": t1 - t0, "display_s": t2 - t1}
        if self.adapter is not None:
            cmds = self._commands.snapshot()
            win = self.adapter._window or window_size(_window_need(
                cmds, got.stamp, got.stamp + 1.0))
            self.adapter._window = win
            plan = _plan(odom, got.stamp + 0.2, cmds, win, self.camera.T_base_camera)
            obs = adapt.Observation(got.rgb, np.asarray(got.T_world_camera, np.float32))
            depth = got.depth if got.depth is not None else np.asarray(got.cloud.depth)
            inp = adapt.PredictionInputs(got.rgb, np.asarray(depth, np.float32), self._K,
                                         np.asarray(got.T_world_camera, np.float32), plan)
            jax.block_until_ready(adapt.adapt_step(self.adapter.config, self.adapter.state,
                                                   obs, inp).params)
            out["adapt_s"] = time.perf_counter() - t2
        if not self.config.sync and not self._gc_frozen:
            _freeze_gc()  # on the wall clock from here on: no full collection inside a tick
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
        need = window_size(_window_need(cmds, odom.stamp, t))
        if need > self._window:
            self._window = need  # a longer horizon than seen so far: one more compile
        plan = _plan(odom, float(t), cmds, self._window, self.camera.T_base_camera)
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
            _thaw_gc()

    def __enter__(self) -> Runtime:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
