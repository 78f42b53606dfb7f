"""The one place that assembles the compensation graph: a :class:`GraphSpec` in, the
``(PipelineConfig, params, provenance)`` of :func:`jaxcomp.pipeline.compensate` out.

Every front end (``jaxcomp replay``, ``jaxcomp ros``, ``jaxcomp demo``, ``jaxcomp eval
offline``, ``jaxcomp bench``, the training tasks) embeds a :class:`GraphSpec` in its own config
and calls :func:`build`, so that they agree on one set of rules, written here once:

* **depth**: ``"sensor"`` (the frame's own depth, filled by the pipeline's policy), ``"net"``
  (Depth Anything V2 Small with random weights, for timing only) or a depth checkpoint
  (:func:`jaxcomp.models.depth.load_depth_model`); ``depth_short_side`` overrides the network's
  input short side (a multiple of 14).
* **hole filler** (``inpaint``): None or ``"none"`` is push-pull (the graph's classical
  filler, the default since issue 23: no learned filler measured yet does no harm on real
  images); ``"shipped"`` is the network shipped in the package
  (``jaxcomp/weights/inpaint_small``, trained on the synthetic rows); a path is that inpaint
  checkpoint (one of another kind is refused in one line).
* **gamma**, in order: an explicit ``gamma``; the inpainter's (the gamma its training renders
  used: the reference trained at 0.1 and ran at 1e-5, a mismatch this rule avoids); the
  ``dynamics`` file's group's; :data:`DEFAULT_GAMMA` (:func:`resolve_gamma`).
* **mu, eta**: the ``dynamics`` file's group for the stream (its name, stage or terrain, else
  the file's ``default`` group; the file excludes explicit ``mu``/``eta``), else ``mu``, ``eta``
  (:func:`resolve_gains`).

The params stay the plain dict of :func:`jaxcomp.pipeline.default_params` rather than a typed
pytree: it is the layout of every orbax checkpoint the training tasks have written, optax's
``multi_transform`` labels and the per-group ``(G,)`` leaves of the dynamics fit key on it, and
an optional ``"inpaint"`` entry keeps the tree of a graph without the network unchanged.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from jaxcomp._io import repo_relative
from jaxcomp.domains import GAIN, check_fields, setting
from jaxcomp.errors import CheckpointError, ConfigError

__all__ = ["GraphSpec", "Loaded", "Graph", "load", "build", "resolve_gamma", "resolve_gains",
           "DEFAULT_GAMMA", "DEPTH_NET_SHORT_SIDE", "ATTITUDES", "KINEMATICS", "SHIPPED_INPAINTER",
           "shipped_inpainter_path", "resolve_inpainter", "describe_filler",
           "check_filler_size", "with_filler", "inpaint_scale_for", "inpainter_path"]

DEFAULT_GAMMA = 1e-5  # the paper's value for depth comparison and the real-time node
DEPTH_NET_SHORT_SIDE = 518  # DAv2 resizes every input to this short side
# jaxcomp.pipeline.ATTITUDES (spelled out so that the spec imports without jax): the
# extrapolations, the "recorded" oracle of the offline evaluation (the recorded z, roll and
# pitch at each target) and "ground" (the base placed on the ground memory, issue 22).
ATTITUDES = ("hold", "rate", "damped", "recorded", "ground")
# jaxcomp.kinematics.KINEMATICS (spelled out likewise): Eq. (1) with the slip gains, or the
# reference node's hand-tuned rollout (a baseline; issue 24).
KINEMATICS = ("skid-steer", "decomp-node")
GROUND_FALLBACKS = ("hold", "damped")
RADII = ("pixel", "paper")
# PipelineConfig.cover (jaxcomp.render.COVER_RULES; not imported here: start-up time).
COVERS = ("neighbors", "none")
SHIPPED_INPAINTER = Path(__file__).resolve().parent / "weights" / "inpaint_small"


# ------------------------------------------------------------------------------- the spec
@dataclasses.dataclass(frozen=True)
class GraphSpec:
    """What graph to run: the settings every front end shares (its ``graph`` field).

    Attributes:
      depth: "sensor", "net" (random weights, timing only) or a depth checkpoint's path.
      depth_short_side: the depth network's input short side, a multiple of 14 (None: 518
        for "net", the checkpoint's own otherwise); not with "sensor".
      inpaint: the hole filler: None or "none" push-pull (the default since issue 23: no
        learned filler yet does no harm on real images, see docs/learning.md), "shipped" the
        network shipped in the package (trained on the synthetic rows), or an inpaint
        checkpoint's path.
      gamma: blending temperature (> 0); None: the inpainter's, the dynamics file's, else
        :data:`DEFAULT_GAMMA`.
      mu, eta: slip gains of the rollout (> 0; excluded by ``dynamics``).
      dynamics: a dynamics.json (or a ``jaxcomp train dynamics`` workdir holding one): mu,
        eta (and gamma) of the stream's group.
      attitude: how the rollout predicts (z, roll, pitch): "hold", "rate", "damped", the
        offline evaluation's "recorded" oracle (the plan carries the recorded attitude), or
        "ground" (the base placed on a ground memory of the received frames; needs the
        robot's wheelbase and track).
      attitude_tau: tau [s] of "damped" (> 0; None: the pipeline's).
      kinematics: the planar rollout: "skid-steer" (Eq. (1) with mu and eta, the default) or
        "decomp-node" (the reference node's hand-tuned Euler scheme, a baseline: v x 2.5,
        omega sign-flipped and ramped by a gain, :func:`jaxcomp.kinematics.
        rollout_decomp_node`). "decomp-node" reads no slip gains (mu, eta and a dynamics
        file's gains are those of ``cs`` alone) and holds z, roll and pitch as the node does:
        it needs ``attitude="hold"`` and excludes ``adapt`` (nothing to adapt).
      wheelbase, track: the robot's wheel geometry [m] for ``attitude="ground"`` (None: the
        stream's sequence.json ``robot`` block); given, they override it.
      ground_fallback: what "ground" blends towards on unseen ground, "hold" or "damped".
      ground_extent, ground_cell: the ground memory's side and cell [m] (None: the
        :class:`jaxcomp.ground.GroundConfig` defaults, 4 m at 4 cm).
      ground_tau: the memory's evidence decay time constant [s] (None: the default, 10 s).
      radius: the sphere-radius rule, "pixel" or "paper".
      footprint: the "pixel" rule's radius in source pixels (> 0; None: the pipeline's).
      cover: "neighbors" (spheres grow at each display pose to cover their neighbours, the
        default) or "none" (the source-view radius at every pose, the rule before issue 23);
        see ``PipelineConfig.cover``.
      depth_fill: a :class:`jaxcomp.fill.DepthFill`, None for the pipeline's default.
      adapt: adapt mu and eta online from the arriving frames (:mod:`jaxcomp.adapt`).
    """

    depth: str = setting("sensor", kind="str")
    depth_short_side: int | None = setting(None, kind="int", ge=14, le=4096)
    inpaint: str | None = setting(None, kind="str")
    gamma: float | None = setting(None, gt=0.0, le=100.0)
    mu: float = setting(1.0, **GAIN)
    eta: float = setting(1.0, **GAIN)
    dynamics: str | None = setting(None, kind="str")
    attitude: str = setting("hold", choices=ATTITUDES)
    attitude_tau: float | None = setting(None, gt=0.0, le=1e6)
    kinematics: str = setting("skid-steer", choices=KINEMATICS)
    wheelbase: float | None = setting(None, gt=0.0, le=20.0)
    track: float | None = setting(None, gt=0.0, le=20.0)
    ground_fallback: str = setting("hold", choices=GROUND_FALLBACKS)
    ground_extent: float | None = setting(None, gt=0.0, le=1000.0)
    ground_cell: float | None = setting(None, gt=0.0, le=10.0)
    ground_tau: float | None = setting(None, gt=0.0, le=1e6)
    radius: str = setting("pixel", choices=RADII)
    footprint: float | None = setting(None, gt=0.0, le=1e3)
    cover: str = setting("neighbors", choices=COVERS)
    depth_fill: Any = None
    adapt: bool = False

    def __post_init__(self) -> None:
        for name in ("dynamics", "inpaint", "depth"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, str):
                object.__setattr__(self, name, os.fspath(v))
        check_fields(self, prefix="graph: ")
        if self.dynamics is not None and (self.mu, self.eta) != (1.0, 1.0):
            raise ConfigError("graph: dynamics excludes mu and eta (the file gives them)")
        if self.depth_short_side is not None and self.depth == "sensor":
            raise ConfigError("graph: depth_short_side is the depth network's (give depth "
                              "net or a checkpoint)")
        if self.depth_short_side is not None and self.depth_short_side % 14:
            raise ConfigError(f"graph: depth_short_side must be a multiple of 14 (the patch "
                              f"size), got {self.depth_short_side}")
        if self.kinematics == "decomp-node" and self.attitude != "hold":
            raise ConfigError(f"graph: kinematics=decomp-node holds z, roll and pitch (the "
                              f"reference node's rollout); attitude={self.attitude} needs "
                              "kinematics=skid-steer")
        if self.kinematics == "decomp-node" and self.adapt:
            raise ConfigError("graph: adapt learns mu and eta, which kinematics=decomp-node "
                              "does not read")
        if self.attitude_tau is not None and self.attitude != "damped" and not (
                self.attitude == "ground" and self.ground_fallback == "damped"):
            raise ConfigError("graph: attitude_tau is the time constant of attitude=damped")
        ground_only = [k for k in ("ground_extent", "ground_cell", "ground_tau")
                       if getattr(self, k) is not None]
        if self.ground_fallback != "hold":
            ground_only.append("ground_fallback")
        if ground_only and self.attitude != "ground":
            raise ConfigError(f"graph: {', '.join(ground_only)} set the ground memory of "
                              "attitude=ground")
        if (self.wheelbase is None) != (self.track is None):
            raise ConfigError("graph: give the robot's wheelbase and track together")
        if self.attitude == "ground":
            self.ground_config()  # its domain errors, in one line, at once

    def replace(self, **changes) -> GraphSpec:
        return dataclasses.replace(self, **changes)

    def ground_config(self):
        """The :class:`jaxcomp.ground.GroundConfig` of ``attitude="ground"``'s memory, or None."""
        if self.attitude != "ground":
            return None
        from jaxcomp.ground import GroundConfig  # local: the spec imports without jax

        given = {"extent_m": self.ground_extent, "cell_m": self.ground_cell,
                 "tau_s": self.ground_tau}
        return GroundConfig(**{k: float(v) for k, v in given.items() if v is not None})

    def robot_for(self, meta=None):
        """The :class:`jaxcomp.ground.Robot` of a stream: ``wheelbase``/``track`` when given,
        else its sequence.json's ``robot`` block (``meta.robot``); None when neither has one.
        """
        from jaxcomp.ground import Robot  # local: the spec imports without jax

        if self.wheelbase is not None:
            return Robot(float(self.wheelbase), float(self.track))
        r = getattr(meta, "robot", None)
        return None if r is None else Robot(float(r.wheelbase_m), float(r.track_m))

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["depth_fill"] = None if self.depth_fill is None else dataclasses.asdict(self.depth_fill)
        return d


# ------------------------------------------------------------------------- the hole filler
def shipped_inpainter_path() -> Path | None:
    """The shipped inpainter's directory, or None when the package has none."""
    return SHIPPED_INPAINTER if (SHIPPED_INPAINTER / "config.json").is_file() else None


def inpainter_path(spec: str | os.PathLike | None, what: str = "--inpaint") -> Path | None:
    """The checkpoint directory an ``inpaint`` setting names (not checked to exist).

    Args:
      spec: None or "none" (push-pull: no checkpoint), "shipped" (the package's network) or a
        checkpoint path.
      what: the option named in the error.

    Returns:
      The directory, or None for push-pull.

    Raises:
      CheckpointError: "shipped" where the installation ships no inpainter (one line).
    """
    if spec is None or str(spec).lower() == "none":
        return None
    if str(spec).lower() != "shipped":
        return Path(spec)
    path = shipped_inpainter_path()
    if path is None:
        raise CheckpointError(f"{what} shipped: this installation ships no inpainter "
                              "(jaxcomp/weights/inpaint_small is missing)")
    return path


def resolve_inpainter(spec: str | os.PathLike | None):
    """Loads the filler an ``inpaint`` setting names.

    Args:
      spec: None or "none" (push-pull, the default), "shipped" (the package's network) or a
        checkpoint path.

    Returns:
      A :class:`jaxcomp.models.inpaint.Inpainter`, or None for push-pull.

    Raises:
      CheckpointError: a missing path, or a checkpoint that is not an inpaint model (one line).
    """
    # local: start-up time (the CLI's parsers import GraphSpec)
    from jaxcomp.models.inpaint import load_inpainter

    path = inpainter_path(spec)
    if path is None:
        return None
    if not path.exists():
        raise CheckpointError(f"--inpaint {spec}: no such checkpoint directory")
    return load_inpainter(path)


def _filler_source(spec, inpainter) -> str:
    if inpainter is None:
        return "push-pull"
    return "shipped" if str(spec).lower() == "shipped" else str(spec)


def _variant_name(model) -> str:
    """The named config ("small", "resnet18", "tiny") a model config is, else "custom"."""
    # local: start-up time (the CLI's parsers import GraphSpec)
    from jaxcomp.models.inpaint import VARIANTS, variant_config

    for name in VARIANTS:
        if dataclasses.replace(variant_config(name), depth_input=model.depth_input,
                               dtype=model.dtype) == model:
            return name
    return "custom"


def describe_filler(spec: str | os.PathLike | None, inpainter) -> dict[str, Any]:
    """A JSON-able record of the filler: source, model config name, gamma and size."""
    if inpainter is None:
        return {"filler": "push-pull", "source": "push-pull"}
    return {"filler": "net", "source": _filler_source(spec, inpainter),
            "model": _variant_name(inpainter.model),
            "gamma": inpainter.gamma, "refine_band": inpainter.refine_band,
            "image_size": list(inpainter.image_size) if inpainter.image_size else None,
            "step": inpainter.step}


def check_filler_size(inpainter, size: tuple[int, int],
                      warn: Callable[[str], None] | None = None) -> None:
    """Warns (one line) when ``size`` (width, height) is over 2x from the network's training
    size. The network is fully convolutional (inputs are reflect-padded to a multiple of 32),
    so any size runs; but the holes' scale in pixels, which it learned, grows with the image.
    """
    if inpainter is None or inpainter.image_size is None:
        return
    tw, th = inpainter.image_size
    s = inpaint_scale_for(inpainter.image_size, *size)  # the size it runs at (with_filler)
    w, h = -(-size[0] // s), -(-size[1] // s)
    ratio = max(w / tw, tw / w, h / th, th / h)
    if ratio > 2.0:
        (warn or (lambda m: print(m, file=sys.stderr)))(
            f"warning: the inpainter was trained at {tw}x{th}; running it at {w}x{h} "
            f"({ratio:.1f}x) may fill holes worse (train one at this size: jaxcomp train "
            "inpaint --size)")


def inpaint_scale_for(trained: tuple[int, int] | None, width: int, height: int) -> int:
    """The factor a learned filler runs below the image size at (``PipelineConfig.
    inpaint_scale``): the largest integer s with both sides / s at least the size it was
    trained at, so that it sees holes at the scale it learned (its receptive field is in
    pixels) and costs 1/s^2 (issue 23's 720p target). 1 when the size is unknown or smaller.

    Args:
      trained: (width, height) the network was trained at, or None.
      width, height: the image size.

    Returns:
      s in 1..16.
    """
    if trained is None:
        return 1
    tw, th = trained
    return int(max(1, min(16, width // tw, height // th)))


def with_filler(config, params: dict, inpainter) -> tuple[Any, dict]:
    """The pipeline config and params that fill holes with ``inpainter`` (None: push-pull).

    A network runs at :func:`inpaint_scale_for` its trained size and the config's.

    Args:
      config: a :class:`jaxcomp.pipeline.PipelineConfig` (its ``hole_fill`` is replaced;
        "none", the unfilled render, is kept as it is).
      params: pipeline params; the network's variables go in ``params["inpaint"]``.
      inpainter: :func:`resolve_inpainter`'s result.

    Returns:
      (config, params), new objects; ``params`` is a shallow copy.
    """
    params = dict(params)
    if config.hole_fill == "none":
        return config, params
    if inpainter is None:
        params.pop("inpaint", None)
        return dataclasses.replace(config, hole_fill="push_pull", inpaint_model=None,
                                   refine_band=0, inpaint_scale=1), params
    params["inpaint"] = inpainter.variables
    scale = inpaint_scale_for(inpainter.image_size, config.width, config.height)
    return dataclasses.replace(config, hole_fill="net", inpaint_model=inpainter.model,
                               refine_band=inpainter.refine_band, inpaint_scale=scale), params


# --------------------------------------------------------------------- the precedence rules
def resolve_gamma(explicit: float | None = None, inpainter=None,
                  group_gamma: float | None = None) -> tuple[float, str]:
    """The gamma the graph renders at, and where it came from.

    Args:
      explicit: a gamma given by the user (wins).
      inpainter: the filler (its training renders' gamma comes next), or None.
      group_gamma: the dynamics file's group's gamma, or None.

    Returns:
      (gamma, source): source is "given", "inpainter", "dynamics" or "default".
    """
    if explicit is not None:
        return float(explicit), "given"
    if inpainter is not None and getattr(inpainter, "gamma", None) is not None:
        return float(inpainter.gamma), "inpainter"
    if group_gamma is not None:
        return float(group_gamma), "dynamics"
    return DEFAULT_GAMMA, "default"


def resolve_gains(spec: GraphSpec, dynamics=None, meta=None, inpainter=None) -> dict[str, Any]:
    """The values the graph runs with (mu, eta, gamma) and where each came from.

    Args:
      spec: the settings.
      dynamics: the loaded ``spec.dynamics`` file (:class:`jaxcomp.data.gains.Dynamics`), or None.
      meta: the stream's SequenceMeta (name, stage, terrain: its group in the file), or None.
      inpainter: the resolved filler, or None.

    Returns:
      {"mu", "eta", "gamma", "gamma_from", "group"} and, with a file, "file".
    """
    mu, eta, group, group_gamma = float(spec.mu), float(spec.eta), None, None
    if dynamics is not None:
        group, g = dynamics.for_sequence(meta)
        mu, eta, group_gamma = float(g.mu), float(g.eta), g.gamma
    gamma, gamma_from = resolve_gamma(spec.gamma, inpainter, group_gamma)
    used = {"group": group, "mu": mu, "eta": eta, "gamma": gamma, "gamma_from": gamma_from}
    if dynamics is not None:
        used["file"] = dynamics.path
    return used


# ------------------------------------------------------------------------ loading the files
@dataclasses.dataclass(frozen=True)
class Loaded:
    """The files a :class:`GraphSpec` names, loaded (and so checked) once.

    Attributes:
      spec: the settings.
      dynamics: the loaded dynamics file, or None.
      inpainter: the filler (:func:`resolve_inpainter`), None for push-pull.
      depth_params, depth_config: the depth network's weights and DepthConfig (None, None
        for sensor depth).
      depth_info: JSON-able: where the depth comes from.
    """

    spec: GraphSpec
    dynamics: Any = None
    inpainter: Any = None
    depth_params: Any = None
    depth_config: Any = None
    depth_info: dict = dataclasses.field(default_factory=lambda: {"source": "sensor"})

    @property
    def use_sensor_depth(self) -> bool:
        return self.depth_config is None


def _load_depth(spec: GraphSpec):
    """(params or None, DepthConfig or None, a description) of ``spec.depth``."""
    if spec.depth == "sensor":
        return None, None, {"source": "sensor"}
    # local: start-up time (the CLI's parsers import GraphSpec)
    from jaxcomp.models.depth import init_depth_params, variant_config
    from jaxcomp.models.vit import describe_attention

    if spec.depth == "net":
        side = spec.depth_short_side or DEPTH_NET_SHORT_SIDE
        cfg = variant_config("vits", input_size=int(side))
        return init_depth_params(cfg, 0), cfg, {
            "source": "net", "model": "Depth Anything V2 Small, random weights (timing only)",
            "input_short_side": int(side), "attention": describe_attention(cfg)}
    # local: start-up time (the CLI's parsers import GraphSpec)
    from jaxcomp.models.depth import load_depth_model

    if not Path(spec.depth).exists():
        raise CheckpointError(f"{spec.depth}: --depth checkpoint not found (or give 'sensor' "
                              "or 'net')")
    params, cfg = load_depth_model(spec.depth)
    if spec.depth_short_side is not None:
        cfg = cfg.replace(input_size=int(spec.depth_short_side))
    return params, cfg, {"source": repo_relative(spec.depth),
                         "input_short_side": int(cfg.input_size),
                         "attention": describe_attention(cfg)}


def load(spec: GraphSpec, *, depth: bool = True, filler: bool = True,
         depth_model: tuple[Any, Any] | None = None, dynamics=None) -> Loaded:
    """Loads what ``spec`` names: the dynamics file, the filler, the depth network.

    Args:
      spec: the settings.
      depth: load the depth network (False: only check that a checkpoint exists, for a
        front end that checks its inputs before long work and builds later).
      filler: resolve the hole filler (False: push-pull, for a graph that never fills).
      depth_model: (params, DepthConfig) already loaded (e.g. by the evaluation's caller),
        used instead of ``spec.depth``.
      dynamics: ``spec.dynamics`` already loaded (:func:`jaxcomp.data.gains.load_dynamics`).

    Raises:
      JaxcompError (one line): a dynamics file, inpaint or depth checkpoint that cannot be
        used.
    """
    dyn = dynamics
    if dyn is None and spec.dynamics is not None:
        # local: start-up time (the CLI's parsers import GraphSpec)
        from jaxcomp.data.gains import load_dynamics

        dyn = load_dynamics(spec.dynamics)
    inpainter = resolve_inpainter(spec.inpaint) if filler else None
    if depth_model is not None:
        dp, dc = depth_model
        info = {"source": "given", "input_short_side": int(dc.input_size)}
    elif depth:
        dp, dc, info = _load_depth(spec)
    else:
        if spec.depth not in ("sensor", "net") and not Path(spec.depth).exists():
            raise CheckpointError(f"{spec.depth}: --depth checkpoint not found (or give "
                                  "'sensor' or 'net')")
        dp = dc = None
        info = {"source": spec.depth if spec.depth in ("sensor", "net") else "checkpoint"}
    return Loaded(spec, dyn, inpainter, dp, dc, info)


# ------------------------------------------------------------------------------ the graph
class Graph(NamedTuple):
    """An assembled graph.

    Attributes:
      config: the :class:`jaxcomp.pipeline.PipelineConfig` (static settings, with the filler).
      params: the learnables (:func:`jaxcomp.pipeline.default_params` layout).
      provenance: JSON-able: size, depth, hole filler, gamma, mu, eta and where each came from.
      gains: (mu, eta) the rollout starts with (where the online adapter starts from).
      use_sensor_depth: lift frames with their sensor depth (else the network).
      spec: the settings it was built from.
      robot: the :class:`jaxcomp.ground.Robot` the base is placed with
        (``attitude="ground"``), else None.
    """

    config: Any
    params: dict
    provenance: dict
    gains: tuple[float, float]
    use_sensor_depth: bool
    spec: GraphSpec
    robot: Any = None

    def with_hole_fill(self, hole_fill: str, **changes):
        """The same PipelineConfig with another hole filler ("push_pull" or "none")."""
        return dataclasses.replace(self.config, hole_fill=hole_fill, inpaint_model=None,
                                   refine_band=0, inpaint_scale=1, **changes)


def build(spec: GraphSpec | Loaded, height: int, width: int, meta=None,
          warn: Callable[[str], None] | None = None, **pipeline_settings) -> Graph:
    """Assembles the graph for a stream: the one function from settings to (config, params).

    Args:
      spec: the settings, or :func:`load`'s result (files loaded once for several streams).
      height, width: the image size [px].
      meta: the stream's SequenceMeta (its dynamics group), or None.
      warn: one-line notes (a filler far from its training size; default: stderr).
      **pipeline_settings: further static :class:`~jaxcomp.pipeline.PipelineConfig` fields of
        the front end (e.g. ``lowering``, ``hole_fill="none"`` for an unfilled render).

    Returns:
      The :class:`Graph`.

    Raises:
      JaxcompError (one line): a file the settings name that cannot be used.
    """
    # local: start-up time (the CLI's parsers import GraphSpec)
    from jaxcomp import pipeline

    loaded = spec if isinstance(spec, Loaded) else load(spec)
    spec = loaded.spec
    used = resolve_gains(spec, loaded.dynamics, meta, loaded.inpainter)
    settings: dict[str, Any] = {"radius_rule": spec.radius, "depth_model": loaded.depth_config,
                                "attitude": spec.attitude, "kinematics": spec.kinematics}
    robot = None
    if spec.attitude == "ground":
        robot = spec.robot_for(meta)
        if robot is None:
            where = getattr(meta, "name", None) or "the stream"
            raise ConfigError(f"--attitude ground needs the robot's wheel geometry: {where} "
                              "has no sequence.json robot block; give --wheelbase M --track M")
        settings["ground"] = spec.ground_config()
        settings["ground_fallback"] = spec.ground_fallback
    if spec.attitude_tau is not None:
        settings["attitude_tau"] = float(spec.attitude_tau)
    if spec.footprint is not None:
        settings["footprint_px"] = float(spec.footprint)
    settings["cover"] = spec.cover
    if spec.depth_fill is not None:
        settings["depth_fill"] = spec.depth_fill
    settings.update(pipeline_settings)
    config = pipeline.PipelineConfig(height=int(height), width=int(width), **settings)
    params = pipeline.default_params(used["gamma"], loaded.depth_params, used["mu"],
                                     used["eta"])
    config, params = with_filler(config, params, loaded.inpainter)
    if config.hole_fill == "net":
        check_filler_size(loaded.inpainter, (int(width), int(height)), warn)
    provenance = {"size": [int(width), int(height)], "depth": loaded.depth_info,
                  "hole_fill": describe_filler(spec.inpaint, loaded.inpainter)
                  if config.hole_fill != "none" else {"filler": "none", "source": "none"},
                  "gamma": used["gamma"], "gamma_from": used["gamma_from"],
                  "mu": used["mu"], "eta": used["eta"], "attitude": spec.attitude,
                  "kinematics": spec.kinematics,
                  "adapt": bool(spec.adapt)}
    if robot is not None:
        provenance["robot"] = {"wheelbase_m": robot.wheelbase, "track_m": robot.track,
                               "from": "options" if spec.wheelbase is not None
                               else "sequence.json"}
        provenance["ground"] = dataclasses.asdict(settings["ground"]) | {
            "fallback": spec.ground_fallback}
    if loaded.dynamics is not None:
        provenance["dynamics"] = {"file": used["file"], "group": used["group"],
                                  "mu": used["mu"], "eta": used["eta"],
                                  "gamma": used["gamma"], "gamma_from": used["gamma_from"]}
    return Graph(config, params, provenance, (used["mu"], used["eta"]),
                 loaded.use_sensor_depth, spec, robot)
