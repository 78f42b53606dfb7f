"""The receiver thread: decodes each arriving frame and runs the receiver stage
(:func:`jaxcomp.pipeline.prepare_frame`), newest first when it falls behind; the frames it
does not prepare (skipped behind a newer one, or overtaken on the link) can still be handed
to a ``fuse`` callback (the ground memory of ``attitude="ground"``)."""

from __future__ import annotations

import dataclasses
import queue
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from jaxcomp.runtime.frames import SourceFrame
from jaxcomp.runtime.threads import background_thread


# ------------------------------------------------------------------------------ the receiver
@dataclasses.dataclass(eq=False)
class Prepared:
    """A received frame after the receiver stage.

    Attributes:
      index, stamp, arrival: the source frame's number, capture time and arrival time [s].
      rgb: (H, W, 3) uint8 the decoded image (the delayed raw feed).
      depth: (H, W) float32 sensor depth as received (None with network depth).
      T_world_camera: (4, 4) float64 its pose.
      cloud: the :class:`jaxcomp.pipeline.PreparedFrame` (device arrays).
      decode_ms, prepare_ms: host decode time and receiver-stage time [ms].
      ready_wall: perf_counter() when it was ready.
      notes: further entries of the frame's receiver record (e.g. ``{"ground": "fused"}``
        when the receiver stage fused it into the ground memory).
    """

    index: int
    stamp: float
    arrival: float
    rgb: np.ndarray
    depth: np.ndarray | None
    T_world_camera: np.ndarray
    cloud: Any
    decode_ms: float
    prepare_ms: float
    ready_wall: float
    notes: dict[str, Any] | None = None


class Receiver:
    """The receiver thread: decodes each arriving frame and runs the receiver stage.

    Args:
      prepare: SourceFrame -> Prepared (decode and :func:`jaxcomp.pipeline.prepare_frame`).
      sync: see :class:`RuntimeConfig` (True: no frame is ever skipped).
      after: called on the thread with (previous newest Prepared or None, new Prepared) once
        each frame is the newest (the online adapter); what it returns is added to the
        frame's record. With ``sync`` the frame counts as handled only after it.
      fuse: called on the thread with (SourceFrame, arrival) for each frame it does not
        prepare ("dropped" behind a newer one, in stamp order before that one is prepared;
        or "overtaken"), so that every arriving frame reaches the ground memory; what it
        returns is added to the frame's record. None: such frames are only recorded.
    """

    def __init__(self, prepare: Callable[[SourceFrame, float], Prepared], sync: bool = True,
                 after: Callable[[Prepared | None, Prepared], None] | None = None,
                 fuse: Callable[[SourceFrame, float], dict | None] | None = None) -> None:
        self._prepare, self._sync, self._after, self._fuse = prepare, sync, after, fuse
        self._queue: queue.Queue = queue.Queue()
        self._cond = threading.Condition()
        self._submitted = 0
        self._handled = 0
        self._newest: Prepared | None = None
        self._error: BaseException | None = None
        self.records: list[dict[str, Any]] = []  # one per frame handed over
        self._thread = threading.Thread(target=self._work, name="jaxcomp-receiver", daemon=True)
        self._thread.start()

    def submit(self, frame: SourceFrame, arrival: float) -> None:
        """Hands over an arrived frame (returns at once)."""
        self.check()
        with self._cond:
            self._submitted += 1
        self._queue.put((frame, float(arrival)))

    def _record(self, frame: SourceFrame, arrival: float, **kw) -> None:
        self.records.append({"index": int(frame.index), "stamp": float(frame.stamp),
                             "arrival": float(arrival), **kw})

    def _work(self) -> None:
        background_thread()
        while True:
            item = self._queue.get()
            if item is None:
                return
            items = [item]
            if not self._sync:  # the wall clock: skip to the newest waiting frame
                while True:
                    try:
                        nxt = self._queue.get_nowait()
                    except queue.Empty:
                        break
                    if nxt is None:
                        self._queue.put(None)
                        break
                    items.append(nxt)
            items.sort(key=lambda fa: fa[0].stamp)
            try:
                for frame, arrival in items[:-1]:
                    self._record(frame, arrival, status="dropped", **self._fused(frame, arrival))
                frame, arrival = items[-1]
                newest = self._newest
                if newest is not None and frame.stamp <= newest.stamp:
                    # Overtaken on the link: a newer frame is already shown.
                    self._record(frame, arrival, status="overtaken",
                                 **self._fused(frame, arrival))
                else:
                    got = self._prepare(frame, arrival)
                    with self._cond:  # shown from now on (on the wall clock)
                        self._newest = got
                    rec = {"status": "prepared", "decode_ms": got.decode_ms,
                           "prepare_ms": got.prepare_ms, **(got.notes or {})}
                    if self._after is not None:
                        rec.update(self._after(newest, got) or {})
                    self._record(frame, arrival, **rec)
            except BaseException as e:  # re-raised on the caller's thread
                with self._cond:
                    self._error = e
                    self._handled += len(items)
                    self._cond.notify_all()
                return
            with self._cond:
                self._handled += len(items)
                self._cond.notify_all()

    def _fused(self, frame: SourceFrame, arrival: float) -> dict[str, Any]:
        """The ``fuse`` callback's record entries for a frame that is not prepared."""
        if self._fuse is None:
            return {}
        return self._fuse(frame, arrival) or {}

    def check(self) -> None:
        """Re-raises an error of the receiver thread on the caller's thread."""
        if self._error is not None:
            raise self._error

    def newest(self, wait: bool) -> Prepared | None:
        """The newest prepared frame; with ``wait``, once every frame handed over is done."""
        with self._cond:
            if wait:
                while self._handled < self._submitted and self._error is None:
                    self._cond.wait()
            newest = self._newest
        self.check()
        return newest

    def close(self) -> None:
        """Stops the thread (after the frame it is preparing)."""
        self._queue.put(None)
        self._thread.join(timeout=600)
