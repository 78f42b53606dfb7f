"""jaxcomp._malloc: import changes nothing, the entry points tune, what tune() reports, and
that glibc then keeps large blocks resident."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from jaxcomp import _malloc


def _glibc() -> bool:
    """Whether this process runs on glibc, asked independently of jaxcomp._malloc."""
    try:
        return bool(os.confstr("CS_GNU_LIBC_VERSION"))
    except (ValueError, OSError, AttributeError):
        return False


GLIBC = sys.platform.startswith("linux") and _glibc()
needs_glibc = pytest.mark.skipif(not GLIBC, reason="glibc mallopt only")


def _run(snippet: str, mode: str | None, timeout: float = 300) -> list[str]:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop(_malloc.ENV, None)
    if mode is not None:
        env[_malloc.ENV] = mode
    return subprocess.run(
        [sys.executable, "-c", snippet],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=timeout,
    ).stdout.split()


# ------------------------------------------------------------ no side effect on import
# Importing the library (and its heavy modules) changes nothing in the process: the state is
# still None, in every mode of the environment.
IMPORT_SNIPPET = """
import jaxcomp, jaxcomp.pipeline, jaxcomp.runtime, jaxcomp.cli
from jaxcomp import _malloc
print(_malloc.state())
"""


@pytest.mark.slow
@pytest.mark.parametrize("mode", [None, "tuned", "system"])
def test_import_leaves_the_allocator_alone(mode):
    assert _run(IMPORT_SNIPPET, mode) == ["None"]


# --------------------------------------------------------------------- reported state
@pytest.mark.parametrize(
    "mode,expected",
    [
        (None, "tuned" if GLIBC else "unsupported"),
        ("tuned", "tuned" if GLIBC else "unsupported"),
        ("system", "system"),
        (" System\n", "system"),
    ],
)
def test_tune_reports_what_it_did(mode, expected):
    assert _run("import jaxcomp._malloc as m; print(m.tune(), m.state())", mode) == [
        expected, expected]


# The entry points that own their process tune it: the console script (before it imports a
# command), and a Runtime on the wall clock (not one on simulated time).
CLI_SNIPPET = """
import contextlib, io
from jaxcomp import _malloc, cli
with contextlib.redirect_stdout(io.StringIO()):
    cli.main([])
print(_malloc.state())
"""
RUNTIME_SNIPPET = """
import numpy as np
from jaxcomp import _malloc, pipeline
from jaxcomp.runtime import CameraModel, Runtime, RuntimeConfig
cam = CameraModel(64, 48, np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), np.eye(4))
for sync in (True, False):
    with Runtime(cam, pipeline.PipelineConfig(48, 64), pipeline.default_params(),
                 RuntimeConfig(sync=sync)):
        print(_malloc.state())
"""


def test_benchmark_script_tunes_only_when_run():
    # eval/bench_render.py tunes before its imports when run as a script; imported (as the
    # tests do), it leaves the allocator alone.
    path = Path(__file__).resolve().parents[1] / "eval" / "bench_render.py"
    snippet = (f"import importlib.util as u; s = u.spec_from_file_location('br', {str(path)!r}); "
               "m = u.module_from_spec(s); s.loader.exec_module(m); print(m._malloc.state())")
    assert _run(snippet, None) == ["None"]


@pytest.mark.parametrize("mode", [None, "system"])
def test_console_script_tunes(mode):
    want = "system" if mode == "system" else ("tuned" if GLIBC else "unsupported")
    assert _run(CLI_SNIPPET, mode) == [want]


@pytest.mark.slow
@pytest.mark.parametrize("mode", [None, "system"])
def test_wall_clock_runtime_tunes_simulated_time_does_not(mode):
    want = "system" if mode == "system" else ("tuned" if GLIBC else "unsupported")
    assert _run(RUNTIME_SNIPPET, mode) == ["None", want]


def _fresh_module():
    """A second copy of jaxcomp._malloc, in its state before tune() ran."""
    spec = importlib.util.spec_from_file_location("_malloc_fresh", _malloc.__file__)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_state_is_none_until_tune_and_fixed_after(monkeypatch):
    monkeypatch.setenv(_malloc.ENV, "system")
    m = _fresh_module()
    assert m.state() is None
    assert m.tune() == "system" == m.state()
    # tune() decides once per process: a later change of the environment changes nothing.
    monkeypatch.setenv(_malloc.ENV, "tuned")
    assert m.tune() == "system" == m.state()


@needs_glibc
def test_tune_on_glibc_applies_the_settings_once():
    # In a subprocess: tuning the pytest process would change it for every later test.
    snippet = ("import os; import jaxcomp._malloc as m; a = m.tune(); "
               "os.environ[m.ENV] = 'system'; print(a, m.tune(), m.state())")
    assert _run(snippet, None) == ["tuned", "tuned", "tuned"]


def test_not_linux_is_unsupported(monkeypatch):
    monkeypatch.delenv(_malloc.ENV, raising=False)
    m = _fresh_module()
    monkeypatch.setattr(sys, "platform", "darwin")
    assert m.tune() == "unsupported" == m.state()


def test_settings_are_the_documented_values():
    assert {name: value for name, _, value in _malloc.SETTINGS} == {
        "M_ARENA_MAX": 1,
        "M_MMAP_MAX": 0,
        "M_TRIM_THRESHOLD": 1 << 30,
        "M_TOP_PAD": 256 << 20,
    }


# ------------------------------------------------------- observable effect on glibc malloc
# A 64 MiB block is above glibc's largest dynamic mmap threshold (32 MiB), so the system
# allocator mmaps it and unmaps it on free; the tuned one serves it from the heap and keeps
# it. Prints: state, fraction of the block returned to the OS by free, page faults of touching
# a second such block (per page of it). TUNE: whether the snippet calls tune() (an entry point)
# or only imports the library.
MALLOC_SNIPPET = """
import ctypes, os, resource
import jaxcomp, jaxcomp.pipeline
from jaxcomp import _malloc
if TUNE:
    _malloc.tune()
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
N, PAGE = 64 << 20, os.sysconf("SC_PAGE_SIZE")
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
p = libc.malloc(N); ctypes.memset(p, 1, N)
r0 = rss(); libc.free(p); released = (r0 - rss()) / N
f0 = faults(); p = libc.malloc(N); ctypes.memset(p, 1, N); refault = (faults() - f0) / (N // PAGE)
libc.free(p)
print(_malloc.state(), released, refault)
"""


def _malloc_run(tune: bool, mode: str | None) -> tuple[str, float, float]:
    state, released, refault = _run(MALLOC_SNIPPET.replace("TUNE", str(tune)), mode, timeout=60)
    return state, float(released), float(refault)


@needs_glibc
def test_tuned_malloc_keeps_large_blocks_system_returns_them():
    state, released, refault = _malloc_run(True, None)
    assert state == "tuned"
    assert released < 0.1 and refault < 0.1, (released, refault)
    state, released, refault = _malloc_run(True, "system")
    assert state == "system"
    assert released > 0.9 and refault > 0.9, (released, refault)


@needs_glibc
def test_importing_the_library_keeps_glibcs_behaviour():
    # The behaviour, not only the state: after `import jaxcomp` alone, glibc still maps a
    # large block and unmaps it on free, as in a process that never saw the library.
    state, released, refault = _malloc_run(False, None)
    assert state == "None"
    assert released > 0.9 and refault > 0.9, (released, refault)


# Page faults per call of a jitted op with a 64 MiB output, fewest of three rounds of 5 calls
# after a warm-up. Minor faults count the pages that had to be mapped back in. The op is a
# cheap elementwise one: what is measured is where its output buffer comes from, and a
# transcendental one (sin) only made each of the 27 calls compute-bound.
SNIPPET = """
import resource
from jaxcomp import _malloc
_malloc.tune()  # as an entry point does, before jax starts its threads
import jax, jax.numpy as jnp
f = jax.jit(lambda x: x * 2.0 + 1.0)
x = jnp.ones((4096, 4096), jnp.float32)
for _ in range(12):
    f(x).block_until_ready()
rounds = []
for _ in range(3):
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        f(x).block_until_ready()
    rounds.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0) / 5)
print(_malloc.state(), min(rounds))
"""
PAGES = (64 << 20) // 4096


@pytest.mark.slow
@needs_glibc
def test_tuned_allocator_keeps_xla_buffers_resident():
    state, tuned = _run(SNIPPET, "tuned")
    assert state == "tuned"
    system_state, system = _run(SNIPPET, "system")
    assert system_state == "system"
    tuned, system = float(tuned), float(system)
    if system < 0.5 * PAGES:
        pytest.skip(f"this allocator keeps the buffers anyway ({system:.0f} faults per call)")
    assert tuned <= 0.25 * system, (tuned, system)
