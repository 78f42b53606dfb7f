"""The robot side of a replay: which frames reach the operator and when, and playing them out.

A :class:`LinkSchedule` says, for every frame of a recorded stream, when its image arrives
(never, for a frame the sender skips or the link loses) and when its odometry message arrives
(every frame's: odometry is not skipped and not lost, see :mod:`jaxcomp.data.network`). It
comes from the emulator (:func:`emulated_schedule`: delay, skip, jitter, drop-out bursts) or
from a recorded link (:func:`trace_schedule` of a :class:`LatencyTrace`).

**Latency traces** (``--latency-trace CSV``): a CSV file with the header ``send_time_s,delay_ms``
and one row per measured packet: its send time [s] and its one-way delay [ms]; an empty,
``nan`` or ``inf`` delay is a lost packet. Times are relative to the trace's first row, which
is aligned with the source's first frame. A frame sent at relative time s takes the delay of
the last row sent at or before s (the first row's before it, the last row's after the end):
a lost row loses the frames sent until the next row. ``jaxcomp replay`` refuses a trace that
ends (its last row and one row interval) before the frames it replays, rather than hold the
last delay over a link nobody recorded. ``skip`` still drops frames at the sender,
and frames still arrive in order unless reordering is allowed. Odometry follows the same trace
with its lost rows bridged by the last delay before them (it is never lost), unless it has its
own fixed delay (``--odom-delay-ms``).

The :class:`LinkPlayer` turns the schedule into the runtime's events, in time order: commands
at their own time (no delay), odometry and frames at their arrival. Frames are read from the
source as they are needed (to be sent, or as a display tick's ground truth) and forgotten once
nothing needs them, so a long bag is streamed, not loaded.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

from jaxcomp.data import network
from jaxcomp.errors import JaxcompError
from jaxcomp.runtime.core import TIE_S, Runtime, SourceFrame

__all__ = [
    "LatencyTrace",
    "LinkSchedule",
    "load_latency_trace",
    "emulated_schedule",
    "trace_schedule",
    "ground_truth_ticks",
    "FrameCache",
    "LinkPlayer",
]

TRACE_HEADER = ("send_time_s", "delay_ms")


@dataclasses.dataclass(frozen=True)
class LatencyTrace:
    """A recorded link.

    Attributes:
      send_time: (M,) float64 send times [s] relative to the first row (0, non-decreasing).
      delay: (M,) float64 one-way delays [s]; NaN = the packet was lost.
      path: where it was read from.
    """

    send_time: np.ndarray
    delay: np.ndarray
    path: str = ""

    def delay_at(self, t_rel: np.ndarray, bridge_losses: bool = False) -> np.ndarray:
        """(N,) delay [s] of packets sent at relative times ``t_rel`` (NaN: lost).

        Args:
          t_rel: (N,) send times relative to the trace's start.
          bridge_losses: use the last delay before a lost row instead (never lost).
        """
        d = self.delay
        if bridge_losses:
            ok = np.isfinite(d)
            # Hold the last finite delay across lost rows (the first finite one before it).
            idx = np.where(ok, np.arange(d.size), -1)
            idx = np.maximum.accumulate(idx)
            first = int(np.argmax(ok))
            d = d[np.where(idx >= 0, idx, first)]
        # A frame sent at a row's time takes that row (relative times are differences of
        # absolute ones: a few ulps apart).
        k = np.searchsorted(self.send_time, np.asarray(t_rel, np.float64) + 1e-9,
                            side="right") - 1
        return d[np.clip(k, 0, d.size - 1)]


def load_latency_trace(path: str | os.PathLike) -> LatencyTrace:
    """Reads a ``send_time_s,delay_ms`` CSV (see the module docstring).

    Raises:
      JaxcompError: missing or unreadable, another header, a row that is not two numbers, a
        negative delay, send times that decrease, or no packet that arrives; one line naming
        the file (and the row).
    """
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise JaxcompError(f"{p}: --latency-trace: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise JaxcompError(f"{p}: --latency-trace: cannot read ({e})") from None
    rows = list(csv.reader(text.splitlines()))
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows or tuple(c.strip() for c in rows[0]) != TRACE_HEADER:
        got = ",".join(rows[0]) if rows else "an empty file"
        raise JaxcompError(f"{p}: --latency-trace: expected the header "
                           f"{','.join(TRACE_HEADER)}, got {got[:60]!r}")
    times, delays = [], []
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != 2:
            raise JaxcompError(f"{p}: line {n}: expected 2 columns, got {len(r)}")
        try:
            t = float(r[0])
            d = float(r[1]) if r[1].strip() else math.nan
        except ValueError:
            raise JaxcompError(f"{p}: line {n}: expected numbers, got {','.join(r)[:60]!r}"
                               ) from None
        if not math.isfinite(t):
            raise JaxcompError(f"{p}: line {n}: send time must be finite, got {r[0]!r}")
        if d < 0:
            raise JaxcompError(f"{p}: line {n}: delay must be >= 0 ms, got {d:g}")
        if times and t < times[-1]:
            raise JaxcompError(f"{p}: line {n}: send time {t:g} s is before the previous "
                               f"row's {times[-1]:g} s")
        times.append(t)
        delays.append(d * 1e-3 if math.isfinite(d) else math.nan)
    if not times:
        raise JaxcompError(f"{p}: --latency-trace: no rows after the header")
    delay = np.asarray(delays, np.float64)
    if not np.isfinite(delay).any():
        raise JaxcompError(f"{p}: --latency-trace: every packet is lost")
    t = np.asarray(times, np.float64)
    return LatencyTrace(t - t[0], delay, str(p))


@dataclasses.dataclass(frozen=True)
class LinkSchedule:
    """When each frame's image and odometry reach the operator.

    Attributes:
      frame_arrival: (N,) float64 arrival of each frame's image [s]; inf where it never
        arrives (skipped or lost).
      odom_arrival: (N,) float64 arrival of each frame's odometry message [s].
      n_sent: frames the sender kept (before losses).
      model: a JSON-able description of the link.
    """

    frame_arrival: np.ndarray
    odom_arrival: np.ndarray
    n_sent: int
    model: dict[str, Any]

    @property
    def n_arrived(self) -> int:
        return int(np.isfinite(self.frame_arrival).sum())

    @property
    def expected_interval(self) -> float:
        """The nominal time between two arriving frames [s]: (skip + 1) source periods."""
        return float(self.model["expected_interval_s"])


def _period(timestamps: np.ndarray) -> float:
    t = np.asarray(timestamps, np.float64)
    return float(np.median(np.diff(t))) if t.size > 1 else 1.0


def emulated_schedule(timestamps: np.ndarray, net: network.NetworkConfig) -> LinkSchedule:
    """The emulator's link (:func:`jaxcomp.data.network.emulate` and
    :func:`~jaxcomp.data.network.odometry_arrivals`)."""
    t = np.asarray(timestamps, np.float64)
    arr = network.emulate(t, net)
    frame = np.full(t.size, np.inf)
    frame[arr.index] = arr.receive_time
    odom = network.odometry_arrivals(t, net)
    model = {"kind": "emulated", **dataclasses.asdict(net),
             "odometry_delay_ms": net.odometry_delay_ms,
             "expected_loss_fraction": network.expected_loss_fraction(net),
             "expected_interval_s": (net.skip + 1) * _period(t)}
    return LinkSchedule(frame, odom, arr.n_sent, model)


def trace_schedule(timestamps: np.ndarray, trace: LatencyTrace, skip: int = 0,
                   keep_order: bool = True, odom: network.NetworkConfig | None = None
                   ) -> LinkSchedule:
    """A recorded link (see the module docstring).

    Args:
      timestamps: (N,) capture times [s].
      trace: the recorded delays.
      skip: frames skipped at the sender between two sent ones.
      keep_order: frames arrive in send order (receive time = running maximum).
      odom: a link whose ``odom_delay_ms`` (with its jitter) carries the odometry instead of
        the trace; None: the trace, losses bridged.
    """
    t = np.asarray(timestamps, np.float64)
    rel = t - t[0]
    sent = network.sent_mask(t.size, skip)
    d = trace.delay_at(rel)
    arrive = t + d
    ok = sent & np.isfinite(d)
    frame = np.full(t.size, np.inf)
    recv = arrive[ok]
    if keep_order and recv.size:
        recv = np.maximum.accumulate(recv)
    frame[ok] = recv
    if odom is not None:
        odom_arrival = network.odometry_arrivals(t, odom)
        omodel = {"odom_delay_ms": odom.odometry_delay_ms, "jitter_ms": odom.jitter_ms}
    else:
        odom_arrival = t + trace.delay_at(rel, bridge_losses=True)
        if keep_order:
            odom_arrival = np.maximum.accumulate(odom_arrival)
        omodel = {"odometry": "the trace, lost rows bridged"}
    model = {"kind": "trace", "trace": trace.path, "rows": int(trace.send_time.size),
             "lost_rows": int((~np.isfinite(trace.delay)).sum()), "skip": int(skip),
             "keep_order": bool(keep_order), **omodel,
             "expected_interval_s": (skip + 1) * _period(t)}
    return LinkSchedule(frame, odom_arrival, int(sent.sum()), model)


def ground_truth_ticks(timestamps: np.ndarray, ticks: np.ndarray, fps: float) -> np.ndarray:
    """(T,) int64 the source frame within half a display period of each tick (the nearest),
    or -1 where there is none."""
    t = np.asarray(timestamps, np.float64)
    d = np.asarray(ticks, np.float64)
    j = np.clip(np.searchsorted(t, d), 1, max(t.size - 1, 1)) if t.size > 1 else \
        np.zeros(d.size, np.int64)
    if t.size > 1:
        j = np.where(np.abs(t[j - 1] - d) <= np.abs(t[j] - d), j - 1, j)
    ok = np.abs(t[j] - d) <= 0.5 / fps + TIE_S
    return np.where(ok, j, -1).astype(np.int64)


class FrameCache:
    """Frames of a source read forward on demand, each kept until nothing needs it.

    Args:
      frames: the source's frame iterator (stamp order, indices 0, 1, ...).
      needs: (N,) int how many times each frame will be asked for (0: never kept).
    """

    def __init__(self, frames, needs: np.ndarray) -> None:
        self._it = iter(frames)
        self._needs = np.asarray(needs, np.int64).copy()
        self._kept: dict[int, SourceFrame] = {}
        self._next = 0
        self._lock = threading.Lock()

    def get(self, i: int) -> SourceFrame:
        """Frame ``i`` (reading forward to it); released once asked for as often as needed.

        Raises:
          JaxcompError: the source ends before frame ``i``.
        """
        with self._lock:
            while i >= self._next:
                try:
                    f = next(self._it)
                except StopIteration:
                    raise JaxcompError(f"the source ended before frame {i}") from None
                if self._needs[self._next] > 0:
                    self._kept[self._next] = f
                self._next += 1
            f = self._kept.get(i)
            if f is None:
                raise JaxcompError(f"frame {i} was asked for more often than planned")
            self._needs[i] -= 1
            if self._needs[i] <= 0:
                del self._kept[i]
            return f


class LinkPlayer:
    """Plays a recorded stream through a link schedule into a :class:`Runtime`.

    Args:
      source: a replay source (``timestamps``, ``poses``, ``commands``).
      schedule: the link.
      runtime: the operator side that receives the events.
      cache: the source's :class:`FrameCache` (frames are asked for at their arrival).
      t_end: last display time [s]: later events are never played.
    """

    def __init__(self, source, schedule: LinkSchedule, runtime: Runtime, cache: FrameCache,
                 t_end: float) -> None:
        self.source, self.runtime, self.cache = source, runtime, cache
        ct, cv = source.commands
        self._cmd = (np.asarray(ct, np.float64), np.asarray(cv, np.float64))
        n = len(source.timestamps)
        times = [self._cmd[0], schedule.odom_arrival, schedule.frame_arrival]
        kinds = [np.zeros(len(self._cmd[0]), np.int64), np.ones(n, np.int64),
                 np.full(n, 2, np.int64)]
        items = [np.arange(len(self._cmd[0])), np.arange(n), np.arange(n)]
        t = np.concatenate(times)
        kind = np.concatenate(kinds)
        item = np.concatenate(items)
        keep = np.isfinite(t) & (t <= t_end + TIE_S)
        t, kind, item = t[keep], kind[keep], item[keep]
        # Time order; at one instant commands, then odometry, then frames (so that a frame's
        # receiver sees every command and pose sent with or before it).
        order = np.lexsort((item, kind, t))
        self._t, self._kind, self._item = t[order], kind[order], item[order]
        self._pos = 0
        self._lock = threading.Lock()

    @staticmethod
    def frame_needs(schedule: LinkSchedule, t_end: float, gt: np.ndarray, n: int
                    ) -> np.ndarray:
        """(N,) how often each frame is read: once if it arrives by ``t_end``, once more per
        tick it is the ground truth of (``gt``: :func:`ground_truth_ticks`)."""
        needs = (np.isfinite(schedule.frame_arrival)
                 & (schedule.frame_arrival <= t_end + TIE_S)).astype(np.int64)
        np.add.at(needs, gt[gt >= 0], 1)
        return needs[:n]

    def next_time(self) -> float | None:
        """Time of the next event [s], or None when none is left."""
        with self._lock:
            return float(self._t[self._pos]) if self._pos < len(self._t) else None

    def run_until(self, t: float) -> int:
        """Hands every event at or before ``t`` to the runtime; returns how many."""
        n = 0
        while True:
            with self._lock:
                if self._pos >= len(self._t) or self._t[self._pos] > t + TIE_S:
                    return n
                at, kind, i = float(self._t[self._pos]), int(self._kind[self._pos]), \
                    int(self._item[self._pos])
                self._pos += 1
            if kind == 0:
                v, w = self._cmd[1][i]
                self.runtime.on_command(float(self._cmd[0][i]), float(v), float(w))
            elif kind == 1:
                self.runtime.on_odometry(float(self.source.timestamps[i]),
                                         self.source.poses[i], at)
            else:
                self.runtime.on_frame(self.cache.get(i), at)
            n += 1
