"""Settings of the offline evaluation: the methods, the score constants, :class:`EvalConfig`."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from jaxcomp import baselines
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError

METHODS = ("last", "cs", "homography", "ours", "ours-pushpull", "ours-telea", "ours-holes")
# PSNR of identical images is +inf; per-frame values are capped at 100 dB so that one static
# frame cannot make a sequence mean infinite (or the JSON invalid).
PSNR_CAP = 100.0
HOLE_COLOR = (0.0, 1.0, 0.0)  # the paper's hole colour, for ours-holes
TELEA_RADIUS = 3
POSES = ("gt", "kinematics")
GROUNDS = ("base", "world")
RADII = ("pixel", "paper")
# jaxcomp.kinematics.ATTITUDES, spelled out so that the settings import without jax; the
# evaluation adds the "recorded" oracle.
ATTITUDES = ("hold", "rate", "damped")
EVAL_ATTITUDES = (*ATTITUDES, "recorded")
MAX_MS_SSIM_SCALES = 5  # len(jaxcomp.metrics.MS_SSIM_WEIGHTS), without importing the metrics


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Settings of an offline evaluation.

    Every setting's domain is declared on its field (:func:`jaxcomp.domains.setting`): the
    dataclass refuses a value outside it, and ``jaxcomp eval offline`` derives its options'
    checks from the same declarations.

    Attributes:
      delays: delays k [frames], integers >= 1; sorted and deduplicated.
      methods: names from :data:`METHODS`, each at most once.
      depth: "sensor" (the recorded depth, filled by ``depth_fill``) or the path of a depth
        checkpoint (converted, or a training workdir: its latest step) for ``ours``.
      poses: "gt" or "kinematics".
      mu, eta: slip gains (> 0) of the kinematic model (``poses="kinematics"`` and ``cs``).
      dynamics: a ``dynamics.json`` (or a ``jaxcomp train dynamics`` workdir holding one): each
        sequence takes mu, eta (and gamma, where the file has one and ``gamma`` is None) from
        its group (:func:`jaxcomp.dynamics.params_for`); excludes mu and eta.
      attitude: how ``poses="kinematics"`` predicts (z, roll, pitch): "hold", "rate" or
        "damped" (:attr:`jaxcomp.pipeline.PipelineConfig.attitude`), or "recorded", an oracle
        for measurement: the rollout's x, y and heading with the recorded z, roll and pitch of
        frame t + k, which splits the gap to ``poses="gt"`` into its attitude part and the
        rest.
      attitude_tau: tau [s] of "damped" (> 0; None: the pipeline's).
      odom_lead: K >= 0, odometry K frames fresher than the image: for delay k the rollout
        starts from the recorded pose of frame t + min(K, k) (``poses="kinematics"``).
      stride: evaluate every ``stride``-th frame t (>= 1).
      seed: picks the frames of the qualitative grids (>= 0; every method is deterministic).
      cs_zref: Z_ref [m] of crop-and-scale (> 0).
      ground: the homography's plane, "base" or "world" (:func:`jaxcomp.baselines.ground_plane`).
      inpaint: the hole filler of ``ours`` (:func:`jaxcomp.fillers.resolve_inpainter`): None
        for the default (the network shipped in the package, else push-pull), "none" for
        push-pull, or an inpaint checkpoint's path. ``ours-pushpull`` is always push-pull.
      gamma: blending temperature of ``ours*`` (> 0); None: the inpainter's (the gamma its
        training renders used), else a dynamics file's, else the pipeline's.
      radius, footprint: the renderer's sphere-radius rule and its s (> 0; None: the
        pipeline's), see PipelineConfig.
      depth_fill: a :class:`jaxcomp.fill.DepthFill`, None for the pipeline default.
      ms_ssim_scales: MS-SSIM scales (1..5); None picks 5, or the largest that the smallest
        sequence allows (the documented fallback of :func:`jaxcomp.metrics.ms_ssim`, with a
        warning).
      lpips_weights: LPIPS weights file (``jaxcomp convert lpips``), or None for null LPIPS.
      no_lpips: LPIPS is null on purpose (no warning); excludes ``lpips_weights``.
      grid_frames: frames per sequence kept for the qualitative grids (>= 0).
    """

    delays: tuple[int, ...] = setting((1, 5, 10), ge=1, sequence=True)
    methods: tuple[str, ...] = setting(("last", "cs", "homography", "ours"), choices=METHODS,
                                       sequence=True)
    depth: str = "sensor"
    poses: str = setting("gt", choices=POSES)
    mu: float = setting(1.0, gt=0.0)
    eta: float = setting(1.0, gt=0.0)
    dynamics: str | None = None
    attitude: str = setting("hold", choices=EVAL_ATTITUDES)
    attitude_tau: float | None = setting(None, gt=0.0)
    odom_lead: int = setting(0, ge=0)
    stride: int = setting(1, ge=1)
    seed: int = setting(0, ge=0)
    cs_zref: float = setting(baselines.CS_ZREF_DEFAULT, gt=0.0)
    ground: str = setting("base", choices=GROUNDS)
    inpaint: str | None = None
    gamma: float | None = setting(None, gt=0.0)
    radius: str = setting("pixel", choices=RADII)
    footprint: float | None = setting(None, gt=0.0)
    depth_fill: Any = None
    ms_ssim_scales: int | None = setting(None, kind="int", ge=1, le=MAX_MS_SSIM_SCALES)
    lpips_weights: str | None = None
    no_lpips: bool = False
    grid_frames: int = setting(1, ge=0)

    def __post_init__(self):
        check_fields(self, prefix="eval: ")
        object.__setattr__(self, "delays", tuple(sorted({int(k) for k in self.delays})))
        object.__setattr__(self, "methods", tuple(self.methods))
        twice = sorted({m for m in self.methods if self.methods.count(m) > 1})
        if twice:
            raise ConfigError(f"eval: methods lists {', '.join(twice)} more than once")
        if self.no_lpips and self.lpips_weights is not None:
            raise ConfigError("eval: no_lpips excludes lpips_weights")
        if self.lpips_weights is not None:
            object.__setattr__(self, "lpips_weights", os.fspath(self.lpips_weights))
        if self.inpaint is not None:
            object.__setattr__(self, "inpaint", os.fspath(self.inpaint))
        if self.dynamics is not None:
            object.__setattr__(self, "dynamics", os.fspath(self.dynamics))
            if (self.mu, self.eta) != (1.0, 1.0):
                raise ConfigError("eval: dynamics excludes mu and eta (the file gives them "
                                  "per sequence)")
        if self.poses != "kinematics":
            given = [f"{k}={v}" for k, v, d in (("attitude", self.attitude, "hold"),
                                                ("odom_lead", self.odom_lead, 0))
                     if v != d] + (["attitude_tau"] if self.attitude_tau is not None else [])
            if given:
                raise ConfigError(f"eval: {', '.join(given)} needs poses=kinematics (the "
                                  "recorded poses are not rolled out)")
        if self.attitude_tau is not None and self.attitude != "damped":
            raise ConfigError("eval: attitude_tau is the time constant of attitude=damped")

    @property
    def uses_network(self) -> bool:
        """Whether a depth network runs (``depth`` is a checkpoint and some ``ours*`` runs)."""
        return self.depth != "sensor" and any(m.startswith("ours") for m in self.methods)

    @property
    def uses_commands(self) -> bool:
        """Whether some method reads the commands: ``cs`` always, ``homography`` and ``ours*``
        with ``poses="kinematics"``."""
        return "cs" in self.methods or (self.poses == "kinematics" and any(
            m == "homography" or m.startswith("ours") for m in self.methods))

    def to_json(self) -> dict:
        """The settings as a JSON object (recorded in results.json)."""
        d = dataclasses.asdict(self)
        d["delays"] = list(self.delays)
        d["methods"] = list(self.methods)
        d["depth_fill"] = None if self.depth_fill is None else dataclasses.asdict(self.depth_fill)
        return d
