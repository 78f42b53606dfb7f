"""Network emulation between the robot's camera and the operator's display.

The emulator decides, for a stream of frames captured at ``timestamps`` (seconds, float64, on
the robot's clock), which frames reach the operator and when. Four effects are modelled, applied
in this order:

1. **Frame skipping** (sender side, deterministic). With ``skip = K`` one frame of every
   ``K + 1`` is sent: frame ``i`` is sent iff ``i % (K + 1) == 0``. This is what the reference
   node's ``MAX_SKIP`` counter does: from a 30 Hz stream, K = 5 gives 5 Hz and K = 10 gives
   30 / 11 ~= 2.73 Hz (the paper rounds these to "6 and 3 FPS").
2. **Drop-out bursts** (the link). Bursts start as a Poisson process of rate ``burst_rate_hz``
   and last an exponentially distributed time of mean ``burst_mean_s``; a sent frame whose send
   time falls inside any burst is lost. The number of bursts active at a given instant is then
   Poisson with mean ``burst_rate_hz * burst_mean_s`` (an M/G/inf queue), so over a long stream
   the expected fraction of sent frames that are lost is ``1 - exp(-burst_rate_hz *
   burst_mean_s)``; see :func:`expected_loss_fraction`.
3. **Fixed delay** ``delay_ms`` plus **jitter**: the latency of frame ``i`` is
   ``max(0, delay_ms + j_i)`` milliseconds, with ``j_i`` zero-mean, either Gaussian with standard
   deviation ``jitter_ms`` or uniform on ``[-sqrt(3), sqrt(3)] * jitter_ms`` (the same standard
   deviation). The clip at 0 only keeps a frame from arriving before it was captured; with
   ``delay_ms >= 3 * jitter_ms`` the mean latency is ``delay_ms`` to within 0.04 %.
4. **Ordering.** With ``keep_order=True`` (the default, like a single TCP/RTP video stream with
   head-of-line blocking) a frame never arrives before the one sent ahead of it: receive times
   are the running maximum of ``send + latency``. With ``keep_order=False`` frames may overtake
   each other; :func:`latest_available` then still shows the newest *captured* frame that has
   arrived, so an overtaken frame is never displayed after a newer one.

**Odometry** travels as its own stream (:func:`odometry_arrivals`): one message per captured
frame, carrying that frame's robot pose. Its messages are tiny, so on a real link they arrive
long before the video frame they travel with. They are **not skipped** (``skip`` drops images
only) and **not lost** to the drop-out bursts (a few hundred bytes get through, or are resent,
where a video frame is not; this is the simpler model, stated here as one). Their latency
follows the images' jitter model, with ``odom_delay_ms`` in place of ``delay_ms`` (None: the
same delay as the images) and the same ``jitter_ms``, ``jitter`` and ``keep_order``, drawn
from a random stream of their own, so that adding the channel changes no image's arrival. A
consumer starts its rollout from the newest odometry that has arrived
(:func:`latest_odometry`), and the point cloud still from the newest image.

Operator commands are **not** delayed: the operator issues them, so at display time ``tau`` every
command with a timestamp ``<= tau`` is known (:func:`commands_known_at`). The real-time replay
combines the two streams as follows: at each display time ``tau`` it shows the newest arrived
frame ``j = latest_available(arrivals, [tau])``, captured at ``t_j``, and warps it forward over the
horizon ``tau - t_j`` (:func:`replay_schedule`) using the robot pose at ``t_j`` and the commands
issued in ``(t_j, tau]``, all of which the operator already has.

Everything is deterministic from ``seed`` (numpy's PCG64 via ``np.random.default_rng``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jaxcomp.domains import check_fields, setting

__all__ = [
    "NetworkConfig",
    "Arrivals",
    "emulate",
    "latest_available",
    "replay_schedule",
    "commands_known_at",
    "expected_loss_fraction",
    "sent_mask",
    "odometry_arrivals",
    "latest_odometry",
]

_JITTER_KINDS = ("gaussian", "uniform")


@dataclass(frozen=True)
class NetworkConfig:
    """Parameters of the emulated link.

    Attributes:
      delay_ms: fixed one-way latency in milliseconds (>= 0).
      skip: frames skipped between two sent frames (K >= 0): one frame of every K + 1 is sent.
      jitter_ms: standard deviation of the zero-mean latency jitter in milliseconds (>= 0).
      jitter: "gaussian" or "uniform" jitter distribution (both with std ``jitter_ms``).
      burst_rate_hz: rate of drop-out burst starts per second (Poisson, >= 0; 0 disables).
      burst_mean_s: mean burst duration in seconds (exponential, >= 0).
      keep_order: if True, frames arrive in send order (receive time = running max).
      seed: seed of the random generator (>= 0); equal configs give equal arrivals.
      odom_delay_ms: fixed one-way latency of the odometry stream in milliseconds (>= 0);
        None: the same as ``delay_ms`` (see :func:`odometry_arrivals`).

    The allowed values are declared on the fields (:mod:`jaxcomp.domains`); a value outside
    them raises :class:`jaxcomp.errors.ConfigError` (a ValueError) naming the field.
    """

    delay_ms: float = setting(0.0, ge=0.0)
    skip: int = setting(0, ge=0)
    jitter_ms: float = setting(0.0, ge=0.0)
    jitter: str = setting("gaussian", choices=_JITTER_KINDS)
    burst_rate_hz: float = setting(0.0, ge=0.0)
    burst_mean_s: float = setting(0.0, ge=0.0)
    keep_order: bool = True
    seed: int = setting(0, ge=0)
    odom_delay_ms: float | None = setting(None, ge=0.0)

    def __post_init__(self) -> None:
        check_fields(self, prefix="NetworkConfig.")

    @property
    def odometry_delay_ms(self) -> float:
        """The odometry stream's fixed latency [ms]: ``odom_delay_ms``, else ``delay_ms``."""
        return self.delay_ms if self.odom_delay_ms is None else self.odom_delay_ms


@dataclass(frozen=True)
class Arrivals:
    """Frames that reach the display, in order of arrival.

    Attributes:
      index: (M,) int64 indices into the input stream of the frames that arrive.
      send_time: (M,) float64 capture/send times of those frames (= ``timestamps[index]``).
      receive_time: (M,) float64 arrival times, non-decreasing.
      n_frames: number of frames in the input stream.
      n_sent: frames that passed the skip filter (before losses).
    """

    index: np.ndarray
    send_time: np.ndarray
    receive_time: np.ndarray
    n_frames: int
    n_sent: int

    @property
    def latency(self) -> np.ndarray:
        """(M,) float64 receive minus send time, seconds."""
        return self.receive_time - self.send_time

    def __len__(self) -> int:
        return int(self.index.shape[0])


def sent_mask(n_frames: int, skip: int) -> np.ndarray:
    """Which frames the sender keeps: one of every ``skip + 1``, starting with frame 0.

    Args:
      n_frames: length of the stream.
      skip: K >= 0.

    Returns:
      (n_frames,) bool mask.
    """
    return np.arange(n_frames) % (int(skip) + 1) == 0


def expected_loss_fraction(config: NetworkConfig) -> float:
    """Long-run fraction of sent frames lost to bursts: ``1 - exp(-rate * mean_duration)``."""
    return 1.0 - math.exp(-config.burst_rate_hz * config.burst_mean_s)


def _check_timestamps(timestamps: np.ndarray) -> np.ndarray:
    t = np.asarray(timestamps, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"timestamps must be 1-D, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("timestamps must be finite")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("timestamps must be strictly increasing")
    return t


def _jitter(rng: np.random.Generator, config: NetworkConfig, n: int) -> np.ndarray:
    """(n,) zero-mean latency jitter [ms] of the configured distribution."""
    sigma = config.jitter_ms
    if sigma <= 0:
        return np.zeros(n)
    if config.jitter == "gaussian":
        return rng.normal(0.0, sigma, size=n)
    half = math.sqrt(3.0) * sigma
    return rng.uniform(-half, half, size=n)


def _burst_intervals(
    rng: np.random.Generator, t0: float, t1: float, rate: float, mean_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Poisson burst starts on [t0 - warmup, t1] with exponential durations.

    Starts before ``t0`` are included (a warm-up of 20 mean durations) so the process is already
    stationary when the stream begins.
    """
    if rate <= 0 or mean_s <= 0:
        return np.zeros(0), np.zeros(0)
    start = t0 - 20.0 * mean_s
    span = t1 - start
    n = rng.poisson(rate * span)
    starts = np.sort(start + rng.uniform(0.0, span, size=n))
    ends = starts + rng.exponential(mean_s, size=n)
    return starts, ends


def emulate(timestamps: np.ndarray, config: NetworkConfig) -> Arrivals:
    """Emulates the link for one stream of frames.

    Args:
      timestamps: (N,) float capture times in seconds, strictly increasing.
      config: the link parameters.

    Returns:
      The frames that arrive, sorted by receive time (ties by index).

    Raises:
      ValueError: if timestamps are not a finite, strictly increasing 1-D array.
    """
    t = _check_timestamps(timestamps)
    n = int(t.size)
    rng = np.random.default_rng(config.seed)

    idx = np.flatnonzero(sent_mask(n, config.skip))
    n_sent = int(idx.size)

    if n > 0:
        starts, ends = _burst_intervals(
            rng, float(t[0]), float(t[-1]), config.burst_rate_hz, config.burst_mean_s
        )
    else:
        starts, ends = np.zeros(0), np.zeros(0)
    if starts.size:
        # A frame is lost if some burst with start <= t_send has not ended yet. Starts are
        # sorted, so the latest end among the bursts started so far decides.
        run_end = np.maximum.accumulate(ends)
        k = np.searchsorted(starts, t[idx], side="right") - 1
        lost = (k >= 0) & (run_end[np.maximum(k, 0)] > t[idx])
        idx = idx[~lost]

    send = t[idx]
    jit = _jitter(rng, config, idx.size)
    latency_s = np.maximum(0.0, config.delay_ms + jit) * 1e-3
    recv = send + latency_s
    if config.keep_order:
        recv = np.maximum.accumulate(recv) if recv.size else recv
    else:
        order = np.lexsort((idx, recv))
        idx, send, recv = idx[order], send[order], recv[order]
    return Arrivals(
        index=idx.astype(np.int64),
        send_time=send,
        receive_time=recv,
        n_frames=n,
        n_sent=n_sent,
    )


def odometry_arrivals(timestamps: np.ndarray, config: NetworkConfig) -> np.ndarray:
    """When the odometry message of every frame reaches the operator (see the module
    docstring: one per frame, never skipped or lost).

    The latency of frame i's message is ``max(0, odometry_delay_ms + j_i)`` ms, ``j_i`` the
    configured jitter drawn from a random stream separate from the images'; with
    ``keep_order`` the receive times are their running maximum.

    Args:
      timestamps: (N,) float capture times [s], strictly increasing.
      config: the link (``odom_delay_ms``, ``jitter_ms``, ``jitter``, ``keep_order``,
        ``seed``).

    Returns:
      (N,) float64 receive time of each frame's odometry, in frame order.

    Raises:
      ValueError: if timestamps are not a finite, strictly increasing 1-D array.
    """
    t = _check_timestamps(timestamps)
    rng = np.random.default_rng([int(config.seed), 1])
    jit = _jitter(rng, config, t.size)
    recv = t + np.maximum(0.0, config.odometry_delay_ms + jit) * 1e-3
    if config.keep_order and recv.size:
        recv = np.maximum.accumulate(recv)
    return recv


def latest_odometry(receive_times: np.ndarray, display_times: np.ndarray) -> np.ndarray:
    """The newest frame whose odometry has arrived by each display time.

    Args:
      receive_times: (N,) float64 output of :func:`odometry_arrivals` (frame order).
      display_times: (T,) float display times [s] (any order).

    Returns:
      (T,) int64 frame index per display time, or -1 where none has arrived yet.
    """
    r = np.asarray(receive_times, dtype=np.float64)
    d = np.asarray(display_times, dtype=np.float64)
    if r.size == 0:
        return np.full(d.shape, -1, dtype=np.int64)
    order = np.lexsort((np.arange(r.size), r))
    newest = np.maximum.accumulate(order)
    k = np.searchsorted(r[order], d, side="right") - 1
    return np.where(k >= 0, newest[np.maximum(k, 0)], -1).astype(np.int64)


def latest_available(arrivals: Arrivals, display_times: np.ndarray) -> np.ndarray:
    """The newest captured frame that has arrived by each display time.

    Args:
      arrivals: output of :func:`emulate`.
      display_times: (T,) float display times in seconds (any order).

    Returns:
      (T,) int64 frame index per display time, or -1 where nothing has arrived yet.
    """
    d = np.asarray(display_times, dtype=np.float64)
    if len(arrivals) == 0:
        return np.full(d.shape, -1, dtype=np.int64)
    newest = np.maximum.accumulate(arrivals.index)
    k = np.searchsorted(arrivals.receive_time, d, side="right") - 1
    return np.where(k >= 0, newest[np.maximum(k, 0)], -1).astype(np.int64)


def replay_schedule(
    arrivals: Arrivals, timestamps: np.ndarray, display_times: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """What the replay shows at each display time and how far it must predict.

    Args:
      arrivals: output of :func:`emulate` for ``timestamps``.
      timestamps: (N,) float64 capture times of the stream given to :func:`emulate`.
      display_times: (T,) float64 display times.

    Returns:
      frame: (T,) int64 frame shown (-1 before the first arrival);
      horizon: (T,) float64 seconds from that frame's capture to the display time, over which the
        operator's (undelayed) commands are integrated; NaN where ``frame`` is -1.
    """
    t = np.asarray(timestamps, dtype=np.float64)
    d = np.asarray(display_times, dtype=np.float64)
    frame = latest_available(arrivals, d)
    horizon = np.where(frame >= 0, d - t[np.maximum(frame, 0)], np.nan)
    return frame, horizon


def commands_known_at(command_times: np.ndarray, display_time: float) -> np.ndarray:
    """Indices of the operator commands known at ``display_time``: every one issued by then.

    Commands are generated at the operator's side, so they carry no network delay.

    Args:
      command_times: (M,) float64 sorted command timestamps.
      display_time: the operator's current time.

    Returns:
      (k,) int64 indices ``0..k-1`` of the commands with timestamp <= ``display_time``.
    """
    c = np.asarray(command_times, dtype=np.float64)
    return np.arange(int(np.searchsorted(c, display_time, side="right")), dtype=np.int64)
