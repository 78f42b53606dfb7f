"""One interrupt discipline for every command: a flag, safe points, one exit path.

Ctrl-C used to raise ``KeyboardInterrupt`` wherever Python happened to be: inside an XLA
compile's callback, inside jax's garbage-collection hook (where it is swallowed), inside a
writer's constructor. So a run crashed (exit 139/134), kept going as if nothing happened, or
left half-made outputs. Here a signal only *sets a flag*; the long-running code asks for it at
its safe points, and there the run stops the way it would on any error: it finalises or
removes what it was writing, waits for pending checkpoint writes and exits 130 (143 for
SIGTERM).

* :func:`install` puts the handlers in place for SIGINT and SIGTERM. Only the console script
  calls it (:func:`jaxcomp.cli.console`); the library installs nothing on import, so a program
  that imports jaxcomp keeps its own handling, and tests that call ``jaxcomp.cli.main``
  in-process keep Python's default ``KeyboardInterrupt``.
* :func:`checkpoint` is a safe point: it raises :class:`Interrupted` (a ``KeyboardInterrupt``,
  so every ``except KeyboardInterrupt`` clean-up still runs) once a signal has come.
* A second signal while the first is being handled aborts at once (``os._exit``, status
  130/143). What was being written then keeps its ``.partial`` name or its ``complete: false``
  record, so nothing is left that looks complete.
* :func:`deferred` holds signals back across a block that must not be cut (closing a video so
  that its index is written, a checkpoint's rename) and raises at its end.

The test hook: ``JAXCOMP_TEST_SIGNAL_AT=POINT[:N][@TERM][,...]`` makes the process send itself
SIGINT (SIGTERM with ``@TERM``) when it reaches the safe point named ``POINT`` for the ``N``-th
time (default 1), so that tests interrupt a command at a named moment (during compilation,
during work, during a checkpoint save, during writer construction) without timers. A point
is reported with :func:`point` (no interrupt check, for moments inside a block that must run
on, such as a compile) or :func:`checkpoint` (report, then check). The names used are listed
in ``POINTS``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator

TEST_ENV = "JAXCOMP_TEST_SIGNAL_AT"

# The named moments a test may interrupt at (docs/reliability and tests/test_interrupts.py).
POINTS = (
    "compile",        # just before a command's first (slow) jit call
    "work",           # each unit of a command's main loop (a frame, a step, a round)
    "checkpoint",     # inside a training checkpoint save
    "writer",         # inside an output writer's construction
    "finalise",       # while outputs are closed and renamed into place
    "progress",       # each step of a progress bar (jaxcomp._progress): every loop with one
)

_pending: int | None = None
_installed = False
_counts: dict[str, int] = {}


class Interrupted(KeyboardInterrupt):
    """A SIGINT or SIGTERM reached a safe point.

    Attributes:
        signum: the signal's number.
    """

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def exit_status(self) -> int:
        """128 + the signal's number: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + self.signum


def exit_status(exc: BaseException) -> int:
    """The exit status for an interrupt: 143 for SIGTERM, else 130."""
    return exc.exit_status if isinstance(exc, Interrupted) else 128 + signal.SIGINT


def _handler(signum, frame) -> None:
    global _pending
    if _pending is not None:  # the second one: abort now
        try:
            os.write(2, b"jaxcomp: aborted\n")
        finally:
            os._exit(128 + signum)
    _pending = int(signum)


def install() -> None:
    """Installs the flag-setting handlers for SIGINT and SIGTERM (main thread only)."""
    global _installed
    if threading.current_thread() is not threading.main_thread():
        return
    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    _installed = True


def installed() -> bool:
    """Whether :func:`install` has run in this process."""
    return _installed


def pending() -> int | None:
    """The number of the signal that has come and not yet been acted on, else None."""
    return _pending


def clear() -> None:
    """Forgets a pending signal (for tests of this module)."""
    global _pending
    _pending = None


def _hook(name: str) -> None:
    spec = os.environ.get(TEST_ENV)
    if not spec:
        return
    _counts[name] = n = _counts.get(name, 0) + 1
    for item in spec.split(","):
        item = item.strip()
        sig = signal.SIGINT
        if item.endswith("@TERM"):
            item, sig = item[: -len("@TERM")], signal.SIGTERM
        want, _, nth = item.partition(":")
        if want == name and n == (int(nth) if nth else 1):
            # raise(3) in the main thread: delivered to it, so its Python handler runs at the
            # next bytecode (a kill(2) may land in another thread, and the main thread then
            # runs the handler only later, past the moment the test meant).
            if threading.current_thread() is threading.main_thread():
                signal.raise_signal(sig)
            else:
                os.kill(os.getpid(), sig)


def point(name: str) -> None:
    """Reports the named moment to the test hook; never raises by itself.

    Without the handlers installed, a signal the hook sends raises ``KeyboardInterrupt`` at
    once (Python's default), as a Ctrl-C would.
    """
    _hook(name)


def checkpoint(name: str = "work") -> None:
    """A safe point: reports ``name`` to the test hook, then raises if a signal has come.

    Raises:
        Interrupted: a SIGINT or SIGTERM is pending.
    """
    _hook(name)
    if _pending is not None:
        raise Interrupted(_pending)


@contextlib.contextmanager
def deferred(final: bool = False) -> Iterator[list[int]]:
    """Holds SIGINT and SIGTERM back across the block and raises :class:`Interrupted` at its
    end (unless an exception is on its way already).

    With the handlers installed the flag does this by itself; without them (library use) the
    block swaps in a recorder for its duration (main thread only).

    Args:
        final: the block completes the run's outputs (the last rename into place): once it
            has, the run *is* complete, so a signal held across it is not raised; it stays
            pending, and the console script says that it came after the work was complete
            (exit 0). An interrupt must not leave complete outputs behind a 130.

    Yields:
        A list that is non-empty once a signal was held.
    """
    held: list[int] = []
    main = threading.current_thread() is threading.main_thread()
    if _installed or not main:
        yield held
        if _pending is not None:
            held.append(_pending)
            if sys.exc_info()[0] is None and not final:
                raise Interrupted(_pending)
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, lambda signum, _f: held.append(int(signum)))
    try:
        yield held
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if held and sys.exc_info()[0] is None and not final:
        raise Interrupted(held[0])
