"""``replay``: a recorded drive through the delayed link and the live runtime, scored.

:func:`replay` plays a source (:mod:`jaxcomp.runtime.sources`: a bag or a sequence) through a
link (:mod:`jaxcomp.runtime.link`: the emulator, or a recorded latency trace) into a
:class:`~jaxcomp.runtime.core.Runtime`, ticks its display at ``fps`` from the source's first
stamp (or ``start_s`` after it) to its last, and hands every frame to the
:class:`~jaxcomp.runtime.outputs.OutputWriter` (videos, bag, scores). It writes into ``out_dir``:

* ``compensated.mp4``, ``side_by_side.mp4`` and ``out.bag`` (``out_bag/``, a folder, with
  ``ros2``): see :mod:`jaxcomp.runtime.outputs`;
* ``stats.json`` (format ``jaxcomp-replay/1``): the settings, the source, the link, per display
  frame its time, source stamp, delay, age, horizon, staleness, ground-truth frame and the
  PSNR / SSIM of the compensated and the delayed raw frame against it, and (under "timing") its
  stage timings and latency; per received frame its arrival, decode / receiver-stage / adapter
  times; summary percentiles; the mean scores and the PSNR gain of compensated over raw.

**Clocks.** By default the display runs on simulated time: before each tick every event up to
it is handed over and the receiver has prepared every frame that arrived, so that processing
takes no time. The frames are those a fast enough machine shows in real time, identical on
every run (the timings in stats.json are measured, but nothing depends on them). With
``realtime`` a feeder thread delivers the events on the wall clock, the receiver prepares
frames as they come (skipping to the newest when it falls behind), and the display loop
sleeps until each tick and renders whatever is ready; a tick it reaches after the next one was
due is dropped (the previous frame is repeated in the videos), one emitted more than a period
late is late, and the latency from tick to emitted frame is measured. Scoring and encoding
run on the output thread either way.

**Interrupts and errors.** The outputs are a stream: stats.json is written first with
``"complete": false``; on Ctrl-C (or any error, a full disk among them) the videos and the bag
are finalised, valid up to the last frame handed over, and stats.json keeps ``"complete":
false`` (``"interrupted": true``, or the ``"error"``) with the ticks done; a finished run
rewrites it with ``"complete": true``. A run stopped before its first display tick (during
the compilation or while the writers open) leaves no video and no bag, only that stats.json.
A signal is acted on at the run's safe points (:mod:`jaxcomp.interrupts`: after the
compilation, each display tick); while the outputs are closed it is held until they are. An
earlier run's outputs, and the temporary files a killed one left, are removed when a run
starts.

A display tick's ground truth is the source frame within half a display period of it (the
nearest), else none; ticks without one, and ticks before the first frame arrives, are not
scored.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sys
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from jaxcomp import interrupts
from jaxcomp._io import check_output, provenance, usual_mode, write_json
from jaxcomp._progress import tqdm
from jaxcomp.data import network
from jaxcomp.data.bag.config import PRESETS, Topics
from jaxcomp.data.gains import DEFAULT_GROUP
from jaxcomp.data.sequence.schema import STAGES, TERRAIN_PATTERN
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError, JaxcompError
from jaxcomp.graph import DEPTH_NET_SHORT_SIDE, Graph, GraphSpec, Loaded
from jaxcomp.graph import build as build_graph
from jaxcomp.graph import load as load_graph_files
from jaxcomp.runtime import link
from jaxcomp.runtime.core import (
    TIE_S,
    DisplayFrame,
    Runtime,
    RuntimeConfig,
    SimClock,
    WallClock,
    background_thread,
    decode_rgb,
    window_size,
)
from jaxcomp.runtime.link import FrameCache, LinkPlayer, LinkSchedule, ground_truth_ticks
from jaxcomp.runtime.outputs import BagSink, OutputWriter, remove_partials
from jaxcomp.runtime.sources import ReplaySource, open_source

__all__ = ["ReplayConfig", "Graph", "load_graph", "replay", "summary_table", "FORMAT",
           "DEPTH_NET_SHORT_SIDE"]

FORMAT = "jaxcomp-replay/1"


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """Settings of a replay (the options of ``jaxcomp replay``).

    Attributes:
      preset, topics: a bag's topics (see ``jaxcomp extract``); not for a sequence.
      stage, terrain: a bag's crop stage and terrain (its ``dynamics`` group); a sequence has
        its own.
      fps: display rate [Hz].
      seconds: replay at most this much of the source [s] (None: all of it).
      start_s: the first display tick, this long after the source's first stamp [s] (None: at
        it); ``seconds`` counts from there. Events before it are handed over at the first
        tick (``jaxcomp demo`` starts at the first frame's arrival).
      delay_ms, skip, jitter_ms, jitter, burst_rate_hz, burst_mean_s, reorder, seed: the
        emulated link (:class:`jaxcomp.data.network.NetworkConfig`; ``reorder`` lets frames
        overtake each other).
      odom_delay_ms: latency of the odometry channel [ms] (None: ``delay_ms``; odometry is
        never skipped or lost).
      latency_trace: a ``send_time_s,delay_ms`` CSV replacing the emulator's delay, jitter and
        bursts (:mod:`jaxcomp.runtime.link`).
      realtime: pace against the wall clock (default: simulated time).
      graph: the compensation graph (:class:`jaxcomp.graph.GraphSpec`: depth, hole filler,
        gamma, the slip gains or a dynamics file, online adaptation).
      ros2: write the bag as ROS 2 (``out_bag/``) instead of ROS 1 (``out.bag``).
      bag_images: "rgb8" Image or "jpeg" CompressedImage in the bag.
      bag: write the bag at all.
      videos: write the two videos.
      score: score every display frame against its ground truth (PSNR, SSIM) on the output
        thread; off for wall-clock timing on a small CPU, where it competes with the display.
    """

    preset: str | None = setting(None, choices=tuple(PRESETS))
    topics: Topics | None = None
    stage: str | None = setting(None, choices=STAGES)
    terrain: str | None = setting(None, pattern=TERRAIN_PATTERN)
    fps: float = setting(30.0, gt=0.0, le=1000.0)
    seconds: float | None = setting(None, gt=0.0, le=86400.0)
    start_s: float | None = setting(None, ge=0.0, le=86400.0)
    delay_ms: float = setting(250.0, ge=0.0, le=60000.0)
    skip: int = setting(5, ge=0, le=100000)
    jitter_ms: float = setting(0.0, ge=0.0, le=60000.0)
    jitter: str = setting("gaussian", choices=("gaussian", "uniform"))
    burst_rate_hz: float = setting(0.0, ge=0.0, le=1000.0)
    burst_mean_s: float = setting(0.0, ge=0.0, le=3600.0)
    reorder: bool = False
    seed: int = setting(0, ge=0)
    odom_delay_ms: float | None = setting(None, ge=0.0, le=60000.0)
    latency_trace: str | None = setting(None, kind="str")
    realtime: bool = False
    graph: GraphSpec = GraphSpec()
    ros2: bool = False
    bag_images: str = setting("rgb8", choices=("rgb8", "jpeg"))
    bag: bool = True
    videos: bool = True
    score: bool = True

    def __post_init__(self) -> None:
        check_fields(self, prefix="replay: ")
        if self.latency_trace is not None:
            object.__setattr__(self, "latency_trace", os.fspath(self.latency_trace))
        if not isinstance(self.graph, GraphSpec):
            raise ConfigError(f"replay: graph must be a jaxcomp.graph.GraphSpec, got "
                              f"{type(self.graph).__name__}")
        if self.graph.attitude == "recorded":
            raise ConfigError("replay: attitude 'recorded' is the offline evaluation's oracle; "
                              "a live feed has no recorded future (jaxcomp eval offline)")
        if self.latency_trace is not None and (self.jitter_ms or self.burst_rate_hz
                                               or self.burst_mean_s):
            raise ConfigError("replay: a latency trace replaces jitter and bursts (drop "
                              "--jitter-ms / --burst-*)")
        self.network()  # the link's own checks

    def network(self) -> network.NetworkConfig:
        """The emulated link."""
        return network.NetworkConfig(
            delay_ms=float(self.delay_ms), skip=int(self.skip), jitter_ms=float(self.jitter_ms),
            jitter=self.jitter, burst_rate_hz=float(self.burst_rate_hz),
            burst_mean_s=float(self.burst_mean_s), keep_order=not self.reorder,
            seed=int(self.seed),
            odom_delay_ms=None if self.odom_delay_ms is None else float(self.odom_delay_ms))


def _percentiles(values) -> dict[str, float | None]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], np.float64)
    if v.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p95": None, "p99": None, "max": None}
    return {"n": int(v.size), "mean": float(v.mean()), "p50": float(np.percentile(v, 50)),
            "p95": float(np.percentile(v, 95)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def _schedule(config: ReplayConfig, timestamps: np.ndarray, t_end: float) -> LinkSchedule:
    """The link over the source; a latency trace must cover the frames sent by ``t_end``.

    Raises:
      JaxcompError: a trace that ends before the replayed part of the source (its last delay
        would be held over the rest, a link nobody recorded).
    """
    net = config.network()
    if config.latency_trace is None:
        return link.emulated_schedule(timestamps, net)
    trace = link.load_latency_trace(config.latency_trace)
    ts = np.asarray(timestamps, np.float64)
    span = float(ts[ts <= t_end + TIE_S][-1] - ts[0])
    rows = trace.send_time
    # The last row stands for the packets until the next one would have been sent.
    step = float(np.median(np.diff(rows))) if rows.size > 1 else 0.0
    covered = float(rows[-1]) + max(step, float(np.median(np.diff(ts))))
    if covered + 1e-9 < span:
        raise JaxcompError(
            f"{trace.path}: the latency trace covers {covered:.3f} s, less than the "
            f"{span:.3f} s of source replayed; record a longer trace or replay less of the "
            "source")
    return link.trace_schedule(timestamps, trace, skip=config.skip, keep_order=not config.reorder,
                          odom=net if config.odom_delay_ms is not None else None)


def _window(source: ReplaySource, schedule: LinkSchedule, ticks: np.ndarray) -> int:
    """The command window the display (and the adapter) needs over this replay: the commands
    from the pose each tick rolls out from to the tick (one compile)."""
    ts = source.timestamps
    ct = np.asarray(source.commands[0], np.float64)
    odom = network.latest_odometry(schedule.odom_arrival, ticks + TIE_S)
    order = np.argsort(schedule.frame_arrival, kind="stable")
    arr = schedule.frame_arrival[order]
    newest = np.maximum.accumulate(order)
    k = np.searchsorted(arr, ticks + TIE_S, side="right") - 1
    shown = np.where(k >= 0, newest[np.maximum(k, 0)], -1)
    start = np.maximum(odom, shown)
    ok = start >= 0
    t0 = ts[np.maximum(start, 0)]
    i0 = np.maximum(np.searchsorted(ct, t0, side="right") - 1, 0)
    i1 = np.maximum(np.searchsorted(ct, ticks, side="right"), i0 + 1)
    need = int((i1 - i0)[ok].max()) if ok.any() else 1
    # The adapter's spans: from one arrived frame to the next.
    got = np.sort(np.unique(order[np.isfinite(arr)]))
    if got.size > 1:
        a0 = np.maximum(np.searchsorted(ct, ts[got[:-1]], side="right") - 1, 0)
        a1 = np.maximum(np.searchsorted(ct, ts[got[1:]], side="right"), a0 + 1)
        need = max(need, int((a1 - a0).max()))
    return window_size(need)


def load_graph(config: ReplayConfig, meta, camera, log: Callable[[str], None] | None = None):
    """Deprecated: :func:`jaxcomp.graph.build` of ``config.graph`` (removed in 0.3)."""

    warnings.warn("jaxcomp.apps.replay.load_graph is deprecated: use jaxcomp.graph.build",
                  DeprecationWarning, stacklevel=2)
    return build_graph(config.graph, camera.height, camera.width, meta,
                       warn=log or (lambda _m: None))


def replay(config: ReplayConfig, src: str | os.PathLike, out_dir: str | os.PathLike,
           progress: bool = True, on_tick: Callable[[DisplayFrame], None] | None = None,
           log: Callable[[str], None] | None = None, loaded: Loaded | None = None
           ) -> dict[str, Any]:
    """Replays ``src`` through the link and the runtime; writes the outputs into ``out_dir``.

    Args:
      config: the settings.
      src: a ``jaxcomp-sequence/1`` directory, a ROS 1 ``.bag`` or a ROS 2 bag folder.
      out_dir: the output folder (created; its outputs are replaced).
      progress: show a tqdm bar over the display frames.
      on_tick: called on the display thread with each frame after it is handed to the
        outputs (an exception from it stops the replay like Ctrl-C, with the outputs
        finalised).
      log: where one-line notes go (default: nowhere).
      loaded: ``jaxcomp.graph.load(config.graph)`` done already (a caller that checked its
        inputs before long work), else loaded here.

    Returns:
      The contents of stats.json.

    Raises:
      JaxcompError (one line): a source, trace, checkpoint or dynamics file that cannot be
        used, an output that cannot be written, a source too short for one display frame or
        whose frames never arrive; all checked before the first frame.
    """
    t_start = time.perf_counter()
    say = log or (lambda _m: None)
    out = check_output(Path(out_dir), "dir", what="--out")
    bag_name = "out_bag" if config.ros2 else "out.bag"
    if config.bag:
        check_output(out / bag_name, "dir" if config.ros2 else "file", what="the bag")
    if config.latency_trace is not None:
        link.load_latency_trace(config.latency_trace)  # refused before the source is read
    source = open_source(src, preset=config.preset, topics=config.topics,
                         use_depth=config.graph.depth == "sensor", stage=config.stage,
                         terrain=config.terrain)
    try:
        cam = source.camera
        if loaded is not None and loaded.spec != config.graph:
            raise ValueError("replay: loaded was made from another GraphSpec than config.graph")
        loaded = loaded or load_graph_files(config.graph)
        _check_group(config, loaded.dynamics)
        graph = build_graph(loaded, cam.height, cam.width, source.meta, warn=say)
        if "dynamics" in graph.provenance:
            say(dynamics_line(graph.provenance["dynamics"]))
        return _run(config, source, graph, out, bag_name, progress, on_tick, say, t_start)
    finally:
        source.close()


def dynamics_line(d: dict[str, Any]) -> str:
    """The one line a run with a dynamics file prints: the file, its group and the values
    used (``Graph.provenance["dynamics"]``)."""
    return (f"dynamics {d['file']}: group {d['group']}: mu {d['mu']:.4g}, eta {d['eta']:.4g}, "
            f"gamma {d['gamma']:.3g} (gamma {d['gamma_from']})")


def _check_group(config, dynamics) -> None:
    """Refuses a ``terrain`` given for a bag (``config.terrain``) that the dynamics file,
    grouped by terrain, has no group for: the run would fall back to the ``default`` group
    unsaid. (A stage is no such choice: every stage falls back to ``default`` by design, and
    ``jaxcomp demo`` names its own.)

    Raises:
      JaxcompError: one line naming the file and its groups.
    """
    if dynamics is None or dynamics.group_by != "terrain":
        return
    key = config.terrain
    named = sorted(set(dynamics.groups) - {DEFAULT_GROUP})
    if key is None or not named or key in dynamics.groups:
        return
    raise JaxcompError(
        f"--terrain {key}: {dynamics.path or 'the dynamics file'} has no such group (it "
        f"groups by terrain: {', '.join(named)}, and {DEFAULT_GROUP}); give one of them, or "
        f"leave --terrain out for {DEFAULT_GROUP}")


_OUTPUTS = ("compensated.mp4", "side_by_side.mp4", "out.bag", "out_bag")


def _run(config: ReplayConfig, source: ReplaySource, graph: Graph, out: Path, bag_name: str,
         progress: bool, on_tick, say, t_start: float) -> dict[str, Any]:
    ts = source.timestamps
    where = str(source.path)
    if ts.size < 2:
        raise JaxcompError(f"{where}: {ts.size} frame(s): a replay needs at least 2")
    if graph.use_sensor_depth and not source.has_depth:
        raise JaxcompError(f"{where}: --depth sensor, but the source has no depth (give --depth "
                           "net or a depth checkpoint)")
    fps = float(config.fps)
    t_first = float(ts[0]) + (config.start_s or 0.0)
    duration = float(ts[-1]) - t_first
    if config.start_s is not None and duration <= 0:
        raise JaxcompError(f"{where}: start_s {config.start_s:g} s is past the source's "
                           f"{float(ts[-1] - ts[0]):.3f} s")
    if config.seconds is not None:
        duration = min(duration, float(config.seconds))
    n_ticks = int(round(duration * fps))
    if n_ticks < 1:
        raise JaxcompError(f"{where}: {duration:.3f} s of source is less than one display "
                           f"period at {fps:g} FPS")
    ticks = t_first + np.arange(n_ticks, dtype=np.float64) / fps
    t_end = float(ticks[-1])
    schedule = _schedule(config, ts, t_end)
    arrived = np.isfinite(schedule.frame_arrival) & (schedule.frame_arrival <= t_end + TIE_S)
    if not arrived.any():
        raise JaxcompError(f"{where}: no frame arrives within the {duration:.3f} s replayed "
                           f"(delay {config.delay_ms:g} ms)")
    gt = ground_truth_ticks(ts, ticks, fps)
    cam = source.camera
    window = _window(source, schedule, ticks)
    rcfg = RuntimeConfig(fps=fps, expected_interval_s=schedule.expected_interval,
                         command_window=window, sync=not config.realtime)
    clock = WallClock(float(ticks[0])) if config.realtime else SimClock(float(ticks[0]))

    out.mkdir(parents=True, exist_ok=True)
    usual_mode(out, directory=True)
    for name in _OUTPUTS:  # an earlier run's: the folder describes this run alone
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)
    remove_partials(out, _OUTPUTS)  # what an interrupted or killed run left
    stats: dict[str, Any] = {
        "format": FORMAT, "complete": False, "interrupted": False,
        "settings": _settings(config), "source": source.describe(), "link": schedule.model,
        "graph": {**graph.provenance, "command_window": window},
        "clock": _clock_note(config.realtime),
        "provenance": provenance(data=[str(source.path)]),
    }
    write_json(out / "stats.json", stats)

    runtime = Runtime(cam, graph.config, graph.params, rcfg,
                      use_sensor_depth=graph.use_sensor_depth,
                      adapt_from=graph.gains if config.graph.adapt else None, clock=clock,
                      robot=graph.robot)
    cache = FrameCache(source.frames(), LinkPlayer.frame_needs(schedule, t_end, gt, ts.size)
                       + _first_need(schedule, t_end, ts.size))
    player = LinkPlayer(source, schedule, runtime, cache, t_end)

    def gt_image(i: int) -> np.ndarray:
        return decode_rgb(cache.get(i).rgb, f"{source.path}: frame {i}")

    def make_bag() -> BagSink:
        return BagSink(out / bag_name, cam, ros2=config.ros2, images=config.bag_images)

    writer = None
    feeder = None
    counts: dict[str, int] = {}
    compile_s: dict[str, float] = {}
    done = 0
    try:
        say(f"compiling the receiver and display stages ({cam.width}x{cam.height}, depth "
            f"{graph.provenance['depth']['source']}, filler "
            f"{graph.provenance['hole_fill']['source']})")
        first = int(np.flatnonzero(arrived)[np.argmin(schedule.frame_arrival[arrived])])
        interrupts.point("compile")
        compile_s = runtime.warmup(cache.get(first))
        _safe_point()  # a signal during the compilation stops the run here
        # Constructed inside the guarded region: an interrupt while the files open removes
        # them (the constructor does, before writer is set).
        writer = OutputWriter(out, cam, fps, gt_image, bag=make_bag if config.bag else None,
                              videos=config.videos, score=config.score)
        bar = tqdm(total=n_ticks, desc="replay", unit="frame", disable=not progress)
        try:
            if config.realtime:
                feeder = _Feeder(player, clock)
                clock.start(float(ticks[0]))
                feeder.start()
            period = 1.0 / fps
            for k, tau in enumerate(ticks):
                # The main thread polls: the feeder and the output thread never see signals.
                interrupts.checkpoint("work")
                if config.realtime:
                    feeder.check()
                    due = clock.wall(tau)
                    if time.perf_counter() > due + period:
                        df = runtime.dropped(float(tau), due)
                    else:
                        clock.sleep_until(float(tau))
                        df = runtime.tick(float(tau), due)
                else:
                    player.run_until(float(tau))
                    clock.sleep_until(float(tau))
                    df = runtime.tick(float(tau))
                writer.put(df, int(gt[k]))
                done = k + 1
                bar.update(1)
                if on_tick is not None:
                    on_tick(df)
        finally:
            bar.close()
    except BaseException as e:
        stats["interrupted"] = isinstance(e, KeyboardInterrupt)
        stats["error"] = None if stats["interrupted"] else _error_text(e)
        raise
    finally:
        # A signal while the outputs are finalised is held back until they are: a video or a
        # bag cut off there would not be valid, and threads still inside XLA at exit abort.
        stopped = sys.exc_info()[1] is not None
        with interrupts.deferred() as held:
            interrupts.point("finalise")
            if feeder is not None:
                feeder.stop()
            runtime.close()
            try:
                if writer is not None and stopped and done == 0:
                    writer.discard()  # stopped before the first tick: no empty files
                    writer = None
                elif writer is not None:
                    try:
                        counts = writer.close()
                    except BaseException as e:  # the output thread's error (a full disk)
                        stopped = True
                        counts = dict(writer.counts)  # what was closed all the same
                        stats["error"] = _error_text(e)
                        raise
            finally:
                stats.update(_results(runtime, writer, schedule, n_ticks, done, compile_s,
                                      counts, config, bag_name, t_start, t_end))
                if held or interrupts.pending() is not None:
                    stats["interrupted"] = True
                if not stopped and not stats["interrupted"]:
                    stats["complete"] = True
                write_json(out / "stats.json", stats)
    return stats


def _error_text(e: BaseException) -> str:
    """One line for stats.json: ``PATH: REASON`` for an OSError (as the CLI prints it)."""
    if isinstance(e, OSError) and e.filename:
        return f"{e.filename}: {e.strerror or e}"
    return str(e) or type(e).__name__


def _safe_point() -> None:
    """Raises :class:`jaxcomp.interrupts.Interrupted` if a signal is pending (a safe point
    that the test hook does not count)."""
    if interrupts.pending() is not None:
        raise interrupts.Interrupted(interrupts.pending())


def _first_need(schedule: LinkSchedule, t_end: float, n: int) -> np.ndarray:
    """One extra read of the first frame that arrives (the warm-up compiles on it)."""
    need = np.zeros(n, np.int64)
    arr = schedule.frame_arrival
    ok = np.isfinite(arr) & (arr <= t_end + TIE_S)
    need[int(np.flatnonzero(ok)[np.argmin(arr[ok])])] = 1
    return need


class _Feeder:
    """The robot and the link on the wall clock: a thread that sleeps until each event."""

    def __init__(self, player: LinkPlayer, clock: WallClock) -> None:
        self.player, self.clock = player, clock
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="jaxcomp-link", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _work(self) -> None:
        try:
            background_thread()
            while not self._stop.is_set():
                t = self.player.next_time()
                if t is None:
                    return
                while not self._stop.is_set() and self.clock.now() < t:
                    time.sleep(min(max(self.clock.wall(t) - time.perf_counter(), 0.0), 0.02))
                if not self._stop.is_set():
                    self.player.run_until(self.clock.now())
        except BaseException as e:
            self._error = e

    def check(self) -> None:
        if self._error is not None:
            raise self._error

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=60)


def _settings(config: ReplayConfig) -> dict[str, Any]:
    d = dataclasses.asdict(config)
    d["topics"] = None if config.topics is None else dataclasses.asdict(config.topics)
    return d


def _clock_note(realtime: bool) -> dict[str, str]:
    if realtime:
        return {"kind": "realtime", "note": "paced against the wall clock: the receiver and "
                "the display run as fast as they can; late, dropped and latency are measured"}
    return {"kind": "simulated", "note": "processing takes no simulated time: every frame "
            "that arrived by a tick is prepared before it (what a fast enough machine shows in "
            "real time); deterministic; timings are measured but change nothing"}


def _mean(rows, key) -> float | None:
    v = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(v)) if v else None


def _results(runtime: Runtime, writer: OutputWriter | None, schedule: LinkSchedule,
             n_ticks: int, done: int, compile_s: dict, counts: dict, config: ReplayConfig,
             bag_name: str, t_start: float, t_end: float) -> dict[str, Any]:
    rows = writer.rows if writer is not None else []
    frames = list(runtime.receiver.records)
    shown = [r for r in rows if r["source_index"] is not None]
    # Scored: the ticks with scores (SSIM is always finite; PSNR is infinite, null, where a
    # frame equals its ground truth exactly, and left out of the PSNR means and gains).
    scored = [r for r in rows if r["ssim_compensated"] is not None]
    gains = [r["psnr_compensated"] - r["psnr_raw"] for r in scored
             if r["psnr_compensated"] is not None and r["psnr_raw"] is not None]
    status = [f.get("status") for f in frames]
    stream = {
        "ticks": n_ticks, "ticks_done": len(rows), "ticks_handed_over": done,
        "ticks_with_frame": len(shown),
        "ticks_with_ground_truth": sum(r["gt_index"] is not None for r in rows),
        "ticks_scored": len(scored),
        "stale_ticks": sum(bool(r["stale"]) for r in rows),
        "dropped_ticks": sum(bool(r["dropped"]) for r in rows),
        "late_ticks": sum(bool(r["late"]) for r in rows),
        "frames_in_source": int(schedule.frame_arrival.size), "frames_sent": schedule.n_sent,
        "frames_arrived": schedule.n_arrived,
        "frames_arrived_in_replay": int(np.sum(schedule.frame_arrival <= t_end + TIE_S)),
        "frames_received": len(frames),
        "frames_prepared": status.count("prepared"),
        "frames_dropped_by_receiver": status.count("dropped"),
        "frames_overtaken": status.count("overtaken"),
        "expected_interval_ms": schedule.expected_interval * 1e3,
        "stale_after_ms": runtime.config.stale_factor * schedule.expected_interval * 1e3,
    }
    summary = {
        "age_ms": _percentiles(r["age_ms"] for r in rows),
        "horizon_ms": _percentiles(r["horizon_ms"] for r in rows),
        "delay_ms": _percentiles(r["delay_ms"] for r in rows),
        "psnr_compensated": _percentiles(r["psnr_compensated"] for r in scored),
        "psnr_raw": _percentiles(r["psnr_raw"] for r in scored),
        "psnr_gain_db": _percentiles(gains),
    }
    metrics = {
        "compensated": {"psnr": _mean(scored, "psnr_compensated"),
                        "ssim": _mean(scored, "ssim_compensated")},
        "raw": {"psnr": _mean(scored, "psnr_raw"), "ssim": _mean(scored, "ssim_raw")},
        "psnr_gain_db": float(np.mean(gains)) if gains else None,
        "ticks": len(scored),
        "note": ("means over the ticks that show a frame and have a ground-truth frame within "
                 "half a display period, on the displayed uint8 frames; raw is the delayed "
                 "frame shown as it arrived; PSNR leaves out ticks where the frame equals its "
                 "ground truth (infinite PSNR)") if config.score else "not scored (score off)",
    }
    timing = {
        "compile_s": compile_s,
        "plan_ms": _percentiles(r["timing"]["plan_ms"] for r in rows),
        "display_ms": _percentiles(r["timing"]["display_ms"] for r in rows),
        "output_ms": _percentiles(r["timing"]["output_ms"] for r in rows),
        "latency_ms": _percentiles(r["timing"]["latency_ms"] for r in rows),
        "decode_ms": _percentiles(f.get("decode_ms") for f in frames),
        "prepare_ms": _percentiles(f.get("prepare_ms") for f in frames),
        "adapt_ms": _percentiles(f.get("adapt_ms") for f in frames),
        "ground_ms": _percentiles(f.get("ground_ms") for f in frames),
        "total_s": time.perf_counter() - t_start,
        "note": "plan + display: the display thread per tick (display = rollout, render, fill "
                "and the copy to the host); decode + prepare: the receiver thread per frame "
                "(prepare = depth, fill, point cloud, and with attitude ground the memory's "
                "update); ground: a skipped frame's memory update alone; output: scoring "
                "and encoding on the output thread; latency: tick due to frame emitted "
                "(realtime only)",
    }
    files = {"stats": "stats.json"}
    if config.videos:
        files.update({"compensated": "compensated.mp4", "side_by_side": "side_by_side.mp4"})
    if config.bag:
        files["bag"] = bag_name
    res = {"stream": stream, "summary": summary, "metrics": metrics, "timing": timing,
           "counts": counts, "files": files, "per_tick": rows, "per_frame": frames}
    if runtime.adapter is not None:
        mu, eta = runtime.adapter.gains
        res["adapt"] = {"start": {"mu": runtime.adapter.start[0],
                                  "eta": runtime.adapter.start[1]},
                        "final": {"mu": mu, "eta": eta},
                        "updates": len(runtime.adapter.updates),
                        "rejected": sum(u["adapt_verdict"] != "accepted"
                                        for u in runtime.adapter.updates)}
    if runtime.ground_memory is not None:
        fused = [f for f in frames if f.get("ground") == "fused"]
        res["ground"] = {
            "updates": runtime.ground_updates, "frames_fused": len(fused),
            "skipped_frames_fused": sum(f.get("status") != "prepared" for f in fused),
            "note": "every received frame is fused into the ground memory (the prepared ones "
                    "in the receiver stage, the skipped ones from their sensor depth alone; "
                    "with network depth only the prepared ones); the wheel geometry is the graph's "
                    "robot"}
    return res


def summary_table(stats: dict[str, Any]) -> str:
    """A few human-readable lines about a replay's stats.json."""
    s, st, m, t = stats["settings"], stats["stream"], stats["metrics"], stats["timing"]
    g = stats["graph"]

    def fmt(v, spec):
        return "n/a" if v is None else format(v, spec)

    link_text = (f"trace {s['latency_trace']}" if s["latency_trace"] else
            f"delay {s['delay_ms']:g} ms, skip {s['skip']}, jitter {s['jitter_ms']:g} ms")
    lines = [
        f"jaxcomp replay {stats['source']['path']}: {g['size'][0]}x{g['size'][1]}, {link_text}, "
        f"{s['fps']:g} FPS ({stats['clock']['kind']} clock)",
        f"  depth {g['depth']['source']}, filler {g['hole_fill']['source']}, mu {g['mu']:.3g}, "
        f"eta {g['eta']:.3g}, gamma {g['gamma']:.3g}" + (", adapt" if g["adapt"] else "")
        + (f", attitude {g['attitude']}" if g.get("attitude", "hold") != "hold" else ""),
        f"  {st['ticks_done']}/{st['ticks']} display frames, {st['ticks_with_frame']} with a "
        f"frame, {st['stale_ticks']} stale; {st['frames_arrived']} of {st['frames_in_source']} "
        f"frames arrived, {st['frames_prepared']} prepared",
        f"  PSNR compensated {fmt(m['compensated']['psnr'], '.2f')} dB vs raw "
        f"{fmt(m['raw']['psnr'], '.2f')} dB (gain {fmt(m['psnr_gain_db'], '+.2f')} dB); SSIM "
        f"{fmt(m['compensated']['ssim'], '.3f')} vs {fmt(m['raw']['ssim'], '.3f')} over "
        f"{m['ticks']} ticks",
        f"  display {fmt(t['display_ms']['p50'], '.1f')} ms median "
        f"(p95 {fmt(t['display_ms']['p95'], '.1f')}); receiver "
        f"{fmt(t['prepare_ms']['p50'], '.1f')} ms median per frame",
    ]
    if stats["clock"]["kind"] == "realtime":
        lines.append(f"  latency p95 {fmt(t['latency_ms']['p95'], '.1f')} ms; "
                     f"{st['dropped_ticks']} dropped, {st['late_ticks']} late")
    return "\n".join(lines)
