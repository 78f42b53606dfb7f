"""The synthetic field's ground: flat, or a smooth height field, and the robot settled on it.

``jaxcomp synth --surface uneven`` replaces the soil plane z = 0 by

    h(x, y) = -A_f cos(2 pi y / ROW_SPACING) + sum_i a_i sin(k_i . (x, y) + phi_i),      (S1)

furrows along the rows (rows at y = (k + 1/2) ROW_SPACING stand on the ridges, the robot's gap
at y = 0 is a furrow) plus random swells of 0.5-3 m wavelength in random directions. Half the
variance is the furrows', half the swells', and the total's RMS over the plane is
``relief_m``: A_f^2 / 2 + sum_i a_i^2 / 2 = relief^2 (distinct frequencies do not correlate).

Ray casting needs two bounds of (S1), both exact sums of the terms' amplitudes:
|h| <= h_max = A_f + sum |a_i|, and the Hessian's norm <= curv = A_f k_f^2 + sum |a_i| |k_i|^2.

**The robot** (:func:`settle`) is a rigid body on four wheels of radius r at (+-L/2, +-W/2) of
the base, with no suspension. A wheel rests on the highest ground under its footprint: its
centre sits at max_{u, v} h(c + u f + v l) + sqrt(r^2 - u^2) over the tyre's contact patch
(u in [-r, r] along the heading f, v across the tyre's width along l), the lowest height at
which the wheel's circle clears the ground. The body is a rectangle on the four wheel centres
a (front left), b (front right), c (rear left), d (rear right): a rigid rectangle rests on the
higher of its two diagonals (of heights a + d and b + c) and rocks about it between the two
tripods it makes with the other wheels; it is set at their mean, whose centre is the high
diagonal's midpoint, max(a + d, b + c) / 2, and whose slopes are those of the least-squares
plane, ((a + b) - (c + d)) / (2 L) forward and ((a + c) - (b + d)) / (2 W) to the left. The
base origin lies on the contact plane, r below the wheel centres' along its normal. This is
not ``jaxcomp.ground.place``'s model (point contacts, the least-squares plane's mean height):
a predictor that assumes it cannot match the recorded attitude by construction.

Deliberately independent of jaxcomp.ground and jaxcomp.kinematics (numpy, float64): the tests
compare them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SURFACES = ("flat", "uneven")
N_SWELLS = 8
SWELL_WAVELENGTH = (0.5, 3.0)  # m
FURROW_SHARE = 0.5  # of the relief's variance
WHEEL_WIDTH = 0.05  # m across the tyre's contact patch
_FOOTPRINT_U = 33  # samples along the patch (the wheel's circle)
_FOOTPRINT_V = 3  # samples across it


@dataclass(frozen=True, eq=False)
class Surface:
    """A smooth height field (S1) of the module docstring.

    Attributes:
      furrow_amp: A_f [m].
      furrow_spacing: the rows' spacing [m] (the furrows' wavelength).
      wave_k: (N, 2) float64 wave vectors [rad/m] of the swells.
      wave_amp: (N,) float64 amplitudes a_i [m].
      wave_phase: (N,) float64 phases phi_i [rad].
    """

    furrow_amp: float
    furrow_spacing: float
    wave_k: np.ndarray
    wave_amp: np.ndarray
    wave_phase: np.ndarray

    @property
    def _kf(self) -> float:
        return 2.0 * math.pi / self.furrow_spacing

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """h(x, y) [m], float64, of points (...) [m]."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        arg = x[..., None] * self.wave_k[:, 0] + y[..., None] * self.wave_k[:, 1] + self.wave_phase
        return -self.furrow_amp * np.cos(self._kf * y) + np.sum(self.wave_amp * np.sin(arg), -1)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dh/dx, dh/dy) at points (...), float64."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        arg = x[..., None] * self.wave_k[:, 0] + y[..., None] * self.wave_k[:, 1] + self.wave_phase
        c = self.wave_amp * np.cos(arg)
        hx = np.sum(c * self.wave_k[:, 0], -1)
        hy = np.sum(c * self.wave_k[:, 1], -1) + self.furrow_amp * self._kf * np.sin(self._kf * y)
        return hx, hy

    def normal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(..., 3) unit upward normals (-h_x, -h_y, 1) / norm."""
        hx, hy = self.gradient(x, y)
        n = np.stack([-hx, -hy, np.ones_like(hx)], -1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    @property
    def h_max(self) -> float:
        """A bound of |h| [m]: A_f + sum |a_i|."""
        return float(abs(self.furrow_amp) + np.abs(self.wave_amp).sum())

    @property
    def curvature(self) -> float:
        """A bound of the Hessian's norm [1/m]: A_f k_f^2 + sum |a_i| |k_i|^2."""
        k2 = np.sum(self.wave_k ** 2, -1)
        return float(abs(self.furrow_amp) * self._kf ** 2 + np.sum(np.abs(self.wave_amp) * k2))


def make_surface(surface: str, relief_m: float, seed: int,
                 furrow_spacing: float) -> Surface | None:
    """The ground of a synthetic world: None for "flat" (the plane z = 0), else (S1).

    Args:
      surface: "flat" or "uneven".
      relief_m: the height field's RMS [m], >= 0.
      seed: the world's seed (its own random stream: a flat world draws nothing from it).
      furrow_spacing: the rows' spacing [m] (``world.ROW_SPACING``).

    Returns:
      The :class:`Surface`, or None.
    """
    if surface == "flat":
        return None
    if surface != "uneven":
        raise ValueError(f"unknown surface {surface!r} (expected {' or '.join(SURFACES)})")
    rng = np.random.default_rng([int(seed), 3])
    lam = np.exp(rng.uniform(*np.log(SWELL_WAVELENGTH), N_SWELLS))  # log-uniform wavelengths
    ang = rng.uniform(0.0, np.pi, N_SWELLS)
    k = (2 * np.pi / lam)[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    amp = lam * rng.uniform(0.5, 1.0, N_SWELLS)  # longer swells are taller
    amp *= relief_m * math.sqrt(2.0 * (1.0 - FURROW_SHARE)) / np.linalg.norm(amp)
    phase = rng.uniform(0.0, 2 * np.pi, N_SWELLS)
    return Surface(furrow_amp=relief_m * math.sqrt(2.0 * FURROW_SHARE),
                   furrow_spacing=furrow_spacing, wave_k=k, wave_amp=amp, wave_phase=phase)


def wheel_centre_heights(surface: Surface, planar: np.ndarray, wheelbase: float, track: float,
                         radius: float) -> np.ndarray:
    """Heights of the four wheel centres resting on the highest ground under their footprints.

    Args:
      surface: the ground.
      planar: (N, 3) float base (x, y, theta).
      wheelbase, track: L, W [m]; the wheels at (+-L/2, +-W/2) of the base (horizontally:
        a tilt of a few degrees moves them by r sin(tilt), a few mm, which this neglects).
      radius: r [m].

    Returns:
      (N, 4) float64 centre heights of the wheels front left, front right, rear left, rear
      right: max over the patch of h + sqrt(r^2 - u^2) (the module docstring).
    """
    planar = np.asarray(planar, np.float64)
    x, y, th = planar[:, 0:1], planar[:, 1:2], planar[:, 2:3]
    fwd = np.array([1.0, 1.0, -1.0, -1.0]) * wheelbase / 2
    left = np.array([1.0, -1.0, 1.0, -1.0]) * track / 2
    c, s = np.cos(th), np.sin(th)
    cx, cy = x + c * fwd - s * left, y + s * fwd + c * left  # (N, 4)
    u = np.linspace(-radius, radius, _FOOTPRINT_U)
    v = np.linspace(-WHEEL_WIDTH / 2, WHEEL_WIDTH / 2, _FOOTPRINT_V)
    uu, vv = (a.ravel() for a in np.meshgrid(u, v, indexing="ij"))
    px = cx[..., None] + c[..., None] * uu - s[..., None] * vv
    py = cy[..., None] + s[..., None] * uu + c[..., None] * vv
    lift = np.sqrt(np.maximum(radius * radius - uu * uu, 0.0))
    return np.max(surface.height(px, py) + lift, -1)


def settle(surface: Surface, planar: np.ndarray, wheelbase: float, track: float,
           radius: float) -> np.ndarray:
    """The rigid body's (roll, pitch, z) on its four wheels (the module docstring's model).

    Args:
      surface: the ground.
      planar: (N, 3) float base (x, y, theta).
      wheelbase, track, radius: L, W, r [m].

    Returns:
      (N, 3) float64 (roll [rad], pitch [rad], z [m]) of the base, in the convention
      R = Rz(theta) Ry(pitch) Rx(roll) (positive pitch tips the nose down); z is the base
      origin's height (on the contact plane, straight below the wheel-centre plane's centre).
    """
    a, b, c, d = wheel_centre_heights(surface, planar, wheelbase, track, radius).T
    sx = ((a + b) - (c + d)) / (2 * wheelbase)  # rise per metre forward
    sy = ((a + c) - (b + d)) / (2 * track)  # rise per metre to the left
    z_centres = np.maximum(a + d, b + c) / 2
    pitch = -np.arctan(sx)
    roll = np.arctan(sy / np.sqrt(1 + sx * sx))
    z = z_centres - radius * np.sqrt(1 + sx * sx + sy * sy)
    return np.stack([roll, pitch, z], -1)
