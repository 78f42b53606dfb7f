"""The synthetic robot's drive along the row gap (numpy).

The robot follows the skid-steer model (REFERENCE.md)
x' = mu v cos(theta), y' = mu v sin(theta), theta' = eta omega, with the TRUE mu and eta of the
config. Commands (v, omega) are piecewise constant at 20 Hz, chosen by a small row-keeping
controller plus smooth random variation, and the state is integrated exactly (circular arcs).
On the flat surface, terrain roll, pitch and a vertical bob (smooth random, that no kinematic
model predicts) are added to the base pose; on the uneven one the rigid robot is settled on
its four wheels on the ground instead (:func:`jaxcomp.data.synth.surface.settle`). Optional
odometry noise perturbs the recorded poses, never the rendered ones.

Deliberately independent of jaxcomp.kinematics and jaxcomp.camera: the tests compare the two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jaxcomp.data.synth.config import SynthConfig
from jaxcomp.data.synth.surface import settle
from jaxcomp.data.synth.world import surface_for

CMD_RATE_HZ = 20.0  # operator command rate (TerraSentia /motion_command)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A simulated drive.

    Attributes:
      cmd_times: (M,) float64 command timestamps (20 Hz).
      cmds: (M, 2) float64 (v, omega) commands, each in effect until the next.
      frame_times: (N,) float64 frame timestamps.
      frame_cmds: (N, 2) float64 command in effect at each frame.
      planar: (N, 3) float64 (x, y, theta) from the skid-steer model.
      terrain: (N, 3) float64 (roll, pitch, z) of the base: the smooth random motion (flat
        surface) or the robot settled on its ground (uneven).
      T_world_base: (N, 4, 4) float64, the true poses (the images are rendered from them).
      path_xy: (P, 2) float64 densely sampled xy path (for clearing the world).
      x_row_end: end of the rows along x (turning) or None.
      T_world_base_odom: (N, 4, 4) float64 the recorded (odometry) poses: T_world_base with
        the config's odometry noise (equal to it without noise).
    """

    cmd_times: np.ndarray
    cmds: np.ndarray
    frame_times: np.ndarray
    frame_cmds: np.ndarray
    planar: np.ndarray
    terrain: np.ndarray
    T_world_base: np.ndarray
    path_xy: np.ndarray
    x_row_end: float | None
    T_world_base_odom: np.ndarray


def _arc(state: np.ndarray, v: float, w: float, dt: float, mu: float, eta: float) -> np.ndarray:
    """Exact skid-steer step for constant (v, w) over dt (a circular arc or a line)."""
    x, y, th = state
    lin, ang = mu * v, eta * w
    th1 = th + ang * dt
    if abs(ang) < 1e-12:
        return np.array([x + lin * dt * math.cos(th), y + lin * dt * math.sin(th), th1])
    r = lin / ang
    return np.array([x + r * (math.sin(th1) - math.sin(th)), y - r * (math.cos(th1) - math.cos(th)),
                     th1])  # fmt: skip


def integrate_skid_steer(
    state0: np.ndarray,
    cmd_times: np.ndarray,
    cmds: np.ndarray,
    query: np.ndarray,
    mu: float,
    eta: float,
) -> np.ndarray:
    """Exactly integrates x' = mu v cos th, y' = mu v sin th, th' = eta w under zero-order-hold
    commands.

    Args:
      state0: (3,) float (x, y, theta) at cmd_times[0].
      cmd_times: (M,) float increasing command times.
      cmds: (M, 2) float (v, omega); command k holds on [cmd_times[k], cmd_times[k+1]).
      query: (N,) float increasing times >= cmd_times[0].
      mu: linear factor. eta: angular factor.

    Returns:
      (N, 3) float64 states at the query times.
    """
    out = np.zeros((len(query), 3))
    state = np.asarray(state0, dtype=np.float64)
    k, t = 0, float(cmd_times[0])
    for n, tq in enumerate(np.asarray(query, dtype=np.float64)):
        while k + 1 < len(cmd_times) and cmd_times[k + 1] <= tq:
            state = _arc(state, *cmds[k], cmd_times[k + 1] - t, mu, eta)
            t = float(cmd_times[k + 1])
            k += 1
        out[n] = _arc(state, *cmds[k], tq - t, mu, eta)
    return out


class _Smooth:
    """A smooth random signal in [-1, 1]: a normalised sum of random sinusoids."""

    def __init__(self, rng: np.random.Generator, f_lo: float, f_hi: float, n: int = 4):
        self.f = rng.uniform(f_lo, f_hi, n)
        self.ph = rng.uniform(0, 2 * np.pi, n)
        self.a = rng.uniform(0.5, 1.0, n)
        self.a /= self.a.sum()

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)[..., None]
        return np.sum(self.a * np.sin(2 * np.pi * self.f * t + self.ph), -1)


def _rpy_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), (N, 3, 3)."""
    cr, sr, cp, sp_, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                               np.cos(yaw), np.sin(yaw))  # fmt: skip
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp_ * sr - sy * cr
    R[..., 0, 2] = cy * sp_ * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp_ * sr + cy * cr
    R[..., 1, 2] = sy * sp_ * cr - cy * sr
    R[..., 2, 0] = -sp_
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def simulate_trajectory(config: SynthConfig) -> Trajectory:
    """Simulates the robot: 20 Hz controller commands, exact skid-steer motion, terrain motion.

    The controller does not know mu/eta: it steers omega = -(1.5 y + 2.0 theta) toward the gap
    centre (y = 0, theta = 0) plus smooth random variation; v follows a smooth random profile
    within ``v_range``. With ``turning``, from 30% of the drive it tracks a heading that ramps at
    0.45 rad/s to +-90 degrees, and the rows end where the turn starts.
    """
    rng = np.random.default_rng([int(config.seed), 2])
    dt_c = 1.0 / CMD_RATE_HZ
    frame_times = config.t0 + np.arange(config.n_frames) / config.rate_hz
    duration = frame_times[-1] - config.t0
    n_cmd = int(math.floor(duration / dt_c + 1e-9)) + 1
    cmd_times = config.t0 + np.arange(n_cmd) * dt_c
    v_sig, w_sig = _Smooth(rng, 0.05, 0.3), _Smooth(rng, 0.1, 0.6)
    v_lo, v_hi = config.v_range
    v_mid, v_amp = (v_lo + v_hi) / 2, (v_hi - v_lo) / 2
    state = np.array([0.0, rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03)])
    state0 = state.copy()
    turn_sign = float(rng.choice([-1.0, 1.0]))
    t_turn = config.t0 + 0.3 * duration
    cmds = np.zeros((n_cmd, 2))
    x_turn = None
    for k, tk in enumerate(cmd_times):
        rel = tk - config.t0
        v = v_mid + v_amp * v_sig(rel)
        if config.turning and tk >= t_turn:
            if x_turn is None:
                x_turn = float(state[0])
            th_des = turn_sign * min(0.45 * (tk - t_turn), np.pi / 2)
            w = 0.45 * turn_sign * (th_des < turn_sign * np.pi / 2) + 2.0 * (th_des - state[2])
        else:
            w = -(1.5 * state[1] + 2.0 * state[2]) + 0.15 * w_sig(rel)
        cmds[k] = [v, float(np.clip(w, -0.8, 0.8))]
        if k + 1 < n_cmd:
            state = _arc(state, v, cmds[k, 1], dt_c, config.mu, config.eta)
    planar = integrate_skid_steer(state0, cmd_times, cmds, frame_times, config.mu, config.eta)
    # The command in effect at a frame: the last one sent at or before its timestamp.
    k_idx = np.searchsorted(cmd_times, frame_times, side="right") - 1
    frame_cmds = cmds[k_idx]
    roll_s, pitch_s, bob_s = (_Smooth(rng, 0.3, 2.0) for _ in range(3))
    rel = frame_times - config.t0
    terrain = np.stack([
        np.deg2rad(config.roll_deg) * roll_s(rel),
        np.deg2rad(config.pitch_deg) * pitch_s(rel),
        config.bob_m * bob_s(rel),
    ], -1)  # fmt: skip
    surface = surface_for(config)
    if surface is not None:  # the drawn motion is replaced by the ground's (same draws)
        terrain = settle(surface, planar, config.wheelbase_m, config.track_m,
                         config.wheel_radius_m)
    T_wb = _base_poses(planar, terrain)
    T_odom = T_wb
    if config.odom_noise_m > 0 or config.odom_noise_deg > 0:
        noise = np.random.default_rng([int(config.seed), 4]).normal(0.0, 1.0,
                                                                     (config.n_frames, 6))
        dxyz = config.odom_noise_m * noise[:, :3]
        drpy = np.deg2rad(config.odom_noise_deg) * noise[:, 3:]
        T_odom = _base_poses(planar + np.stack([dxyz[:, 0], dxyz[:, 1], drpy[:, 2]], -1),
                             terrain + np.stack([drpy[:, 0], drpy[:, 1], dxyz[:, 2]], -1))
    dense_t = config.t0 + np.linspace(0, duration, max(2, int(duration * 20) + 2))
    path = integrate_skid_steer(state0, cmd_times, cmds, dense_t, config.mu, config.eta)[:, :2]
    x_end = None
    if config.turning:
        x_end = (x_turn if x_turn is not None else float(path[-1, 0])) + 0.1
    return Trajectory(cmd_times, cmds, frame_times, frame_cmds, planar, terrain, T_wb, path,
                      x_end, T_odom)  # fmt: skip


def _base_poses(planar: np.ndarray, terrain: np.ndarray) -> np.ndarray:
    """(N, 4, 4) T_world_base from (x, y, theta) and (roll, pitch, z)."""
    T_wb = np.zeros((len(planar), 4, 4))
    T_wb[:, :3, :3] = _rpy_matrix(terrain[:, 0], terrain[:, 1], planar[:, 2])
    T_wb[:, :3, 3] = np.stack([planar[:, 0], planar[:, 1], terrain[:, 2]], -1)
    T_wb[:, 3, 3] = 1.0
    return T_wb
