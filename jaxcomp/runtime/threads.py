"""Threads of the runtime: the background threads' priority, and the collector frozen while a
wall-clock runtime runs."""

from __future__ import annotations

import gc
import os
import threading

# The receiver, the link and the output threads run this much nicer than the display, so that
# on a small CPU decoding, scoring and video encoding wait for the display's tick, not it for
# them (10: the kernel then gives them about a tenth of a contended core).
BACKGROUND_NICE = 10


def background_thread(nice: int = BACKGROUND_NICE) -> bool:
    """Lowers the calling thread's CPU priority by ``nice`` (Linux: niceness is per thread,
    and threads the caller starts afterwards, e.g. a video encoder's, inherit it).

    The display thread is the one with a deadline every period; the others only need to keep
    up on average. Lowering them needs no privilege, unlike raising the display.

    Args:
      nice: how much nicer, 0 to 19.

    Returns:
      Whether the priority was lowered (False where the platform has no per-thread niceness).
    """
    try:
        tid = threading.get_native_id()
        now = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, now + int(nice)))
    except (AttributeError, OSError):  # no per-thread niceness (not Linux): keep going
        return False
    return True


# A full (generation-2) collection walks every object the collector tracks. With jax, flax and
# the graph loaded that took 45-72 ms on a 2-core VM, inside a display tick: one late and two
# dropped ticks per 20 s at 320x180 (measured, gc.callbacks). What exists after warmup lives
# as long as the run, so a wall-clock runtime freezes it out of the collector's walk
# (gc.freeze); objects made afterwards are still collected, and close() thaws it.
_GC_LOCK = threading.Lock()
_GC_HOLDERS = [0]


def freeze_gc() -> None:
    with _GC_LOCK:
        if _GC_HOLDERS[0] == 0:
            gc.collect()  # what is garbage now is freed, not frozen
            gc.freeze()
        _GC_HOLDERS[0] += 1


def thaw_gc() -> None:
    with _GC_LOCK:
        _GC_HOLDERS[0] -= 1
        if _GC_HOLDERS[0] == 0:
            gc.unfreeze()
