"""Host allocator settings that keep XLA's CPU buffers resident between calls (glibc only).

XLA's CPU runtime allocates every execution's buffers anew (one 1280x720 render needs about
120 MB of them, its gradient about 260 MB) from the threads that run it. glibc serves blocks
that large by ``mmap`` from per-thread arenas and unmaps them on ``free``, so each call
page-faults its whole working set back in. Measured on the 2-core development VM
(``eval/bench_render.py``'s 1280x720 setting): 23k minor page faults and 40 ms of system CPU
time per forward render, 50k and 90 ms per forward+backward; with the settings below, ~0 faults
and 20-25% less wall time for both. numpy, for comparison, reuses its buffers already.

:func:`tune` sets, through ``mallopt``: one arena for all threads (``M_ARENA_MAX`` = 1), no
``mmap`` for large blocks (``M_MMAP_MAX`` = 0), and a heap that is trimmed only past 1 GiB of
free memory at its top, grown 256 MiB at a time (``M_TRIM_THRESHOLD``, ``M_TOP_PAD``). The
price: freed memory up to that 1 GiB stays with the process, and threads share one arena's
lock. These settings are process-wide, so a library import never applies them: the entry
points that own their process call :func:`tune`, as early as they can:

* the ``jaxcomp`` console script (:func:`jaxcomp.cli.main`), before it imports a command;
* the benchmark scripts ``eval/bench_render.py`` and ``eval/bench_depth.py``, run as scripts;
* :class:`jaxcomp.runtime.core.Runtime` on the wall clock (``RuntimeConfig.sync=False``), for
  a program that embeds it and did not call :func:`tune` itself.

It pays only before XLA's worker threads first allocate (before the first jax array: importing
``jaxcomp.camera`` makes some): a thread that already has a glibc arena of its own keeps it, and
glibc's non-main arenas mmap large blocks even with ``M_MMAP_MAX`` = 0. Called later (the
Runtime's case, unless the program's entry point called it first), the settings are applied
but XLA's buffers are still mapped anew on every call. A program that embeds jaxcomp should
call it first thing. ``JAXCOMP_MALLOC=system`` in the environment
leaves the allocator alone wherever it is called. Elsewhere than Linux with glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import os
import sys

# mallopt parameters, from glibc's <malloc.h>.
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -2, -4, -8
SETTINGS = (("M_ARENA_MAX", _M_ARENA_MAX, 1), ("M_MMAP_MAX", _M_MMAP_MAX, 0),
            ("M_TRIM_THRESHOLD", _M_TRIM_THRESHOLD, 1 << 30),
            ("M_TOP_PAD", _M_TOP_PAD, 256 << 20))
ENV = "JAXCOMP_MALLOC"

_state: str | None = None


def tune() -> str:
    """Applies :data:`SETTINGS` once per process.

    Returns:
      "tuned" if glibc took every setting, "system" if the environment asked to leave the
      allocator alone, "unsupported" if this is not glibc (or a setting was refused).
    """
    global _state
    if _state is not None:
        return _state
    if os.environ.get(ENV, "tuned").strip().lower() == "system":
        _state = "system"
        return _state
    _state = "unsupported"
    if not sys.platform.startswith("linux"):
        return _state
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 - present in glibc only (not musl)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return _state
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    if all(mallopt(param, value) == 1 for _, param, value in SETTINGS):
        _state = "tuned"
    return _state


def state() -> str | None:
    """What :func:`tune` did in this process (None before it ran)."""
    return _state
