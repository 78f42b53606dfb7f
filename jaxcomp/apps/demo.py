"""The end-to-end demo: a synthetic drive recorded as a bag, replayed through the live runtime.

``jaxcomp demo`` runs the same code as ``jaxcomp replay`` and the ROS node
(:mod:`jaxcomp.runtime`), on a drive it makes itself, with nothing precomputed or faked:

1. Renders a synthetic crop-row drive with :mod:`jaxcomp.data.synth` *at the display rate*
   (30 Hz by default), so that every display tick has an exact ground-truth frame. The world
   drives with slip gains 0.9 and 0.8 (``true_mu``, ``true_eta``) while the predictor's
   default is mu = eta = 1 (the paper's Dubins car): the prediction carries a realistic model
   error.
2. Writes it as a ROS 1 bag with the TerraSentia topics (:func:`jaxcomp.data.bag.write_bag`,
   what ``jaxcomp bag`` writes): PNG CompressedImage, 32FC1 depth, odometry, the commands.
3. Replays the bag with :func:`jaxcomp.apps.replay.replay` on the simulated clock: the
   emulated link (``skip`` frames dropped, ``delay_ms`` latency, jitter) and the odometry
   channel (``odom_delay_ms``, default the video's delay; odometry is never skipped) feed the
   runtime's receiver thread, and its display ticks at ``display_hz`` from the first tick at
   which a frame has arrived (before it the operator's screen is empty), for ``seconds``. Each
   tick rolls the robot forward from the newest odometry with the commands sent up to the
   tick (commands carry no delay), renders the newest received frame's point cloud there and
   fills the holes. The replay writes ``compensated.mp4``, ``side_by_side.mp4`` and
   ``stats.json`` (:mod:`jaxcomp.runtime.outputs`).
4. On each tick (replay's ``on_tick`` hook) scores three ways of showing the tick against its
   ground truth, on the uint8 frames: ``ours`` (the runtime's compensated frame), ``last``
   (the delayed raw frame the runtime shows it from) and ``cs`` (crop-and-scale,
   :func:`jaxcomp.baselines.crop_and_scale`, of that same raw frame by the motion
   :func:`jaxcomp.baselines.predicted_motion` rolls out from the commands known at the tick,
   with the predictor's mu and eta at the tick). PSNR and SSIM, and MS-SSIM when the short
   side is >= 161 px (null below: 5-scale MS-SSIM is undefined there). The PSNR and SSIM of
   ours and last in demo.json are the replay's own (its output thread scores them into
   stats.json), so that the two files agree. A few ticks go into ``demo_grid.png`` (delayed |
   compensated | ground truth).

Options of the graph (``DemoConfig.graph``, a :class:`jaxcomp.graph.GraphSpec`; each off by
default):

* ``dynamics``: a ``dynamics.json`` of ``jaxcomp train dynamics``; mu, eta (and gamma, unless
  one is given) are its group's for the demo drive (by its name, stage or terrain, else
  ``default``: :func:`jaxcomp.graph.resolve_gains`). demo.json's ``dynamics`` says which.
* ``odom_delay_ms``: the odometry channel's latency (default: ``delay_ms``).
* ``adapt``: the runtime's online adapter (:class:`jaxcomp.runtime.OnlineAdapter`): each
  arriving frame updates (mu, eta), its prediction made from the frame received before it;
  demo.json records mu and eta per tick and the time the gains take to come within 5% of the
  world's truth and stay there, and ``adapt.png`` plots them against time (the truth dashed).
* ``inpaint``: the hole filler (:func:`jaxcomp.graph.resolve_inpainter`: push-pull by default
  or with "none", "shipped" the package's network, or a checkpoint).
* ``depth``: "sensor" (the drive's rendered depth) or a depth checkpoint (learned weights).

Outputs in ``out_dir`` (each written atomically: temp file, then rename): ``compensated.mp4``,
``side_by_side.mp4`` and ``stats.json`` (the replay's), ``demo_grid.png``, ``demo.json``
(settings, graph, stream statistics, the table's mean metrics, timing and a per-tick table)
and, with ``adapt``, ``adapt.png``. They are a stream: on Ctrl-C the videos are finalised
valid up to the last tick and demo.json says ``"complete": false``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import adapt, baselines, interrupts, metrics, pipeline
from jaxcomp._io import atomic_write_bytes, check_output, provenance, usual_mode, write_json
from jaxcomp.apps.replay import ReplayConfig, replay
from jaxcomp.data import network, synth
from jaxcomp.data.sequence import load_sequence
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError, JaxcompError
from jaxcomp.graph import GraphSpec, describe_filler
from jaxcomp.graph import load as load_graph_files
from jaxcomp.runtime.core import TIE_S, DisplayFrame, window_size
from jaxcomp.runtime.link import emulated_schedule, ground_truth_ticks
from jaxcomp.runtime.panels import PANEL_LABELS, compose_panels

__all__ = [
    "DemoConfig",
    "MS_SSIM_MIN_SIDE",
    "METHODS",
    "FORMAT",
    "run_demo",
    "summary_table",
]

FORMAT = "jaxcomp-demo/2"
# 5-scale MS-SSIM needs the short side > (11 - 1) * 2**4 (see jaxcomp.metrics.ms_ssim).
MS_SSIM_MIN_SIDE = (metrics.WIN_SIZE - 1) * 2 ** (len(metrics.MS_SSIM_WEIGHTS) - 1) + 1
# The table's rows: demo.json key, the name in the table, what it shows.
METHODS = (("compensated", "ours", "compensated"),
           ("received", "last", "delayed raw frame"),
           ("cs", "cs", "crop-and-scale"))
# Outputs of an earlier run that this one replaces (demo.mp4: the demo before the runtime).
_OUTPUTS = ("demo.json", "demo_grid.png", "adapt.png", "stats.json", "demo.mp4")


# The demo's world: held out from the shipped inpainter's training worlds (seeds 0-5 of each
# stage, eval/inpaint_table.py) and its Table II (100-105).
DEFAULT_SEED = 7

@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Settings of a demo run.

    Attributes:
      stage: crop stage of the synthetic world ("early", "middle", "late").
      width, height: image size [px].
      seconds: display time to show [s] (ticks at ``display_hz``, from the first tick that
        has a frame).
      display_hz: display (and camera) rate [Hz].
      delay_ms: one-way network latency [ms].
      skip: frames skipped between two sent frames (1 of every skip + 1 is sent).
      jitter_ms: latency jitter standard deviation [ms] (Gaussian; 0 = none).
      seed: seed of the world, the drive and the link (default :data:`DEFAULT_SEED`, a world
        the shipped inpainter was not trained on).
      graph: the compensation graph (:class:`jaxcomp.graph.GraphSpec`: depth "sensor" or a
        depth checkpoint, the hole filler, gamma, mu and eta or a dynamics file, ``adapt``);
        mu, eta are the predictor's model (with ``adapt``, where the adapter starts).
      true_mu, true_eta: slip gains of the simulated robot (the world's truth).
      grid_ticks: ticks shown in demo_grid.png.
      odom_delay_ms: latency [ms] of the odometry channel; None: ``delay_ms``.
    """

    stage: str = setting("middle", choices=tuple(synth.STAGE_PARAMS))
    width: int = setting(320, ge=32, le=4096)
    height: int = setting(180, ge=32, le=4096)
    seconds: float = setting(4.0, gt=0.0, le=3600.0)
    display_hz: float = setting(30.0, gt=0.0, le=1000.0)
    delay_ms: float = setting(250.0, ge=0.0, le=60000.0)
    skip: int = setting(5, ge=0)
    jitter_ms: float = setting(0.0, ge=0.0, le=60000.0)
    seed: int = setting(DEFAULT_SEED, ge=0)
    true_mu: float = setting(0.9, gt=0.0)
    true_eta: float = setting(0.8, gt=0.0)
    grid_ticks: int = setting(4, ge=1)
    odom_delay_ms: float | None = setting(None, ge=0.0, le=60000.0)
    graph: GraphSpec = GraphSpec()

    def __post_init__(self) -> None:
        check_fields(self, prefix="demo: ")
        if not isinstance(self.graph, GraphSpec):
            raise ConfigError(f"demo: graph must be a jaxcomp.graph.GraphSpec, got "
                              f"{type(self.graph).__name__}")
        if self.graph.depth == "net":
            raise ConfigError("demo: depth 'net' has random weights (timing only: jaxcomp "
                              "bench or replay); give sensor or a depth checkpoint")
        if self.graph.attitude == "recorded":
            raise ConfigError("demo: attitude 'recorded' is the offline evaluation's oracle; "
                              "a live feed has no recorded future")
        self.network()  # the link's own checks

    @property
    def n_ticks(self) -> int:
        """Display ticks requested."""
        return max(1, int(round(self.seconds * self.display_hz)))

    @property
    def name(self) -> str:
        """The drive's name (its sequence's, and its bag's stem)."""
        return f"demo-{self.stage}-s{self.seed}"

    def network(self) -> network.NetworkConfig:
        """The emulated link."""
        return network.NetworkConfig(
            delay_ms=float(self.delay_ms), skip=int(self.skip), jitter_ms=float(self.jitter_ms),
            seed=int(self.seed),
            odom_delay_ms=None if self.odom_delay_ms is None else float(self.odom_delay_ms))

    def replay_config(self, start_s: float):
        """The :class:`jaxcomp.apps.replay.ReplayConfig` that replays the demo's bag: this link,
        graph and gains, the display from ``start_s`` for ``seconds``, the videos and the
        replay's scores of ours and last (stats.json's, which demo.json repeats); no output
        bag."""

        return ReplayConfig(
            preset="terrasentia", stage=self.stage, fps=float(self.display_hz),
            seconds=float(self.n_ticks / self.display_hz), start_s=float(start_s),
            delay_ms=float(self.delay_ms), skip=int(self.skip),
            jitter_ms=float(self.jitter_ms), seed=int(self.seed),
            odom_delay_ms=self.odom_delay_ms, graph=self.graph, bag=False, videos=True,
            score=True)


def _drive_frames(config: DemoConfig) -> tuple[int, int]:
    """(frames to render, index of the first display tick): lead frames until the first
    frame arrives, then one frame per tick and one more (the display's last tick is one
    period before the drive's last stamp).

    Raises:
      JaxcompError: no frame arrives within the first seconds of the drive.
    """
    rate = float(config.display_hz)
    net = config.network()
    # The first arrival is the first frame's (always sent): its delay plus 4 sigma of jitter.
    lead = int(math.ceil((config.delay_ms + 4.0 * config.jitter_ms) * 1e-3 * rate - 1e-6))
    for _ in range(4):  # a jitter draw beyond 4 sigma: a longer lead
        n = lead + config.n_ticks + 1
        ts = np.arange(n, dtype=np.float64) / rate
        arrival = emulated_schedule(ts, net).frame_arrival
        if np.isfinite(arrival).any():
            first = int(np.searchsorted(ts, float(np.min(arrival)) - TIE_S, side="left"))
            if first <= lead:
                return n, first
            lead = first
    raise JaxcompError(f"demo: no frame arrives within {lead / rate:.3f} s (delay "
                       f"{config.delay_ms:g} ms, jitter {config.jitter_ms:g} ms)")


def _check_inputs(config: DemoConfig):
    """Loads (and so checks) the files the graph names (dynamics file, inpainter, depth
    checkpoint) before any work; the replay builds its graph from them."""
    return load_graph_files(config.graph)


_OPTIONAL_SETTINGS = {"dynamics": None, "odom_delay_ms": None, "adapt": False,
                      "inpaint": None}


def _settings(config: DemoConfig, loaded=None) -> dict[str, Any]:
    # demo.json's settings stay flat (the graph's fields beside the demo's own); the options
    # appear only when used, so that the default demo's demo.json keeps its layout.
    d = {k: v for k, v in dataclasses.asdict(config).items() if k != "graph"}
    g = config.graph
    d.update(gamma=g.gamma, mu=g.mu, eta=g.eta, dynamics=g.dynamics, adapt=g.adapt,
             inpaint=g.inpaint, depth=g.depth)
    d = {k: v for k, v in d.items()
         if k not in _OPTIONAL_SETTINGS or v != _OPTIONAL_SETTINGS[k]}
    inpainter = loaded.inpainter if loaded is not None else None
    return {**d, "hole_fill": describe_filler(g.inpaint, inpainter)}


# ---------------------------------------------------------------------------- the scores
@functools.partial(jax.jit, static_argnames="ms")
def _score(pred: jax.Array, truth: jax.Array, ms: bool):
    """(B,) PSNR [dB], SSIM and (with ``ms``) 5-scale MS-SSIM of uint8 batches (B, H, W, 3).

    SSIM is MS-SSIM's first scale: one pass gives both (:func:`jaxcomp.metrics.ssim` and
    :func:`jaxcomp.metrics.ms_ssim` with its weights, sharing the full-size blur, which is
    most of the cost of either)."""
    x = pred.astype(jnp.float32) / 255.0
    y = truth.astype(jnp.float32) / 255.0
    psnr = metrics.psnr(x, y)
    s, cs = metrics._ssim_cs(x, y)
    ssim = jnp.mean(s, axis=-1)
    if not ms:
        return psnr, ssim, None
    levels = [jax.nn.relu(cs)]
    for j in range(1, len(metrics.MS_SSIM_WEIGHTS)):
        x, y = metrics._avg_pool2(x), metrics._avg_pool2(y)
        s, cs = metrics._ssim_cs(x, y)
        if j < len(metrics.MS_SSIM_WEIGHTS) - 1:
            levels.append(jax.nn.relu(cs))
    levels.append(jax.nn.relu(s))
    w = jnp.asarray(metrics.MS_SSIM_WEIGHTS, jnp.float32)[:, None, None]
    return psnr, ssim, jnp.mean(jnp.prod(jnp.stack(levels) ** w, axis=0), axis=-1)


def score_frames(frames: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray | None]:
    """PSNR, SSIM and (for a short side >= :data:`MS_SSIM_MIN_SIDE`) MS-SSIM of each frame.

    Args:
      frames: (B, H, W, 3) uint8 the frames shown.
      truth: (H, W, 3) uint8 the ground truth they are scored against.

    Returns:
      {"psnr": (B,), "ssim": (B,), "ms_ssim": (B,) or None} float64.
    """
    use_ms = min(frames.shape[1:3]) >= MS_SSIM_MIN_SIDE
    p, s, m = _score(jnp.asarray(frames), jnp.asarray(np.broadcast_to(truth, frames.shape)),
                     use_ms)
    return {"psnr": np.asarray(p, np.float64), "ssim": np.asarray(s, np.float64),
            "ms_ssim": None if m is None else np.asarray(m, np.float64)}


def _finite(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


class _Ticks:
    """Replay's ``on_tick`` hook: scores ours / last / cs at each tick and keeps the grid.

    Args:
      seq: the demo's sequence (the ground truth of each tick).
      ticks: (T,) float64 the display times.
      fps: the display rate.
      grid_ticks: how many ticks go into the grid.
    """

    def __init__(self, seq, ticks: np.ndarray, fps: float, grid_ticks: int) -> None:
        self.seq = seq
        self.K = np.asarray(seq.meta.K, np.float64)
        self.commands = tuple(np.asarray(x, np.float64) for x in seq.commands())
        self.gt = ground_truth_ticks(seq.timestamps, ticks, fps)
        n = len(ticks)
        self.grid_at = set(np.unique(np.linspace(0, n - 1, min(grid_ticks, n)).round()
                                     .astype(int)).tolist())
        self.scores: dict[int, dict[str, Any]] = {}
        self.grid: list[np.ndarray] = []

    def crop_and_scale(self, df: DisplayFrame) -> np.ndarray:
        """(H, W, 3) uint8 crop-and-scale of the tick's raw frame by the motion the commands
        known at the tick predict from the frame's stamp to the tick, with its mu and eta."""
        ct, cv = self.commands
        t0, t1 = float(df.source_stamp), float(df.time)
        times, values = pipeline.command_window(ct, cv, t0, t1)
        # Padded to a multiple of 16 commands: a few compiles of the rollout, not one per tick.
        times, values = pipeline.command_window(ct, cv, t0, t1, window_size(len(times)))
        motion = baselines.predicted_motion(times, values, np.array([max(t1 - t0, 0.0)]),
                                            float(df.mu), float(df.eta))
        pred = baselines.crop_and_scale(df.raw, self.K, motion)[0]
        return np.round(pred * 255.0).astype(np.uint8)

    def __call__(self, df: DisplayFrame) -> None:
        gt = int(self.gt[df.tick])
        truth = self.seq.rgb(gt) if gt >= 0 else None
        if df.raw is not None and truth is not None:
            cs = self.crop_and_scale(df)
            got = score_frames(np.stack([df.image, df.raw, cs]), truth)
            self.scores[df.tick] = {
                f"{key}_{name}": None if got[key] is None else _finite(got[key][k])
                for key in ("psnr", "ssim", "ms_ssim")
                for k, (name, _, _) in enumerate(METHODS)}
        if df.tick in self.grid_at:
            h, w = df.image.shape[:2]
            blank = np.full((h, w, 3), 48, np.uint8)
            horizon = "" if df.horizon_s is None else f" {df.horizon_s * 1e3:.0f} ms"
            self.grid.append(compose_panels(
                (df.raw if df.raw is not None else blank, df.image,
                 truth if truth is not None else blank),
                (PANEL_LABELS[0] + horizon, PANEL_LABELS[1],
                 PANEL_LABELS[2] if truth is not None else "no ground truth")))


def _write_grid(path: Path, rows: list[np.ndarray]) -> None:
    if not rows:
        return
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))
    if not ok:
        raise JaxcompError(f"{path}: cannot encode the grid image")
    atomic_write_bytes(path, buf.tobytes())


# ---------------------------------------------------------------------------- the run
def run_demo(config: DemoConfig, out_dir: str | os.PathLike, progress: bool = True,
             sequence_dir: str | os.PathLike | None = None,
             log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Runs the demo and writes its outputs into ``out_dir`` (see the module docstring).

    demo.json is written first with ``"complete": false``, and again at the end with
    ``"complete": true``. If the run is interrupted (Ctrl-C) or fails half way, the videos are
    finalised valid up to the last tick handed over and demo.json keeps ``"complete": false``
    (``"interrupted": true`` on Ctrl-C) with the ticks done so far; a killed run leaves it so
    as well.

    Args:
      config: the settings.
      out_dir: output directory (created).
      progress: show tqdm bars.
      sequence_dir: keep the synthetic sequence there, and its bag beside it as
        ``<name>.bag`` (default: a hidden temporary folder in ``out_dir``, removed at the
        end; a leftover of a killed run is removed by the next).
      log: where to send one-line progress notes (default: nowhere).

    Returns:
      The contents of demo.json.

    Raises:
      JaxcompError: if no frame arrives within the requested time, an output cannot be
        written, or the dynamics file, the inpainter or the depth checkpoint is bad (all
        checked before any work).
    """

    t_start = time.perf_counter()
    say = log or (lambda _msg: None)
    out = check_output(Path(out_dir), "dir", what="--out")
    scratch = out / ".demo-drive.tmp"
    seq_path = Path(sequence_dir) if sequence_dir is not None else scratch / "sequence"
    bag_path = seq_path.parent / f"{config.name}.bag"
    if sequence_dir is not None:
        check_output(seq_path, "dir", what="the sequence folder")
        check_output(bag_path, "file", what="the drive's bag")
    loaded = _check_inputs(config)
    n_frames, first = _drive_frames(config)
    rate = float(config.display_hz)
    start_s = first / rate
    ticks = start_s + np.arange(config.n_ticks, dtype=np.float64) / rate

    out.mkdir(parents=True, exist_ok=True)
    usual_mode(out, directory=True)
    for name in _OUTPUTS:  # an earlier run's: the folder describes this run alone
        (out / name).unlink(missing_ok=True)
    result: dict[str, Any] = {"format": FORMAT, "complete": False, "interrupted": False,
                              "settings": _settings(config, loaded),
                              "provenance": provenance()}
    write_json(out / "demo.json", result)
    shutil.rmtree(scratch, ignore_errors=True)  # a killed run's leftover
    times: dict[str, float] = {}
    hook: _Ticks | None = None
    stats: dict[str, Any] | None = None
    try:
        scfg = synth.SynthConfig(
            stage=config.stage, width=config.width, height=config.height, n_frames=n_frames,
            rate_hz=rate, mu=config.true_mu, eta=config.true_eta, seed=config.seed,
            name=config.name)  # fmt: skip
        say(f"rendering the synthetic drive: {n_frames} frames at {rate:g} Hz, "
            f"{config.width}x{config.height}, stage {config.stage}, written as {bag_path.name}")
        t0 = time.perf_counter()
        seq_path.parent.mkdir(parents=True, exist_ok=True)
        synth.generate_sequence(scfg, seq_path, bag=bag_path, progress=progress,
                                overwrite=True)
        times["synth_s"] = time.perf_counter() - t0

        seq = load_sequence(seq_path)
        hook = _Ticks(seq, ticks, rate, config.grid_ticks)
        rcfg = config.replay_config(start_s)
        say(f"replaying {bag_path.name}: delay {config.delay_ms:g} ms, skip {config.skip}, "
            f"display {rate:g} Hz from t = {start_s:.3f} s (the first arrival) for "
            f"{config.n_ticks} ticks, simulated clock")
        t0 = time.perf_counter()
        try:
            stats = replay(rcfg, bag_path, out, progress=progress, on_tick=hook, log=say,
                           loaded=loaded)
        finally:
            times["replay_s"] = time.perf_counter() - t0
        result["complete"] = True
    except BaseException as e:
        result["interrupted"] = isinstance(e, KeyboardInterrupt)
        if not result["interrupted"]:
            result["error"] = str(e) or type(e).__name__
        raise
    finally:
        # A signal while the results are written is held until they are (demo.json then
        # says it was interrupted).
        with interrupts.deferred() as held:
            interrupts.point("finalise")
            try:
                if stats is None:
                    stats = _read_stats(out / "stats.json")  # what an interrupted replay wrote
                if stats is not None and hook is not None:
                    result.update(_summary(config, stats, hook, n_frames, start_s))
                    _write_grid(out / "demo_grid.png", hook.grid)
                    if config.graph.adapt:
                        _plot_adapt(out / "adapt.png", config, result["per_tick"])
            finally:
                shutil.rmtree(scratch, ignore_errors=True)
                if "timing" in result:
                    result["timing"].update(times)
                    result["timing"]["total_s"] = time.perf_counter() - t_start
                if held or interrupts.pending() is not None:
                    result["complete"], result["interrupted"] = False, True
                write_json(out / "demo.json", result)
    return result


def _read_stats(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _stats3(values) -> dict[str, float] | None:
    v = np.asarray([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return None
    return {"min": float(v.min()), "mean": float(v.mean()), "max": float(v.max())}


def _mean(rows: list[dict[str, Any]], key: str) -> float | None:
    v = [r[key] for r in rows if r.get(key) is not None]
    return _finite(float(np.mean(v))) if v else None


def _summary(config: DemoConfig, stats: dict[str, Any], hook: _Ticks, n_frames: int,
             start_s: float) -> dict[str, Any]:
    """demo.json's results from the replay's stats and the hook's scores (also partial)."""
    rate = float(config.display_hz)
    rows = stats.get("per_tick", [])
    per_tick = []
    for r in rows:
        row = {"tick": r["tick"], "time_s": r["time_s"], "frame_shown": r["source_index"],
               "gt_frame": r.get("gt_index"), "horizon_ms": r["horizon_ms"],
               "age_ms": r["age_ms"], "stale": r["stale"],
               "odom_frame": None if r["odom_stamp"] is None else
               int(round(r["odom_stamp"] * rate)),
               "mu": r["mu"], "eta": r["eta"]}
        row.update(hook.scores.get(r["tick"], {f"{k}_{n}": None for k in
                                               ("psnr", "ssim", "ms_ssim")
                                               for n, _, _ in METHODS}))
        # Ours and last as the replay scored them (stats.json): one number in both files.
        for name, theirs in (("compensated", "compensated"), ("received", "raw")):
            for k in ("psnr", "ssim"):
                if f"{k}_{theirs}" in r:
                    row[f"{k}_{name}"] = r[f"{k}_{theirs}"]
        per_tick.append(row)
    # Scored: SSIM is always finite; PSNR is infinite (null) where a frame equals its ground
    # truth exactly (a frame shown at its own capture time), and left out of the PSNR means.
    scored = [r for r in per_tick if r["ssim_compensated"] is not None]
    shown = [r for r in per_tick if r["frame_shown"] is not None]
    st = stats.get("stream", {})
    odom_delay = config.delay_ms if config.odom_delay_ms is None else config.odom_delay_ms
    lead = [(r["odom_stamp"] - r["source_stamp"]) * 1e3 for r in rows
            if r["odom_stamp"] is not None and r["source_stamp"] is not None]
    stream = {
        "ticks": config.n_ticks, "ticks_done": len(per_tick), "ticks_scored": len(scored),
        "first_tick_time_s": start_s, "clock": "simulated",
        "frames_rendered": n_frames, "frames_sent": st.get("frames_sent"),
        "frames_arrived": st.get("frames_arrived_in_replay"),
        "frames_prepared": st.get("frames_prepared"),
        "received_frames_shown": len({r["frame_shown"] for r in shown}),
        "future_frames_per_call": 1,
        "stale_ticks": sum(bool(r["stale"]) for r in per_tick),
        "horizon_ms": _stats3(r["horizon_ms"] for r in shown),
        "age_ms": _stats3(r["age_ms"] for r in shown),
        "odometry": {"delay_ms": float(odom_delay), "lead_ms": _stats3(lead),
                     "note": "the rollout starts from the newest odometry that has arrived, "
                             "this far ahead of the shown image (never skipped)"},
    }
    use_ms = min(config.width, config.height) >= MS_SSIM_MIN_SIDE
    metric = {name: {k: _mean(scored, f"{k}_{name}") for k in ("psnr", "ssim", "ms_ssim")}
              for name, _, _ in METHODS}
    t = stats.get("timing", {})
    compile_s = t.get("compile_s") or {}
    display, prepare = t.get("display_ms") or {}, t.get("prepare_ms") or {}
    timing = {
        "compile_s": float(sum(compile_s.values())), "compile": compile_s,
        "call_ms_median": display.get("p50"), "frame_ms": display.get("p50"),
        "display_ms_p95": display.get("p95"), "receiver_ms_median": prepare.get("p50"),
        "note": "compile: the receiver and display stages (and the adapter), before the first "
                "tick; call = frame: the display stage per tick (one future frame: rollout, "
                "render, fill); receiver: decode, depth and point cloud per arrived frame",
    }
    res: dict[str, Any] = {
        "graph": stats.get("graph"),
        "link": stats.get("link"),
        "stream": stream,
        "metrics": metric,
        "metrics_note": (
            "means over the ticks that show a frame, of the displayed uint8 frames against the "
            "ground-truth frame of each tick: compensated = ours (the runtime's display), "
            "received = last (the delayed raw frame it shows), cs = crop-and-scale of that "
            "frame by the commands known at the tick, with the tick's mu and eta; PSNR leaves "
            "out ticks where the frame equals the ground truth (infinite PSNR); "
            + ("MS-SSIM is 5-scale" if use_ms else
               f"MS-SSIM is null: it needs a short side >= {MS_SSIM_MIN_SIDE} px")),
        "timing": timing,
    }
    graph = stats.get("graph") or {}
    if "dynamics" in graph:
        res["dynamics"] = graph["dynamics"]
    files = {"compensated": "compensated.mp4", "side_by_side": "side_by_side.mp4",
             "grid": "demo_grid.png", "stats": "stats.json", "json": "demo.json"}
    if config.graph.adapt:
        files["adapt_plot"] = "adapt.png"
        res["adapt"] = _adapt_summary(config, stats, per_tick)
    res["files"] = files
    res["per_tick"] = per_tick
    return res


def _adapt_summary(config: DemoConfig, stats: dict[str, Any], per_tick: list[dict[str, Any]]
                   ) -> dict[str, Any]:
    rows = [r for r in per_tick if r["mu"] is not None]
    mus = np.array([r["mu"] for r in rows])
    etas = np.array([r["eta"] for r in rows])
    truth = (float(config.true_mu), float(config.true_eta))
    k = adapt.converged_at(mus, etas, *truth) if rows else None
    frames = [f for f in stats.get("per_frame", []) if "adapt_verdict" in f]
    ms = [f["adapt_ms"] for f in frames if f.get("adapt_ms") is not None]
    a = stats.get("adapt") or {}
    g = stats.get("graph") or {}
    start = a.get("start") or {"mu": g.get("mu"), "eta": g.get("eta")}
    return {
        "start": start, "truth": {"mu": truth[0], "eta": truth[1]},
        "final": {"mu": float(mus[-1]), "eta": float(etas[-1])} if rows else None,
        "converged_time_s": None if k is None else rows[k]["time_s"],
        "converged_note": "display time of the first tick from which mu and eta both stay "
                          "within 5% of the world's truth to the end (null: not at the end)",
        "updates": len(frames),
        "rejected": sum(f["adapt_verdict"] != "accepted" for f in frames),
        "update_ms_median": float(np.median(ms)) if ms else None,
        "update_ms_p95": float(np.percentile(ms, 95)) if ms else None,
        "per_update": [{"frame": f["index"], "source": f["adapt_source"],
                        "drive_s": f["stamp"], "arrival_s": f["arrival"], "mu": f["mu"],
                        "eta": f["eta"], "loss": f.get("adapt_loss"),
                        "verdict": f["adapt_verdict"], "ms": f.get("adapt_ms")}
                       for f in frames],
    }


def _plot_adapt(path: Path, config: DemoConfig, per_tick: list[dict[str, Any]]) -> None:
    rows = [r for r in per_tick if r["mu"] is not None]
    if not rows:
        return
    adapt.plot_gains(path, [{"t": [r["time_s"] for r in rows], "mu": [r["mu"] for r in rows],
                             "eta": [r["eta"] for r in rows], "label": "adapted"}],
                     (float(config.true_mu), float(config.true_eta)),
                     title="jaxcomp demo --adapt: mu, eta per display tick")


# ---------------------------------------------------------------------------- the table
def summary_table(result: dict[str, Any]) -> str:
    """A short human-readable summary of :func:`run_demo`'s result: what ran, and ours /
    last / cs on the drive."""
    s, st, m, t = result["settings"], result["stream"], result["metrics"], result["timing"]
    g = result.get("graph") or {}

    def fmt(v, spec):
        return "n/a" if v is None else format(v, spec)

    fill = g.get("hole_fill") or s["hole_fill"]
    if fill["source"] == "push-pull":
        fill_text = "push-pull"
    elif fill["source"] == "shipped":
        fill_text = f"the shipped {fill.get('model')} network"
    else:
        fill_text = f"{fill['source']} ({fill.get('model')} network)"
    depth = (g.get("depth") or {}).get("source", s["depth"])
    if "dynamics" in result:
        d = result["dynamics"]
        dyn = (f"dynamics {d['file']}: group {d['group']}: mu {d['mu']:.4g}, eta "
               f"{d['eta']:.4g}, gamma {d['gamma']:.3g} (gamma {d['gamma_from']})")
    else:
        dyn = (f"dynamics mu {g.get('mu', s['mu']):.4g}, eta {g.get('eta', s['eta']):.4g} "
               f"(--mu/--eta), gamma {fmt(g.get('gamma'), '.3g')}")
    lines = [
        f"jaxcomp demo: stage {s['stage']}, {s['width']}x{s['height']}, delay {s['delay_ms']:g} ms,"
        f" skip {s['skip']}, seed {s['seed']}, {st['ticks_done']}/{st['ticks']} ticks at "
        f"{s['display_hz']:g} Hz (bag replayed through the runtime, simulated clock)",
        f"  depth {depth}; hole filler {fill_text}; {dyn}; the world drives with "
        f"{s['true_mu']:g}, {s['true_eta']:g}",
    ]
    if st["horizon_ms"] is not None:
        o = st["odometry"]
        lines.append(
            f"  horizon {st['horizon_ms']['min']:.0f}-{st['horizon_ms']['max']:.0f} ms "
            f"(mean {st['horizon_ms']['mean']:.0f}) from {st['received_frames_shown']} received "
            f"frames; odometry channel {o['delay_ms']:g} ms")
    lines.append(f"  {'':24s} {'PSNR dB':>8s} {'SSIM':>7s} {'MS-SSIM':>8s}")
    for key, label, what in METHODS:
        r = m[key]
        lines.append(f"  {label + ' (' + what + ')':24s} {fmt(r['psnr'], '8.2f')} "
                     f"{fmt(r['ssim'], '7.4f')} {fmt(r['ms_ssim'], '8.4f'):>8s}")
    lines.append(
        f"  compile {t['compile_s']:.1f} s; display {fmt(t['call_ms_median'], '.1f')} ms per "
        f"tick, receiver {fmt(t['receiver_ms_median'], '.1f')} ms per frame; synth "
        f"{t.get('synth_s', math.nan):.1f} s, replay {t.get('replay_s', math.nan):.1f} s, "
        f"total {t.get('total_s', math.nan):.1f} s")
    if "adapt" in result:
        a = result["adapt"]
        fin, tr = a["final"] or {"mu": math.nan, "eta": math.nan}, a["truth"]
        conv = ("not within 5% of the truth at the end" if a["converged_time_s"] is None else
                f"within 5% of the truth from t = {a['converged_time_s']:.2f} s on")
        lines.append(
            f"  adapt: mu {a['start']['mu']:.3f} -> {fin['mu']:.3f}, eta {a['start']['eta']:.3f}"
            f" -> {fin['eta']:.3f} (truth {tr['mu']:g}, {tr['eta']:g}); {conv}; "
            f"{a['updates']} updates ({a['rejected']} rejected), "
            f"{fmt(a['update_ms_median'], '.1f')} ms median per update")
    return "\n".join(lines)
