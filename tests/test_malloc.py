"""jaxcomp._malloc: XLA's CPU buffers stay resident between calls (no page faults)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# Page faults per call of a jitted op with a 64 MiB output, fewest of three rounds of 5 calls
# after a warm-up. Minor faults count the pages that had to be mapped back in.
SNIPPET = """
import resource
import jaxcomp
import jax, jax.numpy as jnp
from jaxcomp import _malloc
f = jax.jit(lambda x: jnp.sin(x) * 2.0 + x)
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


def _faults(mode: str) -> tuple[str, float]:
    env = dict(os.environ, JAXCOMP_MALLOC=mode, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SNIPPET], env=env, capture_output=True,
                         text=True, check=True, timeout=300).stdout.split()
    return out[-2], float(out[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt only")
def test_tuned_allocator_keeps_xla_buffers_resident():
    state, tuned = _faults("tuned")
    if state == "unsupported":
        pytest.skip("not glibc")
    assert state == "tuned"
    system_state, system = _faults("system")
    assert system_state == "system"
    if system < 0.5 * PAGES:
        pytest.skip(f"this allocator keeps the buffers anyway ({system:.0f} faults per call)")
    assert tuned <= 0.25 * system, (tuned, system)


def test_tune_is_idempotent_and_reports_its_state():
    from jaxcomp import _malloc

    first = _malloc.state()
    assert first in ("tuned", "system", "unsupported")
    assert _malloc.tune() == first == _malloc.state()
