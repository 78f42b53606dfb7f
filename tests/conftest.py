"""Shared fixtures: small jaxcomp-sequence/1 directories written through SequenceWriter.

The code behind them is in :mod:`tests.helpers.sequences`; tests that need it outside a fixture
import it from there.

One persistent XLA compilation cache serves the whole run: both xdist workers and every
command-line subprocess a test starts (they inherit ``JAX_COMPILATION_CACHE_DIR``), so that a
graph compiled by one test file (the demo's, a training step, a replay) is loaded, not compiled
again, by the next. Its folder is this run's (xdist's run id), removed when the run ends; a
``JAX_COMPILATION_CACHE_DIR`` set outside is used as given and kept.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"solo-{os.getpid()}"
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(
        Path(tempfile.gettempdir()) / f"jaxcomp-tests-xla-{_RUN}")
    # Compiles under a second cost less than the cache's write and read.
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1.0")

from tests.helpers.sequences import small_meta, write_sequence  # noqa: E402 (after the env)


@pytest.fixture(autouse=True)
def python_sigint():
    """Every test sees Python's own SIGINT handling (a KeyboardInterrupt), as a program that
    imports jaxcomp does: xdist's workers ignore SIGINT, and the in-process interrupt tests
    (the test hook of jaxcomp.interrupts sends a real SIGINT) would then see nothing."""
    import signal

    from jaxcomp import interrupts

    old = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    interrupts.clear()  # and no handlers, no pending signal, no hook counts left by another
    interrupts._counts.clear()
    interrupts._installed = False
    yield
    signal.signal(signal.SIGINT, old)
    interrupts.clear()


@pytest.fixture
def tiny_sequence(tmp_path) -> Path:
    """A valid 4-frame 32x24 sequence with depth and commands.csv."""
    return write_sequence(tmp_path / "seq")[0]


@pytest.fixture
def make_sequence():
    """The ``write_sequence`` factory, for tests that need variants."""
    return write_sequence


@pytest.fixture
def make_meta():
    """The ``small_meta`` factory."""
    return small_meta


def pytest_sessionfinish(session, exitstatus):
    """The run's cache goes with the run (in the xdist controller, or a run without xdist)."""
    if _OWN_CACHE and not hasattr(session.config, "workerinput"):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
