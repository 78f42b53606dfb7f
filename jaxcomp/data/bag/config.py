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
baseline). ``tests/test_bag.py`` checks these axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxcomp.data.poses import orthonormalize
from jaxcomp.errors import JaxcompError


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
    ),
}


@dataclass(frozen=True)
class ExtractConfig:
    """Options of :func:`extract_bag`.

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
      depth_range: (min, max) metres written to sequence.json.
      depth_scale: depth PNG units per metre.
      rgb_format: "png", "jpg" or "auto" (jpg for a JPEG CompressedImage topic, else png).
      jpeg_quality: JPEG quality when rgb_format resolves to jpg.
      overwrite: replace an existing output sequence.
      name: sequence name (default: the bag's stem).
    """

    preset: str | None = None
    topics: Topics = field(default_factory=Topics)
    use_depth: bool = True
    rate_hz: float | None = None
    K: tuple[tuple[float, ...], ...] | None = None
    T_base_camera: tuple[tuple[float, ...], ...] | None = None
    ignore_distortion: bool = False
    sync_tolerance_s: float = 0.01
    odom_max_gap_s: float = 0.2
    stage: str = "unknown"
    depth_range: tuple[float, float] = (0.2, 20.0)
    depth_scale: float = 1000.0
    rgb_format: str = "auto"
    jpeg_quality: int = 95
    overwrite: bool = False
    name: str | None = None

    def __post_init__(self) -> None:
        if self.preset is not None and self.preset not in PRESETS:
            raise JaxcompError(f"unknown preset {self.preset!r} (known: {', '.join(PRESETS)})")
        if self.rate_hz is not None and not (self.rate_hz > 0 and np.isfinite(self.rate_hz)):
            raise JaxcompError(f"--rate must be a positive number, got {self.rate_hz}")
        if self.rgb_format not in ("auto", "png", "jpg"):
            raise JaxcompError(f"rgb_format must be auto, png or jpg, got {self.rgb_format!r}")
