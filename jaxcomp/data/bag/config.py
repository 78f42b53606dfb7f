"""What an extraction reads: topic names, robot presets and the options of ``extract_bag``.

**The TerraSentia preset's camera mount.** The DeCompTeleop node's matrix ``M`` =
[[0, -1, 0, 0.06], [-0.05, 0, -0.9987, 0.2627], [0.9987, 0, -0.05, -0.147], [0, 0, 0, 1]] is
not an exact rotation (its rows have norm 0.99995). Its orthonormalised rotation (nearest
rotation by SVD, det +1) maps *base to camera*: read as p_cam = M p_base, its rows are the
optical axes expressed in the base frame: optical x (right) = (0, -1, 0) = base -y (the
robot's right), optical y (down) = (-0.05, 0, -0.9987) ~ base -z, and optical z (forward) =
(0.9987, 0, -0.05) ~ base +x, a forward camera pitched 2.9 degrees down. Read the other way
(p_base = M p_cam) the optical axis would point along base -y, sideways and level, which is
not a forward-looking ZED 2. So ``T_base_camera = inv(M)``: the left camera sits 0.16 m ahead
of, 0.06 m left of and 0.255 m above base_link (the 0.06 m is half the ZED 2's 12 cm
baseline). ``tests/data/test_bag.py`` checks these axes.

**The TerraSentia preset's wheel geometry** (sequence.json's ``robot`` block, read by
``--attitude ground``): wheelbase 0.29 m and track 0.26 m, the robot as the under-canopy
dataset's documentation describes it (Cuaran et al. 2024, the TerraSentia data of
``../shared/REFERENCE.md``: "wheel track 0.26 m, wheelbase 0.29 m, wheel radius 0.086 m").
``--wheelbase`` and ``--track`` override it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxcomp.data.poses import orthonormalize
from jaxcomp.data.sequence.schema import (
    STAGES,
    TERRAIN_PATTERN,
    K_problem,
    RobotGeometry,
    rigid_problem,
)
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError


@dataclass(frozen=True)
class Topics:
    """Topic names; None means "not set" (auto-detected by type when no preset is used)."""

    image: str | None = None
    depth: str | None = None
    camera_info: str | None = None
    odom: str | None = None
    cmd: str | None = None
    tf_static: str = "/tf_static"

    def merged(self, other: Topics) -> Topics:
        """``self`` with every name ``other`` sets replaced by ``other``'s."""
        return Topics(**{
            k: getattr(other, k) if getattr(other, k) is not None else getattr(self, k)
            for k in self.__dataclass_fields__
        })  # fmt: skip


TERRASENTIA_NODE_MATRIX = (
    (0.0, -1.0, 0.0, 0.06),
    (-0.05, 0.0, -0.9987, 0.2627),
    (0.9987, 0.0, -0.05, -0.147),
    (0.0, 0.0, 0.0, 1.0),
)


def terrasentia_T_base_camera() -> np.ndarray:
    """T_base_camera (4, 4) float64 of the TerraSentia's ZED 2 left optical frame.

    The node's matrix maps base to camera (see the module docstring), so its rotation is
    orthonormalised and the rigid transform inverted: T_base_camera = [R^T | -R^T t].
    """
    M = np.asarray(TERRASENTIA_NODE_MATRIX, dtype=np.float64)
    R = orthonormalize(M[:3, :3])
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ M[:3, 3]
    return T


@dataclass(frozen=True)
class Preset:
    """A robot's topic names and camera mount."""

    name: str
    topics: Topics
    T_base_camera: tuple[tuple[float, ...], ...] | None = None
    robot: tuple[float, float] | None = None  # (wheelbase_m, track_m)


PRESETS: dict[str, Preset] = {
    "terrasentia": Preset(
        name="terrasentia",
        topics=Topics(
            image="/terrasentia/zed2/zed_node/left/image_rect_color/compressed",
            depth="/terrasentia/zed2/zed_node/depth/depth_registered",
            camera_info="/terrasentia/zed2/zed_node/left/camera_info",
            odom="/terrasentia/zed2/zed_node/odom",
            cmd="/terrasentia/motion_command",
        ),
        T_base_camera=tuple(tuple(r) for r in terrasentia_T_base_camera().tolist()),
        robot=(0.29, 0.26),
    ),
}


def intrinsics_matrix(K, what: str = "K") -> np.ndarray:
    """``K`` (9 numbers) as (3, 3) float64 pinhole intrinsics, checked.

    Raises:
      ConfigError: ``what`` is not 9 finite numbers with fx > 0, fy > 0 and last row [0, 0, 1]
        (the message starts with ``what: ``, or without it when ``what`` is empty).
    """
    m = _finite_matrix(K, 3, what)
    why = K_problem(m)
    if why is not None:
        raise ConfigError(f"{_lead(what)}{why}, got {_numbers(m)}")
    return m


def rigid_matrix(T, what: str = "T_base_camera") -> np.ndarray:
    """``T`` (16 numbers, row-major) as a (4, 4) float64 rigid transform, checked.

    Raises:
      ConfigError: ``what`` is not 16 finite numbers forming a proper rotation (within 1e-4)
        and a translation, with last row [0, 0, 0, 1] (the message starts as
        :func:`intrinsics_matrix`'s).
    """
    m = _finite_matrix(T, 4, what)
    why = rigid_problem(m)
    if why is not None:
        raise ConfigError(f"{_lead(what)}{why}")
    return m


def _finite_matrix(x, n: int, what: str) -> np.ndarray:
    try:
        m = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{_lead(what)}expected {n * n} numbers") from None
    if m.size != n * n:
        raise ConfigError(f"{_lead(what)}expected {n * n} numbers, got {m.size}")
    m = m.reshape(n, n)
    if not np.all(np.isfinite(m)):
        raise ConfigError(f"{_lead(what)}every number must be finite, got {_numbers(m)}")
    return m


def _lead(what: str) -> str:
    return f"{what}: " if what else ""


def _numbers(m: np.ndarray) -> str:
    return " ".join(f"{x:g}" for x in m.ravel().tolist())


@dataclass(frozen=True)
class ExtractConfig:
    """Options of :func:`extract_bag`.

    The allowed values are declared on the fields (:mod:`jaxcomp.domains`; ``jaxcomp extract``
    derives its option checks from them); K, T_base_camera and depth_range are checked as a
    whole (:func:`intrinsics_matrix`, :func:`rigid_matrix`, :func:`check_depth_range`). A value
    outside raises :class:`jaxcomp.errors.ConfigError`.

    Attributes:
      preset: a key of :data:`PRESETS`, or None.
      topics: topic names overriding the preset's (None entries keep the preset's / auto-detect).
      use_depth: read the depth topic if the bag has it (depth is optional).
      rate_hz: keep the frame nearest each tick of a clock at this rate; None keeps all.
      K: (3, 3) intrinsics overriding camera_info, as nested tuples; None uses camera_info.
      T_base_camera: (4, 4) camera mount overriding /tf_static and the preset.
      ignore_distortion: accept a camera_info with non-zero distortion.
      sync_tolerance_s: max |image stamp - depth stamp| for a frame to get that depth.
      odom_max_gap_s: max gap between the two odometry samples a pose is interpolated between.
      stage: growth stage written to sequence.json.
      depth_range: (min, max) metres written to sequence.json, 0 <= min < max <= 65535 /
        depth_scale.
      depth_scale: depth PNG units per metre.
      rgb_format: "png", "jpg" or "auto" (jpg for a JPEG CompressedImage topic, else png).
      jpeg_quality: JPEG quality when rgb_format resolves to jpg.
      overwrite: replace an existing output sequence.
      name: sequence name (default: the bag's stem).
      terrain: terrain name written to sequence.json (None: none written).
      wheelbase_m, track_m: the robot's wheel geometry written to sequence.json's ``robot``
        block (given together; None: the preset's, else none written).
    """

    preset: str | None = setting(None, choices=tuple(PRESETS))
    topics: Topics = field(default_factory=Topics)
    use_depth: bool = True
    rate_hz: float | None = setting(None, gt=0.0)
    K: tuple[tuple[float, ...], ...] | None = None
    T_base_camera: tuple[tuple[float, ...], ...] | None = None
    ignore_distortion: bool = False
    sync_tolerance_s: float = setting(0.01, ge=0.0)
    odom_max_gap_s: float = setting(0.2, gt=0.0)
    stage: str = setting("unknown", choices=STAGES)
    depth_range: tuple[float, float] = setting((0.2, 20.0), ge=0.0, sequence=True)
    depth_scale: float = setting(1000.0, gt=0.0)
    rgb_format: str = setting("auto", choices=("auto", "png", "jpg"))
    jpeg_quality: int = setting(95, ge=0, le=100)
    overwrite: bool = False
    name: str | None = setting(None, kind="str")
    terrain: str | None = setting(None, pattern=TERRAIN_PATTERN)
    wheelbase_m: float | None = setting(None, kind="float", gt=0.0, le=20.0)
    track_m: float | None = setting(None, kind="float", gt=0.0, le=20.0)

    def __post_init__(self) -> None:
        check_fields(self)
        if (self.wheelbase_m is None) != (self.track_m is None):
            raise ConfigError("give the robot's wheelbase and track together")
        if self.K is not None:
            intrinsics_matrix(self.K)
        if self.T_base_camera is not None:
            rigid_matrix(self.T_base_camera)
        check_depth_range(self.depth_range, self.depth_scale)


def robot_geometry(config: ExtractConfig):
    """The :class:`~jaxcomp.data.sequence.RobotGeometry` an extraction writes: the options',
    else the preset's, else None."""
    if config.wheelbase_m is not None:
        return RobotGeometry(config.wheelbase_m, config.track_m)
    preset = PRESETS[config.preset] if config.preset else None
    if preset is not None and preset.robot is not None:
        return RobotGeometry(*preset.robot)
    return None


def check_depth_range(depth_range, depth_scale: float, what: str = "depth_range") -> None:
    """Refuses a depth range that is not (min, max) with min < max, or whose max a 16-bit depth
    PNG at ``depth_scale`` units per metre cannot hold (65535 / depth_scale m).

    Raises:
      ConfigError: starting with ``what`` (or with "must" when it is empty).
    """
    dr = tuple(depth_range)
    lead = f"{what} " if what else ""
    if len(dr) != 2:
        raise ConfigError(f"{lead}must be MIN MAX, got {len(dr)} values")
    lo, hi = (float(x) for x in dr)
    if not lo < hi:
        raise ConfigError(f"{lead}must have MIN < MAX, got {lo:g} {hi:g}")
    top = 65535 / float(depth_scale)
    if hi > top:
        raise ConfigError(f"{lead}must have MAX <= {top:g} m (what a 16-bit depth PNG holds at "
                          f"depth_scale {float(depth_scale):g}), got {hi:g}")  # fmt: skip
