"""Learning the slip gains (mu, eta) and gamma through the graph: losses and ``dynamics.json``.

The future-frame loss (:func:`future_frame_loss`) predicts I_{t+k} from frame t with
:func:`jaxcomp.pipeline.compensate`, its camera poses rolled out from the recorded commands with
Eq. (1) of :mod:`jaxcomp.kinematics`, and compares it with the recorded I_{t+k} on the pixels
the render covers. Gradients reach mu and eta only through the camera pose, the rasterizer and
the rollout, and gamma directly; the loss is the same for the offline fit
(:mod:`jaxcomp.tasks.dynamics`, ``jaxcomp train dynamics``) and the online adapter
(:mod:`jaxcomp.adapt`).

Per-group parameters: ``params["dynamics"]["log_mu"]`` (and ``log_eta``, and ``log_gamma``
with ``--per-group gamma``) may be arrays of shape (G,), one entry per group (terrain, stage or
sequence); each sample carries its group index and :func:`select_group` picks its scalars.

``dynamics.json`` (format ``jaxcomp-dynamics/1``) holds the fitted values::

    {"format": "jaxcomp-dynamics/1",
     "groups": {"<group>": {"mu": float > 0, "eta": float > 0, "gamma": float > 0 | null,
                            "loss": float | null, "steps": int, "sequences": [str, ...]},
                ...,
                "default": {...}},          # always present: fitted on all sequences pooled
     "config": {"group_by": "sequence" | "stage" | "terrain", ...}}

A sequence uses the group its ``group_by`` key names (its name, stage or ``terrain`` field of
sequence.json), else ``default`` (:meth:`Dynamics.for_sequence`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import camera, pipeline
from jaxcomp.errors import ConfigError

Array = jnp.ndarray

FORMAT = "jaxcomp-dynamics/1"
DEFAULT_GROUP = "default"
GROUP_BY = ("sequence", "stage", "terrain")
CHARBONNIER_EPS = 1e-3  # robust L1: sqrt(d^2 + eps^2); eps below the 8-bit step (1/255)


# ------------------------------------------------------------------------------- dynamics.json
@dataclasses.dataclass(frozen=True)
class GroupDynamics:
    """The fitted values of one group.

    Attributes:
      mu, eta: slip gains of Eq. (1) (> 0).
      gamma: blending temperature (> 0) if the fit learned or used one, else None.
      loss: the final training loss of the group (None if unknown).
      steps: optimizer steps of the fit.
      sequences: names of the sequences the group was fitted on.
    """

    mu: float
    eta: float
    gamma: float | None = None
    loss: float | None = None
    steps: int = 0
    sequences: tuple[str, ...] = ()

    def to_json(self) -> dict:
        return {"mu": float(self.mu), "eta": float(self.eta),
                "gamma": None if self.gamma is None else float(self.gamma),
                "loss": None if self.loss is None or not math.isfinite(self.loss)
                else float(self.loss),
                "steps": int(self.steps), "sequences": list(self.sequences)}


@dataclasses.dataclass(frozen=True)
class Dynamics:
    """A loaded ``dynamics.json``.

    Attributes:
      groups: group name -> :class:`GroupDynamics` (always holds ``default``).
      group_by: "sequence", "stage" or "terrain": what names a sequence's group.
      config: the fit's settings as written.
      path: the file it was read from (None if built in memory).
    """

    groups: dict[str, GroupDynamics]
    group_by: str
    config: dict = dataclasses.field(default_factory=dict)
    path: str | None = None

    def for_sequence(self, meta) -> tuple[str, GroupDynamics]:
        """The group a sequence uses: the one its ``group_by`` key names, else ``default``.

        Args:
          meta: a :class:`jaxcomp.data.SequenceMeta` (name, stage, terrain).

        Returns:
          (group name, its values).
        """
        key = group_key(meta, self.group_by)
        if key is not None and key in self.groups:
            return key, self.groups[key]
        return DEFAULT_GROUP, self.groups[DEFAULT_GROUP]

    def check_matches(self, metas) -> None:
        """Refuses a file none of whose groups (``default`` aside) names any of the sequences,
        when it has such groups: the sequences were meant for another file.

        Raises:
          ConfigError: one line naming the file, its groups and the sequences' keys.
        """
        named = sorted(set(self.groups) - {DEFAULT_GROUP})
        if not named:
            return
        keys = sorted({str(group_key(m, self.group_by)) for m in metas})
        if not set(named) & set(keys):
            raise ConfigError(
                f"{self.path or 'dynamics'}: no group matches the sequences (groups by "
                f"{self.group_by}: {', '.join(named)}; the sequences' {self.group_by}: "
                f"{', '.join(keys)}); give the file fitted for these sequences")

    def to_json(self) -> dict:
        return {"format": FORMAT,
                "groups": {k: g.to_json() for k, g in self.groups.items()},
                "config": {**self.config, "group_by": self.group_by}}


def group_key(meta, group_by: str) -> str | None:
    """The group name a sequence belongs to under ``group_by`` (None: it names none, e.g. no
    ``terrain`` field)."""
    if group_by == "sequence":
        return meta.name
    if group_by == "stage":
        return meta.stage
    if group_by == "terrain":
        return getattr(meta, "terrain", None)
    raise ConfigError(f"unknown group_by {group_by!r}; one of {', '.join(GROUP_BY)}")


def _positive(path, where: str, name: str, v, optional: bool = False) -> float | None:
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
        raise ConfigError(f"{path}: {where}.{name} must be a finite number > 0, got {v!r}")
    return float(v)


def load_dynamics(path: str | os.PathLike) -> Dynamics:
    """Reads and validates a ``dynamics.json`` (a file, or a training workdir holding one).

    Raises:
      ConfigError: unreadable, not JSON, another format, a group without positive mu and eta
        (or with a non-positive gamma), no ``default`` group, an unknown ``group_by``; one
        line naming the file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "dynamics.json"
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: dynamics file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read ({e})") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        got = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise ConfigError(f"{path}: not a {FORMAT} file (format {got!r})")
    groups_obj = obj.get("groups")
    if not isinstance(groups_obj, dict) or DEFAULT_GROUP not in groups_obj:
        raise ConfigError(f"{path}: needs a \"groups\" object with a {DEFAULT_GROUP!r} group")
    config = obj.get("config") or {}
    group_by = config.get("group_by", "sequence") if isinstance(config, dict) else None
    if group_by not in GROUP_BY:
        raise ConfigError(f"{path}: config.group_by must be one of {', '.join(GROUP_BY)}, "
                          f"got {group_by!r}")
    groups = {}
    for name, g in groups_obj.items():
        where = f"groups.{name}"
        if not isinstance(g, dict):
            raise ConfigError(f"{path}: {where} must be an object")
        loss = g.get("loss")
        steps = g.get("steps", 0)
        seqs = g.get("sequences", [])
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
            raise ConfigError(f"{path}: {where}.steps must be an integer >= 0, got {steps!r}")
        if not isinstance(seqs, list) or not all(isinstance(s, str) for s in seqs):
            raise ConfigError(f"{path}: {where}.sequences must be a list of names")
        if loss is not None and (isinstance(loss, bool) or not isinstance(loss, int | float)):
            raise ConfigError(f"{path}: {where}.loss must be a number or null, got {loss!r}")
        groups[name] = GroupDynamics(
            mu=_positive(path, where, "mu", g.get("mu")),
            eta=_positive(path, where, "eta", g.get("eta")),
            gamma=_positive(path, where, "gamma", g.get("gamma"), optional=True),
            loss=None if loss is None else float(loss), steps=steps, sequences=tuple(seqs))
    return Dynamics(groups, group_by, dict(config), str(path))


def write_dynamics(path: str | os.PathLike, dynamics: Dynamics) -> Path:
    """Writes ``dynamics.json`` atomically (a killed run leaves the old file or none)."""
    from jaxcomp._io import write_json

    if DEFAULT_GROUP not in dynamics.groups:
        raise ConfigError(f"dynamics: no {DEFAULT_GROUP!r} group")
    return write_json(path, dynamics.to_json())


def params_for(dynamics: Dynamics | None, meta, gamma: float | None = None, depth_params=None,
               mu: float = 1.0, eta: float = 1.0,
               gamma_from: str | None = None) -> tuple[dict, dict]:
    """Pipeline params for a sequence, with its group's mu, eta (and gamma) from ``dynamics``.

    Args:
      dynamics: a loaded file, or None (then ``mu``, ``eta``).
      meta: the sequence's meta.
      gamma: gamma given explicitly (e.g. an inpainter checkpoint's, which wins over the
        file's); None: the file's gamma if it has one, else the pipeline default.
      depth_params: the depth network's weights, or None.
      mu, eta: used without ``dynamics``.
      gamma_from: where a given ``gamma`` came from, for ``used`` (default "given"; e.g.
        "inpainter").

    Returns:
      (params, used): ``used`` says which values were taken and from where
      ({"group", "mu", "eta", "gamma", "gamma_from"}).
    """
    group = None
    gamma_from = (gamma_from or "given") if gamma is not None else "default"
    if dynamics is not None:
        group, g = dynamics.for_sequence(meta)
        mu, eta = g.mu, g.eta
        if gamma is None and g.gamma is not None:
            gamma, gamma_from = g.gamma, "dynamics"
    gamma = pipeline.DEFAULT_GAMMA if gamma is None else gamma
    used = {"group": group, "mu": float(mu), "eta": float(eta), "gamma": float(gamma),
            "gamma_from": gamma_from}
    return pipeline.default_params(gamma, depth_params, mu, eta), used


# --------------------------------------------------------------------------------- the losses
class FrameSample(NamedTuple):
    """One training sample: a source frame, its future frames and how to roll out to them.

    Attributes:
      rgb: (H, W, 3) uint8 source frame I_t.
      depth: (H, W) float32 sensor depth [m] (0 = unknown); zeros when the network is used.
      K: (3, 3) float32 intrinsics.
      pose: (4, 4) float32 T_world_camera of frame t.
      plan: a :class:`jaxcomp.pipeline.KinematicPlan` to the F target times.
      targets: (F, H, W, 3) uint8 recorded I_{t+k}.
      target_poses: (F, 4, 4) float32 recorded T_world_camera of frames t + k (for the pose
        term and the ``--fit poses`` reference only; the photometric loss never reads them).
      group: () int32 group index into the (G,) per-group parameters.
    """

    rgb: Array
    depth: Array
    K: Array
    pose: Array
    plan: Any
    targets: Array
    target_poses: Array
    group: Array


def select_group(params: dict, group: Array) -> dict:
    """The pipeline params of one group: (G,) leaves of ``dynamics`` (and a (G,) ``log_gamma``)
    indexed at ``group``; scalar leaves are shared."""
    def pick(x):
        x = jnp.asarray(x)
        return x[group] if x.ndim == 1 else x

    return {**params, "log_gamma": pick(params["log_gamma"]),
            "dynamics": jax.tree.map(pick, params["dynamics"])}


def _pool(x: Array, s: int) -> Array:
    """Sum-pools the two axes before the last of (..., H, W, C) by s (truncating the edge)."""
    if s == 1:
        return x
    window = (1,) * (x.ndim - 3) + (s, s, 1)
    return jax.lax.reduce_window(x, 0.0, jax.lax.add, window, window, "VALID")


def photometric_loss(pred: Array, target: Array, covered: Array, level_weights: Array,
                     eps: float = CHARBONNIER_EPS) -> tuple[Array, Array]:
    """Charbonnier L1 on the covered pixels, over a coarse-to-fine pyramid.

    Level l compares the mask-weighted 2^l x 2^l block means of the prediction and the target
    (the target averaged over the same covered pixels, so that a block half in a hole compares
    like with like). Coarse levels see shifts of several pixels, where the soft z-buffer's
    gradient at level 0 is local to edges: that is what lets a fit start far from the truth.

    Args:
      pred: (..., H, W, 3) predicted frames in [0, 1].
      target: (..., H, W, 3) recorded frames in [0, 1].
      covered: (..., H, W) bool, pixels some sphere covered.
      level_weights: (L,) weight of each level (2^l pooling), summing to 1.

    Returns:
      (loss, coverage): () the weighted loss and () the covered fraction at level 0.
    """
    m = covered.astype(pred.dtype)[..., None]
    total = jnp.zeros((), pred.dtype)
    for lev in range(level_weights.shape[0]):
        s = 2 ** lev
        w = _pool(m, s)
        p = _pool(pred * m, s) / jnp.maximum(w, 1e-6)
        t = _pool(target * m, s) / jnp.maximum(w, 1e-6)
        keep = (w > 0.5 * s * s).astype(pred.dtype)  # blocks mostly covered
        err = jnp.sqrt((p - t) ** 2 + eps**2) - eps
        lv = jnp.sum(err * keep) / jnp.maximum(3.0 * jnp.sum(keep), 1.0)
        total = total + level_weights[lev] * lv
    return total, jnp.mean(m)


def pose_loss(poses: Array, target_poses: Array, T_base_camera: Array,
              heading_scale: float = 1.0) -> Array:
    """Mean squared planar pose error of the base: dx^2 + dy^2 + (L dtheta)^2, L = 1 m.

    Args:
      poses: (F, 4, 4) predicted camera poses; target_poses: (F, 4, 4) recorded ones.
      T_base_camera: (4, 4).

    Returns:
      () the loss [m^2].
    """
    inv_bc = camera.inverse(T_base_camera)
    a = camera.planar_from_pose(poses @ inv_bc)
    b = camera.planar_from_pose(target_poses @ inv_bc)
    dth = jnp.angle(jnp.exp(1j * (a[..., 2] - b[..., 2])))  # wrapped to (-pi, pi]
    return jnp.mean((a[..., 0] - b[..., 0]) ** 2 + (a[..., 1] - b[..., 1]) ** 2
                    + (heading_scale * dth) ** 2)


def rollout_with_target_attitude(params: dict, config: pipeline.PipelineConfig,
                                 plan, target_poses: Array, dtype) -> Array:
    """(F, 4, 4) camera poses: x, y, theta rolled out with the slip gains, z, roll, pitch of
    the recorded target frames.

    The terrain's roll, pitch and bob between frames are what no planar model predicts, and
    what biases a photometric fit of mu and eta when they are held; a recorded target frame's
    attitude (gravity direction from an IMU, height) carries no wheel slip, so the fit can
    take it and still learn mu and eta from the images alone.
    """
    from jaxcomp import kinematics

    mu, eta = pipeline.slip_gains(params)
    T_bc = jnp.asarray(plan.T_base_camera, dtype)
    planar = kinematics.rollout_planar(
        jnp.asarray(plan.state0, dtype)[:3], plan.command_times, plan.commands,
        plan.display_times, mu, eta, config.substeps, config.integrator).astype(dtype)
    zrp = camera.planar_from_pose(jnp.asarray(target_poses, dtype) @ camera.inverse(T_bc))[:, 3:]
    T_wb = camera.pose_from_planar(planar[:, 0], planar[:, 1], planar[:, 2], zrp[:, 0],
                                   zrp[:, 1], zrp[:, 2])
    return camera.camera_pose(T_wb, T_bc)


def future_frame_loss(params: dict, config: pipeline.PipelineConfig, sample: FrameSample,
                      level_weights: Array, photometric: bool = True,
                      pose_weight: float = 0.0,
                      target_attitude: bool = False) -> tuple[Array, dict]:
    """The loss of one sample: photometric (and optionally a pose term).

    Args:
      params: pipeline params, possibly with (G,) per-group leaves (:func:`select_group`).
      config: static settings; ``hole_fill="none"`` (holes are excluded from the loss, so no
        fill is computed).
      sample: a :class:`FrameSample` (unbatched).
      level_weights: (L,) pyramid weights of :func:`photometric_loss`.
      photometric: include the photometric term (False: the pose-only ``--fit poses``
        reference, no rendering at all).
      pose_weight: weight of :func:`pose_loss` (0: none; photometric only).
      target_attitude: render at the rolled-out x, y, theta with the recorded target frames'
        z, roll, pitch (:func:`rollout_with_target_attitude`) instead of the plan's attitude
        model.

    Returns:
      (loss, aux) with aux {"photo", "pose", "coverage", "psnr_covered"} (zeros where not
      computed).
    """
    p = select_group(params, sample.group)
    zero = jnp.zeros((), pipeline.compute_dtype(p))
    aux = {"photo": zero, "pose": zero, "coverage": zero, "psnr_covered": zero}
    loss = zero
    poses = None
    if target_attitude:
        poses = rollout_with_target_attitude(p, config, sample.plan, sample.target_poses,
                                             zero.dtype)
    if photometric:
        depth = None if config.depth_model is not None else sample.depth
        target = sample.plan if poses is None else pipeline.PoseTarget(poses)
        out = pipeline.compensate(p, config, sample.rgb, depth, sample.K, sample.pose, target)
        target = pipeline.as_float_image(sample.targets, out.images.dtype)
        photo, cov = photometric_loss(out.images, target, ~out.holes, level_weights)
        m = (~out.holes).astype(out.images.dtype)[..., None]
        mse = jnp.sum(m * (out.images - target) ** 2) / jnp.maximum(3.0 * jnp.sum(m), 1.0)
        aux.update(photo=photo, coverage=cov,
                   psnr_covered=-10.0 * jnp.log10(jnp.maximum(mse, 1e-10)))
        loss = loss + photo
    if not photometric or pose_weight > 0:
        if poses is None:
            poses = pipeline.target_poses(p, config, sample.plan, zero.dtype)
        pl = pose_loss(poses, jnp.asarray(sample.target_poses, zero.dtype),
                       jnp.asarray(sample.plan.T_base_camera, zero.dtype))
        aux["pose"] = pl
        loss = loss + (pl if not photometric else pose_weight * pl)
    return loss, aux


def level_weights(progress: float, levels: int, coarse_fraction: float = 0.6) -> np.ndarray:
    """Coarse-to-fine schedule of the pyramid weights at a point of the fit.

    Over the first ``coarse_fraction`` of the steps the weight moves from the coarsest level
    (2^(L-1) pooling) to the finest, one level at a time with a linear cross-fade; after it,
    all weight is on level 0 (full resolution).

    Args:
      progress: step / total steps, in [0, 1].
      levels: L >= 1.
      coarse_fraction: the part of the fit spent coarse-to-fine, in [0, 1].

    Returns:
      (L,) float32 weights summing to 1.
    """
    w = np.zeros(levels, np.float32)
    if levels == 1 or coarse_fraction <= 0 or progress >= coarse_fraction:
        w[0] = 1.0
        return w
    pos = (levels - 1) * (1.0 - progress / coarse_fraction)  # L-1 at the start -> 0
    lo = int(np.floor(pos))
    frac = pos - lo
    w[lo] = 1.0 - frac
    if lo + 1 < levels:
        w[lo + 1] = frac
    return w
