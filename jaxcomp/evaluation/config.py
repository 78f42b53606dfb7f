"""Settings of the offline evaluation: the methods, the score constants, :class:`EvalConfig`."""

from __future__ import annotations

import dataclasses
from typing import Any

from jaxcomp import baselines
from jaxcomp.errors import JaxcompError

METHODS = ("last", "cs", "homography", "ours", "ours-telea", "ours-holes")
# PSNR of identical images is +inf; per-frame values are capped at 100 dB so that one static
# frame cannot make a sequence mean infinite (or the JSON invalid).
PSNR_CAP = 100.0
HOLE_COLOR = (0.0, 1.0, 0.0)  # the paper's hole colour, for ours-holes
TELEA_RADIUS = 3


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Settings of an offline evaluation.

    Attributes:
      delays: delays k [frames], evaluated in increasing order.
      methods: names from :data:`METHODS`.
      depth: "sensor" (the recorded depth, filled by ``depth_fill``) or the path of a depth
        checkpoint (converted, or a training workdir: its latest step) for ``ours``.
      poses: "gt" or "kinematics".
      mu, eta: slip gains of the kinematic model (``poses="kinematics"`` and ``cs``).
      stride: evaluate every ``stride``-th frame t.
      seed: picks the frames of the qualitative grids (every method is deterministic).
      cs_zref: Z_ref [m] of crop-and-scale.
      ground: the homography's plane, "base" or "world" (:func:`jaxcomp.baselines.ground_plane`).
      gamma: blending temperature of ``ours``.
      radius, footprint: the renderer's sphere-radius rule and its s (see PipelineConfig).
      depth_fill: a :class:`jaxcomp.fill.DepthFill`, None for the pipeline default.
      ms_ssim_scales: MS-SSIM scales; None picks 5, or the largest that the smallest sequence
        allows (the documented fallback of :func:`jaxcomp.metrics.ms_ssim`, with a warning).
      lpips_weights: LPIPS weights file (``jaxcomp convert lpips``), or None for null LPIPS.
      grid_frames: frames per sequence kept for the qualitative grids.
    """

    delays: tuple[int, ...] = (1, 5, 10)
    methods: tuple[str, ...] = ("last", "cs", "homography", "ours")
    depth: str = "sensor"
    poses: str = "gt"
    mu: float = 1.0
    eta: float = 1.0
    stride: int = 1
    seed: int = 0
    cs_zref: float = baselines.CS_ZREF_DEFAULT
    ground: str = "base"
    gamma: float | None = None
    radius: str = "pixel"
    footprint: float | None = None
    depth_fill: Any = None
    ms_ssim_scales: int | None = None
    lpips_weights: str | None = None
    grid_frames: int = 1

    def __post_init__(self):
        delays = tuple(sorted({int(k) for k in self.delays}))
        if not delays or delays[0] < 1:
            raise JaxcompError(f"eval: delays must be positive frame counts, got {self.delays}")
        object.__setattr__(self, "delays", delays)
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise JaxcompError(f"eval: unknown method(s) {', '.join(bad) or '(none given)'} "
                               f"(choose from {', '.join(METHODS)})")
        if len(set(self.methods)) != len(self.methods):
            raise JaxcompError(f"eval: a method is listed twice in {','.join(self.methods)}")
        if self.poses not in ("gt", "kinematics"):
            raise JaxcompError(f"eval: poses must be gt or kinematics, got {self.poses!r}")
        if self.stride < 1:
            raise JaxcompError(f"eval: stride must be >= 1, got {self.stride}")
        if not self.cs_zref > 0:
            raise JaxcompError(f"eval: the cs reference depth must be > 0, got {self.cs_zref}")
        if self.ground not in ("base", "world"):
            raise JaxcompError(f"eval: ground must be base or world, got {self.ground!r}")
        if self.radius not in ("pixel", "paper"):
            raise JaxcompError(f"eval: radius must be pixel or paper, got {self.radius!r}")

    def to_json(self) -> dict:
        """The settings as a JSON object (recorded in results.json)."""
        d = dataclasses.asdict(self)
        d["delays"] = list(self.delays)
        d["methods"] = list(self.methods)
        d["depth_fill"] = None if self.depth_fill is None else dataclasses.asdict(self.depth_fill)
        return d
