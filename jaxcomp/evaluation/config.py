"""Settings of the offline evaluation: the methods, the score constants, :class:`EvalConfig`."""

from __future__ import annotations

import dataclasses
import os

from jaxcomp import baselines
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError
from jaxcomp.graph import GraphSpec

METHODS = ("last", "cs", "homography", "ours", "ours-pushpull", "ours-telea", "ours-holes")
# PSNR of identical images is +inf; per-frame values are capped at 100 dB so that one static
# frame cannot make a sequence mean infinite (or the JSON invalid).
PSNR_CAP = 100.0
HOLE_COLOR = (0.0, 1.0, 0.0)  # the paper's hole colour, for ours-holes
TELEA_RADIUS = 3
POSES = ("gt", "kinematics")
# The graph's fields that results.json's config records (flat, beside the evaluation's own).
GRAPH_FIELDS = ("depth", "mu", "eta", "dynamics", "attitude", "attitude_tau", "kinematics",
                "inpaint", "gamma", "radius", "footprint", "depth_fill")
GROUNDS = ("base", "world")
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
      graph: the graph of ``ours*`` (:class:`jaxcomp.graph.GraphSpec`): depth ("sensor", the
        recorded depth, or a depth checkpoint), the hole filler of ``ours`` (``ours-pushpull``
        is always push-pull), gamma, the slip gains (also those of ``cs`` and of the
        kinematic ``homography``) or a dynamics file (each sequence takes its group's), the
        attitude model of ``poses="kinematics"`` (or its "recorded" oracle: the rollout's x, y
        and heading with the recorded z, roll and pitch of frame t + k, which splits the gap
        to ``poses="gt"`` into its attitude part and the rest), the planar rollout of
        ``poses="kinematics"`` ("skid-steer", or the reference node's "decomp-node"
        baseline, whose rollout reads no slip gains), the sphere-radius rule and
        the depth fill. ``adapt`` is the live runtime's, not the evaluation's.
      odom_lead: K >= 0, odometry K frames fresher than the image: for delay k the rollout
        starts from the recorded pose of frame t + min(K, k) (``poses="kinematics"``).
      stride: evaluate every ``stride``-th frame t (>= 1).
      start: the first frame t evaluated (>= 0); earlier frames are still received (the
        ground memory of ``attitude="ground"`` fuses them), only not scored.
      seed: picks the frames of the qualitative grids (>= 0; every method is deterministic).
      cs_zref: Z_ref [m] of crop-and-scale (> 0).
      ground: the homography's plane, "base" or "world" (:func:`jaxcomp.baselines.ground_plane`).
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
    poses: str = setting("gt", choices=POSES)
    odom_lead: int = setting(0, ge=0)
    stride: int = setting(1, ge=1)
    start: int = setting(0, ge=0, le=10**7)
    seed: int = setting(0, ge=0)
    cs_zref: float = setting(baselines.CS_ZREF_DEFAULT, gt=0.0)
    ground: str = setting("base", choices=GROUNDS)
    ms_ssim_scales: int | None = setting(None, kind="int", ge=1, le=MAX_MS_SSIM_SCALES)
    lpips_weights: str | None = None
    no_lpips: bool = False
    grid_frames: int = setting(1, ge=0)
    graph: GraphSpec = GraphSpec()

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
        g = self.graph
        if not isinstance(g, GraphSpec):
            raise ConfigError(f"eval: graph must be a jaxcomp.graph.GraphSpec, got "
                              f"{type(g).__name__}")
        if g.adapt:
            raise ConfigError("eval: adapt is the live runtime's (jaxcomp replay, demo, ros)")
        if g.depth == "net":
            raise ConfigError("eval: depth 'net' has random weights (timing only); give sensor "
                              "or a depth checkpoint")
        if self.poses != "kinematics":
            given = [f"{k}={v}" for k, v, d in (("attitude", g.attitude, "hold"),
                                                ("kinematics", g.kinematics, "skid-steer"),
                                                ("odom_lead", self.odom_lead, 0))
                     if v != d] + (["attitude_tau"] if g.attitude_tau is not None else [])
            if given:
                raise ConfigError(f"eval: {', '.join(given)} needs poses=kinematics (the "
                                  "recorded poses are not rolled out)")

    @classmethod
    def of(cls, **settings) -> EvalConfig:
        """An EvalConfig from the keyword arguments of EvalConfig and of GraphSpec together,
        each to its own (``EvalConfig.of(delays=(1, 5), poses="kinematics", mu=0.9)``); a
        ``graph`` given too takes the GraphSpec keywords over it."""
        fields = set(GraphSpec.__dataclass_fields__)
        g = {k: settings.pop(k) for k in list(settings) if k in fields and k != "graph"}
        base = settings.pop("graph", GraphSpec())
        return cls(**settings, graph=dataclasses.replace(base, **g))

    @property
    def uses_network(self) -> bool:
        """Whether a depth network runs (``depth`` is a checkpoint and some ``ours*`` runs)."""
        return self.graph.depth != "sensor" and any(m.startswith("ours") for m in self.methods)

    @property
    def uses_commands(self) -> bool:
        """Whether some method reads the commands: ``cs`` always, ``homography`` and ``ours*``
        with ``poses="kinematics"``."""
        return "cs" in self.methods or (self.poses == "kinematics" and any(
            m == "homography" or m.startswith("ours") for m in self.methods))

    def to_json(self) -> dict:
        """The settings as a JSON object (recorded in results.json): the graph's fields of the
        evaluation beside its own, flat, as results.json has always had them."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "graph"}
        d["delays"] = list(self.delays)
        d["methods"] = list(self.methods)
        g = self.graph.to_json()
        d.update({k: g[k] for k in GRAPH_FIELDS})
        return d
