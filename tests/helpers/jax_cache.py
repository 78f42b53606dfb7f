"""A persistent XLA compilation cache for a block of tests (module fixtures use it).

jit's in-memory cache misses when a test jits a new closure of a graph compiled already (each
``fit`` or command-line run builds its own ``jax.jit``); the persistent cache keys on the
compiled program itself, so the second compile loads the first's executable.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import jax

_NAMES = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
          "jax_persistent_cache_min_entry_size_bytes")


@contextlib.contextmanager
def persistent_compilation_cache(path: Path | str, min_compile_s: float = 0.0):
    """Caches every compile of at least ``min_compile_s`` seconds in ``path`` for the block,
    then restores jax's settings."""
    from jax.experimental.compilation_cache import compilation_cache as cc

    old = {n: getattr(jax.config, n) for n in _NAMES}
    for n, v in zip(_NAMES, (str(path), float(min_compile_s), 0), strict=True):
        jax.config.update(n, v)
    cc.reset_cache()
    try:
        yield
    finally:
        for n, v in old.items():
            jax.config.update(n, v)
        cc.reset_cache()
