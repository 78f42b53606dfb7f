"""The runtime's buffers: the arrived odometry (bounded, interpolated) and the operator's
commands, and the kinematic plan they give a display tick."""

from __future__ import annotations

import bisect
import math
import threading
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import camera, kinematics, pipeline
from jaxcomp.data.poses import interpolate_poses
from jaxcomp.errors import JaxcompError

# Odometry older than this behind the newest message is dropped (once twice as much has
# gathered), so that a node running for hours holds minutes of it, not all: frames, however
# late, are seconds old. [s]
ODOMETRY_KEEP_S = 600.0
WINDOW_STEP = 16  # command windows grow in steps of this many commands (one compile each)


def window_size(n: int) -> int:
    """A command window that holds ``n`` commands, rounded up to a multiple of 16."""
    return int(WINDOW_STEP * math.ceil(max(n, 1) / WINDOW_STEP))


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


class Commands:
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


class Odometry:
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


def plan_from_odometry(odom: OdometrySample, t_end: float, commands: tuple[np.ndarray, np.ndarray],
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


def window_need(commands: tuple[np.ndarray, np.ndarray], t0: float, t1: float) -> int:
    ct = commands[0]
    i0 = max(int(np.searchsorted(ct, t0, side="right")) - 1, 0)
    i1 = max(int(np.searchsorted(ct, t1, side="right")), i0 + 1)
    return i1 - i0
