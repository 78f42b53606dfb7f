"""``SynthConfig``: stage, image size, drive, true kinematics and seed of a synthetic sequence."""

from __future__ import annotations

from dataclasses import dataclass, field

from jaxcomp.data.synth.world import STAGE_PARAMS


@dataclass(frozen=True)
class SynthConfig:
    """Configuration of a synthetic sequence.

    Attributes:
      stage: "early", "middle" or "late".
      width: image width [px].
      height: image height [px].
      n_frames: number of frames.
      rate_hz: frame rate [Hz] (timestamps t0 + i / rate_hz).
      mu: TRUE skid-steer linear slip factor (x' = mu v cos theta).
      eta: TRUE skid-steer angular factor (theta' = eta omega).
      seed: seed of the world, the commands and the terrain.
      depth_range: (min, max) metres of valid depth.
      turning: from 30% of the drive the robot turns (towards +-90 deg) into a headland: the
        rows end there and a second block of rows starts HEADLAND_WIDTH further on.
      v_range: forward-speed command range [m/s].
      t0: timestamp of the first frame [s].
      camera_height: camera height above the base origin [m].
      camera_forward: camera offset ahead of the base origin [m].
      camera_pitch_deg: camera pitch below horizontal [deg].
      roll_deg: terrain roll amplitude [deg]; pitch_deg: terrain pitch amplitude [deg];
        bob_m: vertical bob amplitude [m]: smooth random motion no kinematic model predicts.
      supersample: odd anti-aliasing factor (1 = exact, the default).
      name: sequence name (default synth-<stage>-s<seed>).
    """

    stage: str = "middle"
    width: int = 320
    height: int = 180
    n_frames: int = 48
    rate_hz: float = 16.0
    mu: float = 0.9
    eta: float = 0.8
    seed: int = 0
    depth_range: tuple[float, float] = (0.2, 20.0)
    turning: bool = False
    v_range: tuple[float, float] = (0.3, 0.6)
    t0: float = 0.0
    camera_height: float = 0.35
    camera_forward: float = 0.10
    camera_pitch_deg: float = 6.0
    roll_deg: float = 2.0
    pitch_deg: float = 1.5
    bob_m: float = 0.01
    supersample: int = 1
    name: str | None = field(default=None)

    def __post_init__(self) -> None:
        if self.stage not in STAGE_PARAMS:
            raise ValueError(f"stage must be early, middle or late, got {self.stage!r}")
        if self.n_frames < 1 or self.width < 2 or self.height < 2 or self.rate_hz <= 0:
            raise ValueError("n_frames >= 1, width/height >= 2 and rate_hz > 0 are required")
        if not (self.mu > 0 and self.eta > 0):
            raise ValueError(f"mu and eta must be > 0, got {self.mu}, {self.eta}")
