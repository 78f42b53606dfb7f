"""Learning mu, eta (and gamma, and the depth network) from future-frame losses, per group.

``jaxcomp train dynamics`` (:func:`train_dynamics`) fits the slip gains of Eq. (1) of
:mod:`jaxcomp.kinematics` photometrically: for source frames t and delays k it predicts
I_{t+k} with :func:`jaxcomp.pipeline.compensate` from the recorded commands (a
:class:`~jaxcomp.pipeline.KinematicPlan` from :func:`~jaxcomp.pipeline.plan_from_sequence`,
the same construction as ``eval offline --poses kinematics`` and the demo) and minimises
:func:`jaxcomp.losses.future_frame_loss` against the recorded I_{t+k}. No pose supervision
is used unless ``pose_weight > 0``; ``fit="poses"`` is the reference a user with good odometry
would run instead: a least-squares fit of mu, eta to the recorded poses alone (no rendering).

* **Parametrisation.** log mu, log eta, log gamma (positive, scale-free), each group's in a
  (G,) array of ``params["dynamics"]`` (gamma shared unless ``per_group`` has it); every sample
  carries its group index. The ``default`` group, always written, is fitted on all sequences
  pooled: each batch's rows go round-robin over the groups and ``default``, which draws from
  every sequence. When one group holds every sequence, ``default`` is that group.
* **Reaching from far off.** The loss's delays start at k = 1, whose frames are within a few
  pixels of the prediction even at mu = 1.4 against 0.6, so the full-resolution gradient
  already points the right way; ``levels > 1`` adds a coarse-to-fine block-mean pyramid over
  the first ``coarse_fraction`` of the steps (:func:`jaxcomp.losses.level_weights`). On the
  synthetic drives the pyramid converged more slowly (block means wash out the texture that
  forward motion shifts), so the default is ``levels=1``; docs/learning.md.
  gamma is not annealed (it is learned throughout, when learned).
* **Optimiser.** Adam with cosine decay (default): the batches are stochastic and the loss
  changes with the pyramid schedule, which L-BFGS's curvature pairs assume fixed;
  ``optimizer="lbfgs"`` (optax's L-BFGS scaling, no line search) is there to compare.
* **Attitude.** The rollout is the runtime's, :func:`jaxcomp.pipeline.target_poses`, with
  the fit's ``attitude`` as the graph's: every sample's plan carries what that model reads,
  the recorded (z, roll, pitch) of its target frames for "recorded" (the default), or for
  "ground" the ground memory of its sequence's frames up to the source frame (causal, as in
  the live feed) and the robot's wheel geometry: then no target-frame attitude is read at
  all. The memories are (n, n) grids per sample (100 x 100 at the defaults, 120 kB of
  float32) preloaded with the rest; their int32 ``origin`` is batched and sharded like any
  leaf, and fixed shapes keep the step one compilation.
* The loop is :func:`jaxcomp.training.fit` (checkpoints, resume, progress bar, data mesh); at
  the end ``WORKDIR/dynamics.json`` (:mod:`jaxcomp.data.gains`) and ``WORKDIR/dynamics.png``
  (mu, eta, gamma and loss against step, per group) are written atomically. A group's
  ``sequences`` there are the sequence folders as given (``--data A B``: ``A``, ``B``; a folder
  of sequences: ``FOLDER/NAME``); files written before named them by sequence.json's ``name``
  and still load. Each group's final loss is evaluated after the last step (a compile of the
  loss alone, a few seconds to half a minute on a CPU: a line on stderr says so).
* Resuming (:func:`jaxcomp.training.check_resume`): the workdir's config.json is compared
  with this run's, the data by content (``data_sha256``), before any sample is loaded; a
  difference is refused in one line (``force_new`` starts again).

eta is only identifiable where the robot turns: a group whose mean heading change commanded
over a sample's horizon, mean over samples of the integral of |omega| dt from t to t + k_max,
is below :data:`ETA_MIN_TURN_RAD` gets a warning (5% of eta is then well under a pixel).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from jaxcomp import graph, interrupts
from jaxcomp._io import atomic_write_bytes, check_output
from jaxcomp._progress import tqdm
from jaxcomp.data import gains, load_sequence, resolve_sequences
from jaxcomp.data.gains import DEFAULT_GROUP, GROUP_BY, group_key, load_dynamics
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError, JaxcompError, SequenceError

__all__ = ["DynamicsTrainConfig", "LEARNABLE", "train_dynamics", "prepare_samples",
           "ETA_MIN_TURN_RAD"]

LEARNABLE = ("mu", "eta", "gamma", "depth")
FITS = ("photometric", "poses")
OPTIMIZERS = ("adam", "lbfgs")
# Attitude spellings of earlier runs' configs, read as today's (issue 22: one vocabulary).
OLD_ATTITUDES = {"target": "recorded"}
# A workdir's config.json from before issue 22 says "target": the same run, resumed.
RESUME_ALIASES = {"train.attitude": OLD_ATTITUDES}
# Mean |heading change| per sample horizon below which eta is not pinned down: row-keeping
# synthetic drives measure ~0.01 rad, turning ones ~0.15 rad (a 5% eta error: ~1 px there).
ETA_MIN_TURN_RAD = 0.03
DEPTH_LR_MULT = 1e-3  # depth weights step 1000x smaller than the log gains (pretrained net)


@dataclasses.dataclass(frozen=True)
class DynamicsTrainConfig:
    """Settings of ``jaxcomp train dynamics``.

    Attributes:
      data: sequence directories (or folders of them).
      learn: what is learned, from mu, eta, gamma, depth.
      group_by: what names a sequence's group: "sequence", "stage" or "terrain" (the
        ``terrain`` field of sequence.json; sequences without one only join ``default``).
      per_group: learnables fitted per group besides mu and eta ("gamma"); others are shared.
      delays: future-frame offsets k [frames] of the loss.
      depth: "sensor" or a depth checkpoint (its network then lifts the frames; with "depth"
        in ``learn`` its weights are finetuned in the same loss).
      size: (width, height) to train at (frames, depth and K resized), None: the sequences'.
      steps, batch: optimizer steps; rows per step (each row one source frame, all delays).
      lr: peak learning rate of the log parameters (cosine decay to 5% of it).
      optimizer: "adam" or "lbfgs".
      fit: "photometric" (the future-frame loss) or "poses" (least squares on the recorded
        odometry alone, the reference).
      pose_weight: weight of an added pose term in the photometric fit (0: none).
      attitude: the rollout's z, roll and pitch during the fit, one of the pipeline's
        attitude models (:data:`jaxcomp.graph.ATTITUDES`; the fit renders through
        :func:`jaxcomp.pipeline.target_poses`, the runtime's rollout): "recorded" (the
        default) the recorded target frames' (an IMU's attitude and the height: no slip in
        them; mu, eta still come from the images alone, never from recorded x, y, theta),
        "hold", "rate" or "damped" extrapolated from the source frame's odometry, or
        "ground" the base placed on the ground memory of the frames up to the source frame
        (no target-frame attitude at all; the past frames' recorded poses register the
        memory). The terrain's unmodelled attitude is what biases a fit that holds it
        (docs/learning.md, "Two terrains"). "target", the spelling before issue 22, is read
        as "recorded" (experiment config files and settings written by earlier runs).
      wheelbase, track: the robot's wheel geometry [m] for ``attitude="ground"`` (None: each
        sequence's sequence.json ``robot`` block); given, they override it.
      levels: pyramid levels of the coarse-to-fine loss (1, the default: full resolution
        only; measured faster to converge on the synthetic drives).
      coarse_fraction: part of the steps spent coarse-to-fine.
      mu0, eta0, gamma0: starting values (> 0).
      stride: use every stride-th source frame.
      ckpt_every, log_every: periods in steps.
      seed: batch seed.
    """

    data: tuple[str, ...] = setting(kind="str", sequence=True)
    learn: tuple[str, ...] = setting(("mu", "eta"), choices=LEARNABLE, sequence=True)
    group_by: str = setting("terrain", choices=GROUP_BY)
    per_group: tuple[str, ...] = ()
    delays: tuple[int, ...] = setting((1, 3, 5), ge=1, sequence=True)
    depth: str = "sensor"
    size: tuple[int, int] | None = None
    steps: int = setting(200, ge=1)
    batch: int = setting(4, ge=1)
    lr: float = setting(0.05, gt=0.0)
    optimizer: str = setting("adam", choices=OPTIMIZERS)
    fit: str = setting("photometric", choices=FITS)
    pose_weight: float = setting(0.0, ge=0.0)
    attitude: str = setting("recorded", choices=graph.ATTITUDES)
    wheelbase: float | None = setting(None, gt=0.0, le=20.0)
    track: float | None = setting(None, gt=0.0, le=20.0)
    levels: int = setting(1, ge=1, le=6)
    coarse_fraction: float = setting(0.6, ge=0.0, le=1.0)
    mu0: float = setting(1.0, gt=0.0)
    eta0: float = setting(1.0, gt=0.0)
    gamma0: float = setting(1e-5, gt=0.0)
    stride: int = setting(1, ge=1)
    ckpt_every: int = setting(50, ge=1)
    log_every: int = setting(5, ge=1)
    seed: int = setting(0, ge=0)

    def __post_init__(self):
        if isinstance(self.data, str | os.PathLike):
            object.__setattr__(self, "data", (os.fspath(self.data),))
        object.__setattr__(self, "data", tuple(os.fspath(d) for d in self.data))
        object.__setattr__(self, "learn", tuple(self.learn))
        object.__setattr__(self, "per_group", tuple(self.per_group))
        object.__setattr__(self, "delays", tuple(sorted({int(k) for k in self.delays})))
        if self.attitude in OLD_ATTITUDES:  # an earlier run's spelling (a file, not the CLI)
            object.__setattr__(self, "attitude", OLD_ATTITUDES[self.attitude])
        check_fields(self, prefix="train dynamics: ")
        if not self.data:
            raise ConfigError("train dynamics: data must name at least one sequence")
        if not self.learn:
            raise ConfigError("train dynamics: learn names nothing")
        if self.size is not None:
            size = tuple(int(x) for x in self.size)
            if len(size) != 2 or min(size) < 16:
                raise ConfigError(f"train dynamics: size must be (width, height) >= 16 px, "
                                  f"got {self.size}")
            object.__setattr__(self, "size", size)
        if self.fit == "poses" and set(self.learn) - {"mu", "eta"}:
            raise ConfigError("train dynamics: fit 'poses' learns mu and eta only (gamma and "
                              "depth need the photometric loss)")
        if "depth" in self.learn and self.depth == "sensor":
            raise ConfigError("train dynamics: learning depth needs --depth CKPT (a network)")
        bad = sorted(set(self.per_group) - {"gamma"})
        if bad:
            raise ConfigError(f"train dynamics: per_group may list gamma only, got "
                              f"{', '.join(bad)} (mu and eta are always per group)")
        if "gamma" in self.per_group and "gamma" not in self.learn:
            raise ConfigError("train dynamics: per_group gamma needs gamma in learn")
        if (self.wheelbase is None) != (self.track is None):
            raise ConfigError("train dynamics: give the robot's wheelbase and track together")
        if self.wheelbase is not None and self.attitude != "ground":
            raise ConfigError("train dynamics: wheelbase and track place the robot on the "
                              "ground memory of attitude ground")

    def graph_spec(self) -> graph.GraphSpec:
        """The :class:`jaxcomp.graph.GraphSpec` of the fitted graph (:func:`fit_graph`)."""
        return graph.GraphSpec(inpaint="none", gamma=self.gamma0, mu=self.mu0, eta=self.eta0,
                               attitude=self.attitude, wheelbase=self.wheelbase,
                               track=self.track)


# ----------------------------------------------------------------------------------- the data
@dataclasses.dataclass(eq=False)
class SampleSet:
    """Every training sample, preloaded (:func:`prepare_samples`).

    Attributes:
      groups: the fitted group names, ``default`` last.
      pools: per group, the indices of its samples.
      arrays: numpy FrameSample fields stacked over samples (group = the sample's own group).
      sequences: per group, the sequence folders it was fitted on (as resolved from the
        given ``data``: a folder named on the command line, or FOLDER/NAME inside a folder of
        sequences).
      turn: per group, the mean integral of |omega| dt over a sample's horizon [rad].
      height, width: training image size.
      metas: each sequence's SequenceMeta (the graph is built for the first one's).
    """

    groups: list[str]
    pools: list[np.ndarray]
    arrays: dict[str, Any]
    sequences: list[list[str]]
    turn: list[float]
    height: int
    width: int
    metas: list = dataclasses.field(default_factory=list)


def _resize(seq_meta, size):
    # local: start-up time (`jaxcomp train dynamics` parses with this module)
    from jaxcomp import camera

    h0, w0 = seq_meta.height, seq_meta.width
    if size is None or tuple(size) == (w0, h0):
        return None, np.asarray(seq_meta.K, np.float32)
    w, h = size
    return (w, h), np.asarray(camera.resize_intrinsics(np.asarray(seq_meta.K, np.float64),
                                                       (h0, w0), (h, w)), np.float32)


def _frame(seq, new_size, cache: dict, hw: tuple[int, int], i: int, need_depth: bool):
    """(rgb, depth or None) of frame i at the training size, decoded once (``cache``)."""

    if i not in cache:
        rgb = seq.rgb(i)
        if new_size is not None:
            rgb = cv2.resize(rgb, new_size, interpolation=cv2.INTER_AREA)
        cache[i] = (rgb, None)
    rgb, d = cache[i]
    if need_depth and d is None:
        d = seq.depth(i)
        d = np.zeros(hw, np.float32) if d is None else d
        if new_size is not None:  # nearest: no depth mixed across an edge
            d = cv2.resize(d, new_size, interpolation=cv2.INTER_NEAREST)
        cache[i] = (rgb, d)
    return cache[i]


def _turn_integral(cmd_times, cmd_values, t0: float, t1: float) -> float:
    """Integral of |omega| dt over [t0, t1] under the zero-order hold."""
    edges = np.concatenate([[t0], cmd_times[(cmd_times > t0) & (cmd_times < t1)], [t1]])
    mids = 0.5 * (edges[:-1] + edges[1:])
    idx = np.clip(np.searchsorted(cmd_times, mids, side="right") - 1, 0, len(cmd_times) - 1)
    return float(np.sum(np.abs(cmd_values[idx, 1]) * np.diff(edges)))


def prepare_samples(config: DynamicsTrainConfig, progress: bool = True) -> SampleSet:
    """Loads, checks and preloads every sample of a fit (all before any compile).

    Each sample's plan carries what its attitude model reads: with ``attitude="recorded"``
    the recorded (z, roll, pitch) of its target frames (``recorded_zrp``), with "ground" the
    causal ground memory of its sequence's frames 0..t (t the source frame; their sensor
    depth at the sequence's own size, registered by their recorded poses) and the robot's
    wheel geometry.

    Raises:
      SequenceError: an invalid sequence (one without v, omega in frames.csv included), one
        without commands (has_commands false), one without depth where the sensor depth is
        used (always for the ground memory), or too short for the delays.
      ConfigError: ``attitude="ground"`` and a sequence without robot geometry (no
        sequence.json ``robot`` block and no ``wheelbase``/``track``).
    """
    # local: start-up time (`jaxcomp train dynamics` parses with this module)
    import jax

    from jaxcomp import ground, pipeline

    paths = resolve_sequences(config.data)
    seqs = [load_sequence(p) for p in paths]
    kmax = max(config.delays)
    on_ground = config.attitude == "ground"
    spec = config.graph_spec()
    robots = []
    for s in seqs:
        r = spec.robot_for(s.meta) if on_ground else None
        if on_ground and r is None:
            raise ConfigError(f"train dynamics: --attitude ground needs the robot's wheel "
                              f"geometry: {s.path} has no sequence.json robot block; give "
                              "--wheelbase M --track M")
        robots.append(None if r is None else ground.Robot(np.float32(r.wheelbase),
                                                          np.float32(r.track)))
    frames, keys = [], []
    # Every sequence has commands unless its sequence.json says has_commands false: then
    # frames.csv's v, omega are empty and the fit, which rolls the commands out, refuses it.
    for s in seqs:
        if not s.has_commands:
            raise SequenceError(f"{s.path}: the sequence has no commands (sequence.json: "
                                "has_commands false); the fit rolls the robot forward with them")
        fr = list(range(0, len(s) - kmax, config.stride))
        if not fr:
            raise SequenceError(f"{s.path}: {len(s)} frames, too short for a delay of {kmax} "
                                f"frames (needs at least {kmax + 1})")
        if config.depth == "sensor" and config.fit == "photometric":
            missing = [t for t in fr if s.depth_path(t) is None]
            if missing:
                raise SequenceError(f"{s.path}: frame {missing[0]} has no depth image; give "
                                    "--depth CKPT for a depth network")
        if on_ground:  # the memory fuses every frame up to the last source frame
            missing = [t for t in range(fr[-1] + 1) if s.depth_path(t) is None]
            if missing:
                raise SequenceError(f"{s.path}: frame {missing[0]} has no depth image; "
                                    "--attitude ground builds its ground memory from the "
                                    "sensor depth")
        frames.append(fr)
        keys.append(group_key(s.meta, config.group_by))
    sizes = {(_resize(s.meta, config.size)[0] or (s.meta.width, s.meta.height)) for s in seqs}
    if len(sizes) > 1:
        raise SequenceError(f"sequences of different sizes ({', '.join(f'{w}x{h}' for w, h in sorted(sizes))}); "  # noqa: E501
                            "give --size WxH")
    (width, height), = sizes
    named = sorted({k for k in keys if k is not None})
    all_in_one = len(named) == 1 and all(k is not None for k in keys)
    # When the one group is every sequence it is the default too (not fitted twice).
    groups = named if all_in_one else [*named, DEFAULT_GROUP]
    window = 8
    for s, fr in zip(seqs, frames, strict=True):
        ts = s.timestamps
        window = max(window, pipeline.command_window_size(
            s.commands()[0], [(ts[t], ts[t + kmax]) for t in fr]))
    rows: dict[str, list] = {k: [] for k in ("rgb", "depth", "K", "pose", "plan", "targets",
                                             "target_poses", "group")}
    seq_of_sample, pools = [], [[] for _ in groups]
    turn_sum = np.zeros(len(groups))
    n_total = sum(len(f) for f in frames)
    # The memory's settings are the fitted graph's (config.ground); the rest of this
    # PipelineConfig is unused by SequenceGround.
    ground_cfg = pipeline.PipelineConfig(height, width, attitude="ground",
                                         ground=spec.ground_config()) if on_ground else None
    bar = tqdm(total=n_total, desc="load samples", unit="frame", disable=not progress)
    for si, (s, fr, key) in enumerate(zip(seqs, frames, keys, strict=True)):
        new_size, K = _resize(s.meta, config.size)
        cmds = s.commands()
        ts = s.timestamps
        gi = groups.index(key) if key in groups else len(groups) - 1
        cache: dict[int, tuple] = {}
        frame_data = functools.partial(_frame, s, new_size, cache, (height, width))
        # Causal: upto(t) has fused frames 0..t only; the source frames ascend, so each frame
        # is fused once.
        memories = pipeline.SequenceGround(ground_cfg, s) if on_ground else None

        for t in fr:
            interrupts.checkpoint("work")  # Ctrl-C while loading: stop here (nothing written)
            idx = [t + k for k in config.delays]
            need_depth = config.depth == "sensor" and config.fit == "photometric"
            rgb, d = frame_data(t, need_depth)
            rows["rgb"].append(rgb)
            rows["depth"].append(d if d is not None else np.zeros((height, width), np.float32))
            rows["K"].append(K)
            rows["pose"].append(np.asarray(s.poses[t], np.float32))
            # numpy leaves (device_get), so that the rows stack on the host like the rest.
            memory = None if memories is None else jax.device_get(memories.upto(t))
            plan = pipeline.plan_from_sequence(s, t, ts[idx] - ts[t], window=window,
                                               commands=cmds, memory=memory, robot=robots[si])
            target_poses = np.asarray(s.poses[idx], np.float32)
            if config.attitude == "recorded":
                # From the float32 target poses, as the fit read them before the attitude
                # was the plan's: the same bits (plan_from_sequence's float64 path differs by
                # ~1e-8 rad, and the photometric gradient at gamma 1e-5 is not smooth at that
                # scale: a coverage decision flips).
                plan = plan._replace(recorded_zrp=np.asarray(
                    pipeline.recorded_attitude(target_poses, plan.T_base_camera), np.float32))
            rows["plan"].append(plan)
            rows["targets"].append(np.stack([frame_data(i, False)[0] for i in idx]))
            rows["target_poses"].append(target_poses)
            rows["group"].append(np.int32(gi))
            n = len(seq_of_sample)
            seq_of_sample.append(si)
            pools[gi].append(n)
            if not all_in_one and gi != len(groups) - 1:
                pools[-1].append(n)
            turn = _turn_integral(cmds[0], cmds[1], ts[t], ts[t + kmax])
            turn_sum[gi] += turn
            if not all_in_one and gi != len(groups) - 1:
                turn_sum[-1] += turn
            bar.update(1)
    bar.close()
    arrays = {k: (jax.tree.map(lambda *x: np.stack(x), *v) if k == "plan" else np.stack(v))
              for k, v in rows.items()}
    names = [os.fspath(p) for p in paths]  # the folders, not sequence.json's names
    seq_lists = []
    for pool in pools:
        seq_lists.append(sorted({names[seq_of_sample[n]] for n in pool}))
    turn = [float(turn_sum[g] / max(len(p), 1)) for g, p in enumerate(pools)]
    empty = [g for g, p in zip(groups, pools, strict=True) if not p]
    if empty:  # only the default can be empty (then no sequence is left for it): drop it
        raise JaxcompError(f"train dynamics: group(s) {', '.join(empty)} hold no sample")
    return SampleSet(groups, [np.asarray(p) for p in pools], arrays, seq_lists, turn, height,
                     width, [s.meta for s in seqs])


def _batch_rows(samples: SampleSet, step: int, batch: int, seed: int) -> tuple[np.ndarray,
                                                                               np.ndarray]:
    """(sample indices, group indices) of a step's rows: round-robin over the groups, a sample
    of the group's pool drawn at random; a pure function of (seed, step)."""
    rng = np.random.default_rng([seed, step])
    G = len(samples.groups)
    gids = (step * batch + np.arange(batch)) % G
    idx = np.array([samples.pools[g][rng.integers(len(samples.pools[g]))] for g in gids])
    return idx, gids.astype(np.int32)


def make_batch(samples: SampleSet, idx: np.ndarray, gids: np.ndarray,
               weights: np.ndarray) -> dict:
    """The batch dict of rows ``idx`` fitted as groups ``gids`` with pyramid ``weights``."""
    # local: start-up time (`jaxcomp train dynamics` parses with this module)
    import jax

    a = samples.arrays
    sample = {k: (jax.tree.map(lambda x: x[idx], v) if k == "plan" else v[idx])
              for k, v in a.items() if k != "group"}
    sample["group"] = gids
    return {"sample": sample, "level_weights": np.broadcast_to(weights, (len(idx), len(weights)))
            .copy()}


# ------------------------------------------------------------------------------ the training
def _optimizer(config: DynamicsTrainConfig, params: dict):
    # local: start-up time (`jaxcomp train dynamics` parses with this module)
    import optax

    sched = optax.cosine_decay_schedule(config.lr, config.steps, alpha=0.05)
    if config.optimizer == "adam":
        base = optax.adam(sched)
    else:  # L-BFGS scaling without a line search (the loop's step has no value function)
        base = optax.chain(optax.scale_by_lbfgs(), optax.scale_by_learning_rate(sched))
    if params.get("depth") is None:
        return base
    depth_tx = optax.adam(optax.cosine_decay_schedule(config.lr * DEPTH_LR_MULT, config.steps))
    labels = {k: ("depth" if k == "depth" else "gains") for k in params}
    return optax.multi_transform({"gains": base, "depth": depth_tx}, labels)


def fit_graph(config: DynamicsTrainConfig, height: int, width: int, depth_model=None,
              depth_params=None, meta=None):
    """The graph the fit trains, assembled by :func:`jaxcomp.graph.build` like every front
    end's: the starting mu0, eta0, gamma0, holes left open (they are out of the loss), and the
    attitude model, the runtime's (:meth:`DynamicsTrainConfig.graph_spec`). ``meta`` is a
    sequence's SequenceMeta, for ``attitude="ground"``'s robot check (each sample's plan
    carries its own sequence's robot)."""

    spec = config.graph_spec()
    info = {"source": "sensor"} if depth_model is None else {
        "source": config.depth, "input_short_side": int(depth_model.input_size)}
    loaded = graph.Loaded(spec, depth_params=depth_params, depth_config=depth_model,
                          depth_info=info)
    return graph.build(loaded, height, width, meta=meta, hole_fill="none")


def _init_params(config: DynamicsTrainConfig, n_groups: int, start: dict) -> dict:
    """The fit's params: ``start`` (:func:`fit_graph`'s) with (G,) per-group gains."""
    # local: start-up time (`jaxcomp train dynamics` parses with this module)
    import jax.numpy as jnp

    full = lambda x: jnp.full((n_groups,), x, jnp.float32)  # noqa: E731
    return {"log_gamma": full(start["log_gamma"]) if "gamma" in config.per_group
            else start["log_gamma"],
            "dynamics": {"log_mu": full(start["dynamics"]["log_mu"]),
                         "log_eta": full(start["dynamics"]["log_eta"])},
            "depth": start["depth"]}


def make_loss(config: DynamicsTrainConfig, pcfg, groups: list[str]):
    """``loss_fn(params, batch, rng) -> (loss, metrics)`` of the fit (mean over rows)."""
    # local: start-up time (`jaxcomp train dynamics` parses with this module)
    import jax
    import jax.numpy as jnp

    from jaxcomp import losses, pipeline

    learn = set(config.learn)
    photometric = config.fit == "photometric"

    def freeze(params):
        sg = jax.lax.stop_gradient
        return {"log_gamma": params["log_gamma"] if "gamma" in learn else sg(params["log_gamma"]),
                "dynamics": {"log_mu": params["dynamics"]["log_mu"] if "mu" in learn
                             else sg(params["dynamics"]["log_mu"]),
                             "log_eta": params["dynamics"]["log_eta"] if "eta" in learn
                             else sg(params["dynamics"]["log_eta"])},
                "depth": (params["depth"] if "depth" in learn or params["depth"] is None
                          else jax.tree.map(sg, params["depth"]))}

    def loss_fn(params, batch, rng):
        del rng
        p = freeze(params)
        s = batch["sample"]
        sample = losses.FrameSample(
            rgb=s["rgb"], depth=s["depth"], K=s["K"], pose=s["pose"],
            plan=pipeline.KinematicPlan(*s["plan"]) if not isinstance(
                s["plan"], pipeline.KinematicPlan) else s["plan"],
            targets=s["targets"], target_poses=s["target_poses"], group=s["group"])

        def one(smp, lw):
            return losses.future_frame_loss(p, pcfg, smp, lw, photometric=photometric,
                                            pose_weight=config.pose_weight)

        row_losses, aux = jax.vmap(one)(sample, batch["level_weights"])
        metrics = {k: jnp.mean(v) for k, v in aux.items() if k != "coverage" or photometric}
        mu = jnp.exp(params["dynamics"]["log_mu"])
        eta = jnp.exp(params["dynamics"]["log_eta"])
        gam = jnp.exp(params["log_gamma"])
        for g, name in enumerate(groups):
            metrics[f"mu/{name}"] = mu[g]
            metrics[f"eta/{name}"] = eta[g]
            if gam.ndim:
                metrics[f"gamma/{name}"] = gam[g]
        if not gam.ndim:
            metrics["gamma"] = gam
        return jnp.mean(row_losses), metrics

    return loss_fn


def pipeline_config(config: DynamicsTrainConfig, height: int, width: int, depth_model=None,
                    meta=None):
    """The static graph settings of the fit (:func:`fit_graph`'s)."""
    return fit_graph(config, height, width, depth_model, meta=meta).config


def final_losses(samples: SampleSet, params, loss_fn, config: DynamicsTrainConfig,
                 per_group: int = 16) -> list[float]:
    """Each group's loss at full resolution on ``per_group`` (rounded to a multiple of the
    batch) fixed samples spread over its pool."""
    # local: start-up time (`jaxcomp train dynamics` parses with this module)
    import jax

    jl = jax.jit(loss_fn)
    out = []
    w = np.zeros(config.levels, np.float32)
    w[0] = 1.0
    # Chunks of one size, so one compile (not one per chunk size): the count rounded to a
    # multiple of the batch, spread evenly over the pool (repeating samples of a small pool).
    n = max(config.batch, per_group - per_group % config.batch)
    for g, pool in enumerate(samples.pools):
        idx = pool[np.linspace(0, len(pool) - 1, n).round().astype(int)]
        vals = []
        for i in range(0, len(idx), config.batch):
            chunk = idx[i:i + config.batch]
            b = make_batch(samples, chunk, np.full(len(chunk), g, np.int32), w)
            vals.append(float(jl(params, b, None)[0]) * len(chunk))
            interrupts.checkpoint("work")
        out.append(sum(vals) / len(idx))
    return out


def plot_fit(metrics_path: Path, groups: list[str], out_png: Path,
             truth: dict | None = None) -> None:
    """dynamics.png: mu, eta, gamma and the loss against step, one line per group."""
    # local: start-up time (`jaxcomp train dynamics` parses with this module)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: start-up time (as matplotlib above)

    rows = [json.loads(x) for x in metrics_path.read_text().splitlines() if x.strip()]
    steps = [r["step"] for r in rows]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    for ax, key in zip(axes[:3], ("mu", "eta", "gamma"), strict=True):
        for g in groups:
            k = f"{key}/{g}" if f"{key}/{g}" in rows[0] else key
            if k in rows[0]:
                ax.plot(steps, [r[k] for r in rows], label=g if k != key else None)
            if truth and g in truth and key in truth[g]:
                ax.axhline(truth[g][key], ls="--", lw=0.8, color="k")
        ax.set_title(key)
        ax.set_xlabel("step")
        if key == "gamma":
            ax.set_yscale("log")
    axes[0].legend(fontsize=7)
    axes[3].plot(steps, [r["loss"] for r in rows])
    axes[3].set_title("loss")
    axes[3].set_xlabel("step")
    axes[3].set_yscale("log")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(out_png, buf.getvalue())


OUTPUTS = ("dynamics.json", "dynamics.png", "depth")  # what a run adds to its workdir


def train_dynamics(config: DynamicsTrainConfig, out: str | os.PathLike, *,
                   progress: bool = True, force_new: bool = False, argv=None):
    """Fits mu, eta (gamma, depth) per group; resumes ``out`` if it holds a run of the same
    settings (:func:`jaxcomp.training.check_resume`: the data compared by content).

    Writes ``out/config.json``, ``checkpoints/``, ``metrics.jsonl`` (through
    :func:`jaxcomp.training.fit`), then ``dynamics.json`` and ``dynamics.png``; with depth in
    ``learn`` also ``out/depth``, the finetuned network as a depth checkpoint.

    Args:
      config: the settings.
      out: the workdir.
      progress: show progress bars.
      force_new: remove the workdir's previous run (:func:`jaxcomp.training.start_afresh`,
        once the data has loaded) and start afresh instead of resuming it.
      argv: the command line recorded in config.json's history.

    Returns:
      (final TrainState, the metrics rows this call logged).

    Raises:
      JaxcompError: a bad workdir, sequence or checkpoint (one line), a workdir holding a run
        of other settings, or a non-finite loss.
    """
    # local: start-up time (`jaxcomp train dynamics` parses with this module)
    import jax
    import jax.numpy as jnp

    from jaxcomp import losses
    from jaxcomp.training import check_resume, data_digests, fit, start_afresh

    out = Path(out)
    check_output(out, "dir", what="--out")
    digests = data_digests(resolve_sequences(config.data))
    train_cfg = {**dataclasses.asdict(config), "data": list(config.data)}
    model_cfg = {"learn": list(config.learn), "per_group": list(config.per_group),
                 "group_by": config.group_by, "fit": config.fit, "depth": config.depth}
    if not force_new:  # refused before anything is loaded; fit compares the whole again
        check_resume(out, {"kind": "dynamics", "model": model_cfg, "train": train_cfg,
                           "data_sha256": digests}, aliases=RESUME_ALIASES)
    depth_params = depth_model = None
    if config.depth != "sensor":
        # local: start-up time (`jaxcomp train dynamics` parses with this module)
        from jaxcomp.models.depth import load_depth_model

        if not Path(config.depth).exists():
            raise JaxcompError(f"{config.depth}: --depth checkpoint not found (or 'sensor')")
        depth_params, depth_model = load_depth_model(config.depth)
    samples = prepare_samples(config, progress)
    if config.batch % jax.device_count():
        raise JaxcompError(f"--batch {config.batch} does not divide over "
                           f"{jax.device_count()} devices")
    for g, t in zip(samples.groups, samples.turn, strict=True):
        if "eta" in config.learn and t < ETA_MIN_TURN_RAD:
            print(f"warning: group {g!r}: mean |heading change| over a sample's horizon is "
                  f"{t:.3f} rad (< {ETA_MIN_TURN_RAD} rad); eta is not pinned down by these "
                  "drives (add turning drives)", file=sys.stderr)
    start = fit_graph(config, samples.height, samples.width, depth_model, depth_params,
                      samples.metas[0])
    pcfg = start.config
    params = _init_params(config, len(samples.groups), start.params)
    loss_fn = make_loss(config, pcfg, samples.groups)

    def get_batch(step: int) -> dict:
        idx, gids = _batch_rows(samples, step, config.batch, config.seed)
        lw = losses.level_weights(step / config.steps, config.levels, config.coarse_fraction)
        return make_batch(samples, idx, gids, lw)

    run_config = {
        "kind": "dynamics",
        "model": {"groups": samples.groups, **model_cfg},
        "train": {**train_cfg, "image_size": [samples.width, samples.height],
                  "devices": jax.device_count()},
        "data_sha256": digests,
    }
    if force_new:
        start_afresh(out, OUTPUTS)
    state, rows = fit(out, init_params=params, tx=_optimizer(config, params), loss_fn=loss_fn,
                      get_batch=get_batch, steps=config.steps, config=run_config,
                      ckpt_every=config.ckpt_every, log_every=config.log_every,
                      seed=config.seed, progress=progress, desc="train dynamics", argv=argv,
                      resume_aliases=RESUME_ALIASES)
    final = jax.device_get(state.params)
    if progress:  # the loss's compile takes a while after the bar's 100%: say what runs
        print(f"train dynamics: evaluating the final loss of {len(samples.groups)} group(s) "
              "(compiles the loss once), then writing dynamics.json", file=sys.stderr)
    group_losses = final_losses(samples, state.params, loss_fn, config)
    mu = np.exp(np.asarray(final["dynamics"]["log_mu"]))
    eta = np.exp(np.asarray(final["dynamics"]["log_eta"]))
    lg = np.asarray(final["log_gamma"])
    gam = np.exp(lg)
    learned_gamma = "gamma" in config.learn
    groups = {}
    for g, name in enumerate(samples.groups):
        groups[name] = gains.GroupDynamics(
            mu=float(mu[g]), eta=float(eta[g]),
            gamma=(float(gam[g]) if gam.ndim else float(gam)) if learned_gamma else None,
            loss=group_losses[g], steps=int(state.step), sequences=tuple(samples.sequences[g]))
    if DEFAULT_GROUP not in groups:
        groups[DEFAULT_GROUP] = dataclasses.replace(groups[samples.groups[0]])
    cfg_json = {k: v for k, v in run_config["train"].items() if k not in ("data",)}
    cfg_json.update(data=list(config.data), mu0=config.mu0, eta0=config.eta0,
                    turn_rad={g: t for g, t in zip(samples.groups, samples.turn, strict=True)})
    dyn = gains.Dynamics(groups, config.group_by, cfg_json)
    gains.write_dynamics(out / "dynamics.json", dyn)
    if "depth" in config.learn:
        # The finetuned network as a depth checkpoint of its own, for --depth elsewhere.
        # local: start-up time (`jaxcomp train dynamics` parses with this module)
        from jaxcomp.checkpoint import save_checkpoint

        save_checkpoint(out / "depth", final["depth"], {
            "kind": "depth", "model": depth_model.to_dict(), "step": int(state.step),
            "source": {"init": str(Path(config.depth).resolve()),
                       "trained_by": "jaxcomp train dynamics --learn ...,depth"}})
    metrics_path = out / "metrics.jsonl"
    if metrics_path.exists() and metrics_path.stat().st_size:
        plot_fit(metrics_path, samples.groups, out / "dynamics.png")
    del jnp
    return state, rows


def fit_summary(out: str | os.PathLike) -> str:
    """One line per group of ``out/dynamics.json``, for the command line."""

    d = load_dynamics(Path(out) / "dynamics.json")
    lines = []
    for name, g in d.groups.items():
        gam = "" if g.gamma is None else f" gamma={g.gamma:.3g}"
        loss = "" if g.loss is None or not math.isfinite(g.loss) else f" loss={g.loss:.4f}"
        lines.append(f"{name}: mu={g.mu:.4f} eta={g.eta:.4f}{gam}{loss} "
                     f"({len(g.sequences)} sequences)")
    return "\n".join(lines)
