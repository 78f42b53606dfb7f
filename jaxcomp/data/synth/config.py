"""``SynthConfig``: stage, image size, drive, true kinematics and seed of a synthetic sequence."""

from __future__ import annotations

from dataclasses import dataclass

from jaxcomp.data.sequence.schema import TERRAIN_PATTERN
from jaxcomp.data.synth.surface import SURFACES
from jaxcomp.data.synth.world import STAGE_PARAMS
from jaxcomp.domains import GAIN, MAX_FRAMES, RATE_HZ, SIDE, check_fields, setting
from jaxcomp.errors import ConfigError

# Longest drive (n_frames - 1) / rate_hz [s]: the 20 Hz commands and the dense path are
# simulated in memory, so a rate of 1e-6 Hz must be refused before it allocates 1e9 commands.
MAX_DURATION_S = 3600.0
# The 16-bit depth PNGs hold millimetres (depth_scale 1000): at most 65.535 m.
MAX_DEPTH_M = 65.535


@dataclass(frozen=True)
class SynthConfig:
    """Configuration of a synthetic sequence.

    Every field's allowed values are declared on it (:mod:`jaxcomp.domains`); ``jaxcomp synth``
    derives its option checks from them.

    Attributes:
      stage: "early", "middle" or "late".
      width: image width [px], in [2, 8192].
      height: image height [px], in [2, 8192].
      n_frames: number of frames, in [1, 100000].
      rate_hz: frame rate [Hz] (timestamps t0 + i / rate_hz), in [0.01, 1000]; the drive,
        (n_frames - 1) / rate_hz, lasts at most MAX_DURATION_S.
      mu: TRUE skid-steer linear slip factor (x' = mu v cos theta), in (0, 10].
      eta: TRUE skid-steer angular factor (theta' = eta omega), in (0, 10].
      seed: seed of the world, the commands and the terrain, >= 0.
      depth_range: (min, max) metres of valid depth, 0 <= min < max <= MAX_DEPTH_M.
      turning: from 30% of the drive the robot turns (towards +-90 deg) into a headland: the
        rows end there and a second block of rows starts HEADLAND_WIDTH further on.
      v_range: forward-speed command range [m/s], 0 <= min <= max.
      t0: timestamp of the first frame [s], >= 0 (ROS time, for a bag, cannot be negative).
      camera_height: camera height above the base origin [m], > 0.
      camera_forward: camera offset ahead of the base origin [m].
      camera_pitch_deg: camera pitch below horizontal [deg], in (-90, 90).
      roll_deg: terrain roll amplitude [deg]; pitch_deg: terrain pitch amplitude [deg];
        bob_m: vertical bob amplitude [m]: smooth random motion no kinematic model predicts
        (each >= 0), the flat surface's attitude (an uneven one's comes from its ground).
      supersample: odd anti-aliasing factor >= 1 (1 = exact, the default).
      name: sequence name (default synth-<stage>-s<seed>).
      terrain: terrain name written to sequence.json (None: none written).
      surface: "flat" (the plane z = 0 and the smooth random attitude above, the default:
        the same worlds as before the option existed) or "uneven" (furrows and swells, the
        robot's z, roll and pitch settled on them; :mod:`jaxcomp.data.synth.surface`).
      relief_m: the uneven ground's RMS height [m], in [0, 0.5].
      wheelbase_m, track_m: the robot's wheel geometry [m] (> 0; TerraSentia's 0.29 and
        0.26, REFERENCE.md), written to sequence.json's "robot".
      wheel_radius_m: the wheels' radius [m] (> 0; TerraSentia's 0.086), for the uneven
        ground's contact model.
      odom_noise_m, odom_noise_deg: standard deviation of independent Gaussian noise added
        per frame to the recorded base pose's x, y, z [m] and to its roll, pitch, yaw [deg]
        (>= 0; 0: exact odometry). The images are rendered from the true pose.
      depth_noise: standard deviation of the depth's multiplicative Gaussian noise, a
        fraction of the depth (>= 0; 0: exact depth).
    """

    stage: str = setting("middle", choices=tuple(STAGE_PARAMS))
    width: int = setting(320, **SIDE)
    height: int = setting(180, **SIDE)
    n_frames: int = setting(48, ge=1, le=MAX_FRAMES)
    rate_hz: float = setting(16.0, **RATE_HZ)
    mu: float = setting(0.9, **GAIN)
    eta: float = setting(0.8, **GAIN)
    seed: int = setting(0, ge=0)
    depth_range: tuple[float, float] = setting((0.2, 20.0), ge=0.0, le=MAX_DEPTH_M,
                                               sequence=True)  # fmt: skip
    turning: bool = False
    v_range: tuple[float, float] = setting((0.3, 0.6), ge=0.0, sequence=True)
    t0: float = setting(0.0, ge=0.0)
    camera_height: float = setting(0.35, gt=0.0)
    camera_forward: float = setting(0.10)
    camera_pitch_deg: float = setting(6.0, gt=-90.0, lt=90.0)
    roll_deg: float = setting(2.0, ge=0.0)
    pitch_deg: float = setting(1.5, ge=0.0)
    bob_m: float = setting(0.01, ge=0.0)
    supersample: int = setting(1, ge=1)
    name: str | None = setting(None, kind="str")
    terrain: str | None = setting(None, pattern=TERRAIN_PATTERN)
    surface: str = setting("flat", choices=SURFACES)
    relief_m: float = setting(0.03, ge=0.0, le=0.5)
    wheelbase_m: float = setting(0.29, gt=0.0, le=10.0)
    track_m: float = setting(0.26, gt=0.0, le=10.0)
    wheel_radius_m: float = setting(0.086, gt=0.0, le=2.0)
    odom_noise_m: float = setting(0.0, ge=0.0, le=1.0)
    odom_noise_deg: float = setting(0.0, ge=0.0, le=10.0)
    depth_noise: float = setting(0.0, ge=0.0, le=0.5)

    def __post_init__(self) -> None:
        check_fields(self)
        for key in ("depth_range", "v_range"):
            lo_hi = tuple(getattr(self, key))
            if len(lo_hi) != 2:
                raise ConfigError(f"{key} must be (min, max), got {len(lo_hi)} values")
        if not self.depth_range[0] < self.depth_range[1]:
            raise ConfigError(f"depth_range must have min < max, got {_pair(self.depth_range)}")
        if not self.v_range[0] <= self.v_range[1]:
            raise ConfigError(f"v_range must have min <= max, got {_pair(self.v_range)}")
        if self.supersample % 2 == 0:
            raise ConfigError(f"supersample must be odd, got {self.supersample}")
        duration = (self.n_frames - 1) / self.rate_hz
        if duration > MAX_DURATION_S:
            raise ConfigError(
                f"n_frames {self.n_frames} at rate_hz {self.rate_hz:g} make a drive of "
                f"{duration:g} s, longer than {MAX_DURATION_S:g} s"
            )


def _pair(v) -> str:
    return ", ".join(f"{float(x):g}" for x in v)
