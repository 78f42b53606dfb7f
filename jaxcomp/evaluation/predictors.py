"""The methods of the offline evaluation, run on one frame of one sequence.

* ``last``, ``cs``, ``homography``: the baselines of :mod:`jaxcomp.baselines`. ``cs`` always
  predicts its window from the commands (that is the method), whatever ``poses`` says;
* ``ours``: :func:`jaxcomp.pipeline.compensate` with the graph's hole filler
  (:mod:`jaxcomp.graph`): push-pull by default, the package's network with
  ``inpaint="shipped"``, or ``inpaint``'s checkpoint;
* ``ours-pushpull``: the same graph filled by push-pull;
* ``ours-telea``: the same renders with holes left open, filled on the host by OpenCV's
  ``INPAINT_TELEA`` (radius 3) on the holes mask;
* ``ours-holes``: the raw renders, holes left in the background colour (green, as in the paper's
  renders), for inspection.

With ``poses="kinematics"`` the target poses are one :class:`jaxcomp.pipeline.KinematicPlan`
from frame t, rolled out inside the graph. With an odometry lead K > 0 each delay k starts
from its own odometry frame t + min(K, k), so its poses are rolled out first (one vmapped,
jitted call) and given as a :class:`jaxcomp.pipeline.PoseTarget`. Every attitude model is a mode
of the one rollout (:func:`jaxcomp.pipeline.target_poses`): the ``attitude="recorded"`` oracle's
plan carries the recorded z, roll and pitch of frames t + k, and ``attitude="ground"``'s the
ground memory of frames 0..t (:class:`jaxcomp.pipeline.SequenceGround`: never a later frame).
"""

from __future__ import annotations

import functools
import time

import cv2
import jax
import numpy as np

from jaxcomp import baselines, camera, graph, pipeline
from jaxcomp.errors import SequenceError
from jaxcomp.evaluation.config import HOLE_COLOR, TELEA_RADIUS, EvalConfig


def telea(images: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """OpenCV INPAINT_TELEA (radius 3) of each image's holes.

    Args:
      images: (F, H, W, 3) float32 in [0, 1].
      holes: (F, H, W) bool.

    Returns:
      (F, H, W, 3) float32 in [0, 1], the holes inpainted, every other pixel unchanged.
    """

    out = np.empty_like(images)
    for i, (im, ho) in enumerate(zip(images, holes, strict=True)):
        im8 = np.round(np.clip(im, 0.0, 1.0) * 255.0).astype(np.uint8)
        filled = cv2.inpaint(im8, ho.astype(np.uint8) * 255, TELEA_RADIUS, cv2.INPAINT_TELEA)
        out[i] = np.where(ho[..., None], filled.astype(np.float32) / 255.0, im)
    return out


def require_commands(seq, commands: tuple[np.ndarray, np.ndarray]) -> None:
    """Refuses a sequence without any command for a method that rolls the robot forward.

    :func:`jaxcomp.pipeline.command_window` raises ValueError("no commands ...") on one, deep in
    the first frame's work; the fault is the sequence's, so it is named up front.

    Args:
      seq: the :class:`jaxcomp.data.Sequence` (named in the error).
      commands: its ``seq.commands()``: (M,) times and (M, 2) (v, omega).

    Raises:
      SequenceError: the sequence records no commands (sequence.json's ``"has_commands":
        false``), or M == 0.
    """
    if not getattr(seq, "has_commands", True):
        raise SequenceError(f"{seq.path}: the sequence has no commands (sequence.json: "
                            "has_commands false); cs and --poses kinematics need them (use "
                            "--poses gt without cs)")
    if len(commands[0]) == 0:
        raise SequenceError(f"{seq.path}: no commands to roll the robot forward with (cs and "
                            "--poses kinematics need commands.csv or per-frame commands)")


@functools.cache
def _jitted_target_poses():
    return jax.jit(pipeline.target_poses, static_argnums=1)


def _rollout_poses(params, config, plan):
    """(F, 4, 4) camera poses of a KinematicPlan, the same rollout ``compensate`` runs."""
    return _jitted_target_poses()(params, config, plan)


@functools.cache
def _jitted_each_plan():
    def each(params, config, plans):
        return jax.vmap(lambda p: pipeline.target_poses(params, config, p))(plans)

    return jax.jit(each, static_argnums=1)


def _stack_plans(plans: list) -> pipeline.KinematicPlan:
    """One KinematicPlan of stacked leaves from several (None fields stay None)."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *plans)


def _rollout_each(params, config, plans) -> np.ndarray:
    """(F, 4, 4) float64 camera poses of F stacked one-display-time KinematicPlans, each
    rolled out from its own start (one compilation per plan shape)."""
    return np.asarray(_jitted_each_plan()(params, config, plans), np.float64)[:, 0]


class Predictor:
    """Runs the methods on one frame of one sequence; holds the per-sequence static settings.

    Args:
      config: the evaluation settings.
      seq: the :class:`jaxcomp.data.Sequence`.
      loaded: the files of ``config.graph`` (:func:`jaxcomp.graph.load`), or None (the
        sensor depth, push-pull, no dynamics file: loaded here from ``config.graph``).
      window: static command-window size (one compilation for every frame).

    Attributes:
      mu, eta: the slip gains the sequence is evaluated with.
      used: the values taken and from where (:func:`jaxcomp.graph.resolve_gains`: group, mu,
        eta, gamma, gamma_from), for results.json.
    """

    def __init__(self, config: EvalConfig, seq, loaded, window: int):
        self.config = config
        self.seq = seq
        self.meta = seq.meta
        self.K = np.asarray(seq.meta.K, np.float32)
        self.T_bc = np.asarray(seq.meta.T_base_camera, np.float64)
        self.cmd_times, self.cmd_values = seq.commands()
        if config.uses_commands:
            require_commands(seq, (self.cmd_times, self.cmd_values))
        self.window = window
        if loaded is None:
            loaded = graph.load(config.graph, depth=False, filler=False)
        # The one assembly (jaxcomp.graph.build): gamma, mu, eta by its precedence rules; the
        # sizes were checked against the filler's training size once per size (protocol.run).
        g = graph.build(loaded, seq.meta.height, seq.meta.width, seq.meta,
                        warn=lambda _m: None)
        self.params = g.params
        self.used = {"group": g.provenance.get("dynamics", {}).get("group"),
                     "mu": g.gains[0], "eta": g.gains[1], "gamma": g.provenance["gamma"],
                     "gamma_from": g.provenance["gamma_from"]}
        self.mu, self.eta = g.gains
        self.robot = g.robot
        self.ground = None
        if config.poses == "kinematics" and g.config.attitude == "ground":
            self.ground = pipeline.SequenceGround(g.config, seq, depth=self._ground_depth_fn(g))
        # The plan goes into the graph whole unless the poses are made outside it.
        self.in_graph = config.poses == "kinematics" and config.odom_lead == 0
        self.cfg_fill = g.config
        self.cfg_pushpull = g.with_hole_fill("push_pull")
        self.cfg_raw = g.with_hole_fill("none", bg_color=HOLE_COLOR)
        self.pipeline = pipeline
        self.uses_sensor = g.use_sensor_depth

    def _ground_depth_fn(self, g):
        """Frame i -> the depth its ground observation is made of: the sensor's, or the depth
        network's on its image (what the receiver would have computed for it)."""
        if g.use_sensor_depth:
            return self.seq.depth
        net = jax.jit(lambda p, rgb: pipeline.ground_depth(
            g.config, None, pipeline.source_depth(p, g.config, pipeline.as_float_image(rgb),
                                                  None, self.K, np.eye(4, dtype=np.float32))[0]))
        return lambda i: net(g.params, self.seq.rgb(i))

    # ---------------------------------------------------------------------------- inputs
    def inputs(self, t: int) -> dict:
        """What every method may use at frame t: its image, depth and pose, the command window
        and the display times of the delays (relative to t). The methods add ``"rollout"``, the
        (F, 4, 4) float64 poses of the rollout, the first time one of them rolls out."""
        cfg = self.config
        ts = self.seq.timestamps
        idx = [t + k for k in cfg.delays]
        rgb = self.seq.rgb(t)
        depth = None
        if self.uses_sensor and any(m.startswith("ours") for m in cfg.methods):
            depth = self.seq.depth(t)
            if depth is None:
                raise SequenceError(f"{self.seq.path}: frame {t} has no depth image "
                                    "(use --depth CKPT for a depth network)")
        ctimes = cvals = None
        if cfg.uses_commands:
            ctimes, cvals = self.pipeline.command_window(self.cmd_times, self.cmd_values, ts[t],
                                                         ts[idx[-1]], self.window)
        display = ts[idx] - ts[t]
        # Built once per frame: homography, ours and the raw render all roll out the same plan.
        plan = lead_plans = None
        gt_poses = self.seq.poses[idx]
        extra = {}
        if cfg.graph.attitude == "recorded":
            extra["recorded_poses"] = gt_poses
        if self.ground is not None:  # frames 0..t only: what had been received by then
            extra.update(memory=self.ground.upto(t), robot=self.robot)
        if cfg.poses == "kinematics" and cfg.odom_lead == 0:
            plan = self.pipeline.plan_from_sequence(
                self.seq, t, display, window=self.window,
                commands=(self.cmd_times, self.cmd_values), **extra)
        elif cfg.poses == "kinematics":
            # One start per plan: delay k rolls out from the odometry of t + min(K, k) alone.
            each = [self.pipeline.plan_from_sequence(
                self.seq, t, display[j:j + 1], window=self.window,
                commands=(self.cmd_times, self.cmd_values), odom_frame=t + min(cfg.odom_lead, k),
                **{**extra, **({"recorded_poses": gt_poses[j:j + 1]}
                               if "recorded_poses" in extra else {})})
                for j, k in enumerate(cfg.delays)]
            lead_plans = _stack_plans(each)
        return {"t": t, "rgb": rgb, "depth": depth, "pose": self.seq.poses[t],
                "gt_poses": gt_poses, "cmd_times": ctimes, "cmd_values": cvals,
                "display": display, "plan": plan, "lead_plans": lead_plans}

    def _plan(self, inp: dict):
        return inp["plan"]

    def _target(self, inp: dict):
        if self.in_graph:
            return self._plan(inp)
        return self.pipeline.PoseTarget(np.asarray(self._target_poses(inp), np.float32))

    def _target_poses(self, inp: dict) -> np.ndarray:
        if self.config.poses == "gt":
            return inp["gt_poses"]
        if "rollout" in inp:  # rolled out once per frame (by the first method that needed it)
            return inp["rollout"]
        if inp["lead_plans"] is not None:
            poses = _rollout_each(self.params, self.cfg_raw, inp["lead_plans"])
        else:
            poses = np.asarray(_rollout_poses(self.params, self.cfg_raw, self._plan(inp)),
                               np.float64)
        inp["rollout"] = poses
        return poses

    def attitude_errors(self, inp: dict) -> np.ndarray:
        """(F, 2, 3) the rollout's base (z, roll, pitch) at each delay ([:, 0]) and the
        recorded one ([:, 1]), float64 (m, rad): what the attitude RMS of results.json and
        the report's attitude plot are made of."""
        inv_bc = np.linalg.inv(self.T_bc)
        both = np.stack([self._target_poses(inp), inp["gt_poses"]], 1) @ inv_bc
        return np.asarray(camera.planar_from_pose(np.asarray(both, np.float32)),
                          np.float64)[..., 3:]

    # --------------------------------------------------------------------------- methods
    def last(self, inp: dict) -> np.ndarray:
        return baselines.last_frame(inp["rgb"], len(self.config.delays))

    def cs(self, inp: dict) -> np.ndarray:
        # Crop-and-scale works from the commands whatever the pose source: that is the method.
        motion = baselines.predicted_motion(inp["cmd_times"], inp["cmd_values"], inp["display"],
                                            self.mu, self.eta)
        return baselines.crop_and_scale(inp["rgb"], self.meta.K, motion, self.config.cs_zref)

    def homography(self, inp: dict) -> np.ndarray:
        return baselines.homography_warp(inp["rgb"], self.meta.K, inp["pose"],
                                         self._target_poses(inp), self.T_bc, self.config.ground)

    def _compensate(self, inp: dict, cfg) -> tuple[np.ndarray, np.ndarray]:
        out = self.pipeline.compensate(self.params, cfg, inp["rgb"], inp["depth"], self.K,
                                       np.asarray(inp["pose"], np.float32), self._target(inp))
        if self.in_graph and "rollout" not in inp:  # the graph's rollout: not done twice
            inp["rollout"] = np.asarray(out.poses, np.float64)
        return np.asarray(out.images), np.asarray(out.holes)

    def ours(self, inp: dict) -> tuple[np.ndarray, np.ndarray]:
        """The filled renders (the default filler: the network, else push-pull) and the
        render's holes (before the fill)."""
        return self._compensate(inp, self.cfg_fill)

    def ours_pushpull(self, inp: dict) -> tuple[np.ndarray, np.ndarray]:
        """The renders filled by push-pull, and their holes."""
        return self._compensate(inp, self.cfg_pushpull)

    def raw(self, inp: dict) -> tuple[np.ndarray, np.ndarray]:
        """The unfilled renders (holes in HOLE_COLOR) and their holes."""
        return self._compensate(inp, self.cfg_raw)


def run_methods(pred: Predictor, inp: dict, methods: tuple[str, ...]
                ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray | None], dict[str, float]]:
    """Every method's predictions for one frame (all delays at once).

    Returns:
      (images, holes, seconds), each keyed by method in ``methods`` order: (F, H, W, 3) float32
      predictions; (F, H, W) bool pixels not predicted from the source (the render's holes for
      ``ours*``, none for ``last``, which shows a whole recorded frame; None for ``cs`` and
      ``homography``, whose replicated borders are not tracked); seconds spent.
    """
    images: dict[str, np.ndarray] = {}
    holes: dict[str, np.ndarray | None] = {}
    seconds: dict[str, float] = {}
    for m in ("last", "cs", "homography", "ours", "ours-pushpull"):
        if m in methods:
            t0 = time.perf_counter()
            out = getattr(pred, m.replace("-", "_"))(inp)
            seconds[m] = time.perf_counter() - t0
            images[m], holes[m] = out if m.startswith("ours") else (out, None)
    if "last" in methods:
        holes["last"] = np.zeros(images["last"].shape[:3], bool)
    if "ours-telea" in methods or "ours-holes" in methods:
        # One raw render serves both variants; each is charged the render plus its own fill.
        t0 = time.perf_counter()
        raw, raw_holes = pred.raw(inp)
        t_raw = time.perf_counter() - t0
        if "ours-holes" in methods:
            images["ours-holes"], holes["ours-holes"] = raw, raw_holes
            seconds["ours-holes"] = t_raw
        if "ours-telea" in methods:
            t0 = time.perf_counter()
            images["ours-telea"], holes["ours-telea"] = telea(raw, raw_holes), raw_holes
            seconds["ours-telea"] = t_raw + time.perf_counter() - t0
    return ({m: images[m] for m in methods}, {m: holes[m] for m in methods},
            {m: seconds[m] for m in methods})
