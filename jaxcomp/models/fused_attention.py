"""Fused multi-head attention on XLA CPU, a flash-attention kernel behind ``jax.ffi``.

XLA CPU lowers ``softmax(q k^T * scale) v`` to two batched matmuls around a softmax, so it
writes and rereads the (T, T) scores of every head: at 518x924 (2443 tokens) a ViT-S block's
scores are 143 MB and its attention is memory-bound, about 2.5x slower than torch's fused
``scaled_dot_product_attention`` on the same CPU (``eval/bench_depth.py --split``). Nothing XLA
offers closes that (its oneDNN dots, ``jax.nn.dot_product_attention``'s XLA path, query or key
blocking in ``lax.map``/``scan``, bf16: see the README). This module runs the flash-attention
forward (Dao et al. 2022, Alg. 1) of ``csrc/attention.cc`` instead, as an XLA FFI custom call on
XLA's own intra-op thread pool, inside the same jit graph (no host round trip).

The kernel is C++ built on first use with the machine's ``g++`` (``$CXX``) for its own CPU
(``-march=native``) into ``$JAXCOMP_CACHE`` (default ``~/.cache/jaxcomp``), keyed by the source,
the compiler, jaxlib and the CPU's flags; where it cannot be built, :func:`available` is False
and :func:`attention` computes the same function with XLA's einsums. Only float32 with head
dims 32, 64 or 128 on CPU take the kernel; other dtypes, head dims and platforms (GPU) take the
einsums. The backward pass is always the einsums' (the kernel is a forward for inference;
training through it recomputes the scores in XLA).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp.errors import JaxcompError

__all__ = ["attention", "reference_attention", "available", "unavailable_reason", "describe",
           "library_path", "FusedAttentionUnavailable", "HEAD_DIMS", "TARGET"]

SOURCE = Path(__file__).parent / "csrc" / "attention.cc"
TARGET = "jaxcomp_attention"
HEAD_DIMS = (32, 64, 128)  # the kernel's compiled head dims (ViT-S/B/L use 64)
_FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC")


class FusedAttentionUnavailable(JaxcompError):
    """The fused kernel cannot be built or loaded here (no compiler, or it failed)."""


def reference_attention(q: jax.Array, k: jax.Array, v: jax.Array, scale: float) -> jax.Array:
    """softmax(q k^T * scale) v with XLA's einsums (float32 softmax).

    Args:
      q, k, v: (..., T, D) with the same leading dims.
      scale: the logits' factor, usually D**-0.5.

    Returns:
      (..., T, D), q's dtype.
    """
    s = jnp.matmul(q * jnp.asarray(scale, q.dtype), jnp.swapaxes(k, -1, -2))
    p = jax.nn.softmax(s.astype(jnp.float32), axis=-1).astype(q.dtype)
    return jnp.matmul(p, v)


def _cache_dir() -> Path:
    if os.environ.get("JAXCOMP_CACHE"):
        return Path(os.environ["JAXCOMP_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxcomp"


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CXX", "g++"))


def library_path() -> Path:
    """Where the kernel for this source, compiler, jaxlib and CPU is (or will be) built."""
    import jaxlib

    cxx = _compiler() or "none"
    key = "\n".join([SOURCE.read_text(), cxx, " ".join(_FLAGS), jaxlib.__version__,
                     platform.machine(), _cpu_flags()])
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return _cache_dir() / f"attention-{digest}.so"


def _build(path: Path) -> None:
    cxx = _compiler()
    if cxx is None:
        raise FusedAttentionUnavailable(
            f"fused attention: no C++ compiler ({os.environ.get('CXX', 'g++')}) to build "
            f"{SOURCE.name}; install g++ or use attention 'einsum'")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    cmd = [cxx, *_FLAGS, f"-I{jax.ffi.include_dir()}", str(SOURCE), "-o", tmp]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            tail = " ".join(r.stderr.strip().splitlines()[-3:])
            raise FusedAttentionUnavailable(f"fused attention: {Path(cxx).name} failed to build "
                                            f"{SOURCE.name}: {tail}")
        os.replace(tmp, path)  # atomic: a concurrent build or a killed one leaves no torn file
    finally:
        Path(tmp).unlink(missing_ok=True)


_lock = threading.Lock()
_state: dict[str, object] = {}


def _load() -> None:
    """Builds (once per machine) and registers the kernel; raises FusedAttentionUnavailable."""
    with _lock:
        if "error" in _state:
            raise _state["error"]  # type: ignore[misc]
        if "lib" in _state:
            return
        try:
            path = library_path()
            if not path.is_file():
                _build(path)
            try:
                lib = ctypes.cdll.LoadLibrary(str(path))
            except OSError as e:
                raise FusedAttentionUnavailable(
                    f"fused attention: cannot load {path}: {e}") from None
            jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.JaxcompAttention),
                                        platform="cpu")
        except FusedAttentionUnavailable as e:
            _state["error"] = e
            raise
        _state["lib"] = lib


def available() -> bool:
    """Whether the fused kernel is built and registered here (builds it on the first call)."""
    try:
        _load()
    except FusedAttentionUnavailable:
        return False
    return True


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (one line), or None."""
    return None if available() else str(_state["error"])


def _takes_kernel(q: jax.Array) -> bool:
    return q.dtype == jnp.float32 and q.shape[-1] in HEAD_DIMS and q.ndim >= 2


def _fused_forward(q, k, v, scale):
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct(q.shape, q.dtype),
                            vmap_method="broadcast_all")
    return call(q, k, v, scale=np.float32(scale))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _attention(q, k, v, scale):
    return jax.lax.platform_dependent(
        q, k, v, cpu=lambda q, k, v: _fused_forward(q, k, v, scale),
        default=lambda q, k, v: reference_attention(q, k, v, scale))


def _attention_fwd(q, k, v, scale):
    return _attention(q, k, v, scale), (q, k, v)


def _attention_bwd(scale, res, g):
    q, k, v = res
    _, vjp = jax.vjp(lambda q, k, v: reference_attention(q, k, v, scale), q, k, v)
    return vjp(g)


_attention.defvjp(_attention_fwd, _attention_bwd)


def attention(q: jax.Array, k: jax.Array, v: jax.Array, scale: float,
              require: bool = False) -> jax.Array:
    """softmax(q k^T * scale) v, fused on CPU where the kernel is available.

    Args:
      q, k, v: (..., T, D) with the same shape.
      scale: the logits' factor (static), usually D**-0.5.
      require: raise instead of computing with the einsums when the kernel cannot be built.

    Returns:
      (..., T, D), q's dtype; within 1e-5 (relative to v's scale) of
      :func:`reference_attention` in float32.

    Raises:
      FusedAttentionUnavailable: ``require`` and the kernel cannot be built here.
      ValueError: q, k and v differ in shape.
    """
    if not (q.shape == k.shape == v.shape):
        raise ValueError(f"attention: q, k, v shapes differ: {q.shape}, {k.shape}, {v.shape}")
    if require:
        _load()
    if not _takes_kernel(q) or not available():
        return reference_attention(q, k, v, scale)
    return _attention(q, k, v, float(scale))


def describe() -> str:
    """The attention the depth model's default (``ViTConfig.attention="auto"``) takes on this
    process's default backend, for run records: "fused (...)" or "einsum (why)"."""
    backend = jax.default_backend()
    if backend != "cpu":
        return f"einsum (XLA on {backend}; the fused kernel is CPU-only)"
    if available():
        return "fused (jaxcomp flash-attention CPU kernel, float32)"
    return f"einsum ({unavailable_reason()})"
