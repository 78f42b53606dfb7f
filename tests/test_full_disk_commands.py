"""Every long-running command, when its outputs cannot be written, ends with one line.

A small tmpfs needs privileges a test does not have, so the full disk is made with the
kernel's file-size limit (``RLIMIT_FSIZE``, SIGXFSZ ignored): in the subprocess, a write that
would take a file past ``LIMIT`` bytes fails with ``OSError(EFBIG)``, as a write to a full
disk fails with ENOSPC, at whatever file the command writes first that is large enough: an
image, a video, a checkpoint, a results file. Each case asserts exit 1, a last line
``jaxcomp: error: ...`` and no traceback, and that nothing complete-looking is left (the
checks of tests/test_interrupt_commands.py). The persistent compilation cache is off in the
subprocess: its own writes would fail first.
"""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_interrupt_commands import CASES, _argv, bag, drives  # noqa: F401 (fixtures)

# Bytes: below each command's first big output (synth's and extract's 32x24 images are 1.8 kB).
LIMIT = {"synth": 1000, "extract": 1000, "train dynamics": 400}  # its checkpoints: 3 numbers
DEFAULT_LIMIT = 6000


def _limited(limit: int):
    def set_limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return set_limit


def _run_full(argv: list[str], cwd: Path, limit: int) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["JAXCOMP_PROGRESS_S"] = "0"
    return subprocess.run([sys.executable, "-m", "jaxcomp.cli", *argv], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300,
                          preexec_fn=_limited(limit))


# Fast: synth and eval offline; the rest are slow (each compiles its graph afresh).
FAST = ("synth", "eval offline")


@pytest.mark.parametrize("cmd", [pytest.param(c, marks=() if c in FAST else pytest.mark.slow)
                                 for c in CASES if c != "bench"])
def test_a_full_disk_is_one_line_and_leaves_nothing_complete(cmd, drives, request,  # noqa: F811
                                                             tmp_path):
    bag_path = request.getfixturevalue("bag") if cmd == "extract" else None
    out = tmp_path / "out"
    out.mkdir()
    r = _run_full(_argv(cmd, drives, bag_path, out), tmp_path, LIMIT.get(cmd, DEFAULT_LIMIT))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert lines[-1].startswith("jaxcomp: error: ") and "too large" in lines[-1], lines[-3:]
    CASES[cmd][1](out)
