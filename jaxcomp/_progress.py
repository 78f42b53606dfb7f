"""Progress bars that suit where they are written.

On a terminal: tqdm as usual. Written to a file or a pipe (a log, ``| tee``, CI): tqdm's
carriage-return updates would pile up on one endless line (a 200-step ``train dynamics`` log
was 40 kB on six lines), so the bar is printed as a plain line at most every
``JAXCOMP_PROGRESS_S`` seconds (default 10) and once when it closes. Every module of jaxcomp
imports ``tqdm`` from here.
"""

from __future__ import annotations

import os
import sys
import threading

from tqdm import tqdm as _tqdm

from jaxcomp import interrupts

__all__ = ["tqdm", "close_all"]


def _interval() -> float:
    try:
        return max(float(os.environ.get("JAXCOMP_PROGRESS_S", "10")), 0.0)
    except ValueError:
        return 10.0


class _Lines:
    """A file wrapper that turns tqdm's ``\\r``-refreshes into whole lines."""

    def __init__(self, f):
        self._f = f
        self._last = ""

    def write(self, s: str) -> int:
        for part in s.replace("\r", "\n").split("\n"):
            part = part.strip()
            if part and part != self._last:
                self._f.write(part + "\n")
                self._last = part
        return len(s)

    def flush(self) -> None:
        self._f.flush()

    def isatty(self) -> bool:
        return False


def _is_tty(f) -> bool:
    try:
        return bool(f.isatty())
    except (AttributeError, ValueError):
        return False


class tqdm(_tqdm):  # noqa: N801 (tqdm's own name, a drop-in)
    """``tqdm.tqdm`` that writes plain lines every few seconds when not on a terminal, and
    whose every step is a safe point of :mod:`jaxcomp.interrupts` (named ``"progress"``), also
    with the bar disabled: any loop with a bar stops there on Ctrl-C, in the main thread.
    ``safe_point=False`` turns that off, for a loop that places its own (the training loop:
    between a step and its log row).
    """

    def __init__(self, *args, safe_point: bool = True, **kwargs):
        self._safe_point = safe_point
        f = kwargs.get("file") or sys.stderr
        if not _is_tty(f) and not kwargs.get("disable", False):
            kwargs["file"] = _Lines(f)
            kwargs["mininterval"] = _interval()
            kwargs.setdefault("maxinterval", max(_interval(), 10.0))
            kwargs["dynamic_ncols"] = False
            kwargs.setdefault("ncols", 100)
            kwargs["ascii"] = True
            kwargs["leave"] = True  # a log keeps its last line
        super().__init__(*args, **kwargs)

    def _safe(self) -> None:
        if self._safe_point and threading.current_thread() is threading.main_thread():
            interrupts.checkpoint("progress")

    def update(self, n=1):
        out = super().update(n)
        self._safe()
        return out

    def __iter__(self):
        for obj in super().__iter__():
            yield obj
            self._safe()


def close_all() -> None:
    """Closes every bar still open (one a failed or interrupted command left behind), so
    that the command's last line, its error or ``jaxcomp: interrupted``, comes after them."""
    for bar in list(getattr(_tqdm, "_instances", ())):
        try:
            bar.close()
        except Exception:  # noqa: BLE001 (a bar that cannot close must not hide the error)
            pass
