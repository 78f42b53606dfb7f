"""The ViT's attention choices: jax.nn.dot_product_attention against the einsums (values and
gradients), what "auto" takes per platform, and that no attention needs a C++ compiler."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp.models import vit
from jaxcomp.models.vit import ViT, ViTConfig

# float32: dot_product_attention's XLA path and the einsums differ only in where the scale is
# applied and in the softmax's reduction order, a few ulps of the output's scale.
DPA_ATOL = 1e-5  # relative to max |output|
DPA_GRAD_RTOL = 1e-4  # gradients: a longer chain of the same few-ulp differences

SMALL = ViTConfig(embed_dim=128, depth=2, num_heads=2, mlp_dim=256, patch_size=14,
                  pos_grid=4, intermediate_layers=(0, 1))


def _qkv(seed: int, shape=(3, 2, 2, 57, 64), spread: float = 1.0) -> jax.Array:
    """A fused projection's output (3, B, heads, T, head_dim)."""
    return jnp.asarray(spread * np.random.default_rng(seed).standard_normal(shape), jnp.float32)


@pytest.mark.parametrize("spread", [1.0, 4.0])
def test_dpa_matches_einsums(spread):
    qkv = _qkv(0, spread=spread)
    got = jax.jit(lambda x: vit._attend("dpa", x))(qkv)
    want = jax.jit(lambda x: vit._attend("einsum", x))(qkv)
    assert got.shape == want.shape == (2, 57, 128) and got.dtype == jnp.float32
    np.testing.assert_allclose(got, want, rtol=0, atol=DPA_ATOL * float(jnp.abs(want).max()))


def test_dpa_gradient_matches_einsums():
    qkv = _qkv(1, shape=(3, 1, 2, 23, 32))
    w = jnp.asarray(np.random.default_rng(2).standard_normal((1, 23, 64)), jnp.float32)
    grads = {kind: jax.jit(jax.grad(lambda x, kind=kind: (vit._attend(kind, x) * w).sum()))(qkv)
             for kind in ("dpa", "einsum")}
    scale = float(jnp.abs(grads["einsum"]).max())
    np.testing.assert_allclose(grads["dpa"], grads["einsum"], rtol=0,
                               atol=DPA_GRAD_RTOL * scale)


def _image(seed: int = 5) -> jax.Array:
    return jnp.asarray(np.random.default_rng(seed).standard_normal((1, 56, 70, 3)), jnp.float32)


@pytest.fixture(scope="module")
def vit_params():
    return jax.jit(ViT(SMALL).init)(jax.random.PRNGKey(0), _image())


@pytest.mark.slow
def test_vit_dpa_equals_einsum(vit_params):
    x = _image()
    out = {a: jax.jit(ViT(dataclasses.replace(SMALL, attention=a)).apply)(vit_params, x)
           for a in ("dpa", "einsum")}
    for a, b in zip(jax.tree.leaves(out["dpa"]), jax.tree.leaves(out["einsum"]), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=DPA_ATOL * float(jnp.abs(b).max()))


def test_auto_takes_the_cpu_default_on_cpu(vit_params):
    # "auto" lowered for CPU is CPU_ATTENTION's graph: the same numbers, bit for bit.
    x = _image()
    auto = jax.jit(ViT(SMALL).apply)(vit_params, x)
    named = jax.jit(ViT(dataclasses.replace(SMALL, attention=vit.CPU_ATTENTION)).apply)(
        vit_params, x)
    for a, b in zip(jax.tree.leaves(auto), jax.tree.leaves(named), strict=True):
        np.testing.assert_array_equal(a, b)


def test_resolution_and_description():
    assert SMALL.attention == ViTConfig().attention == "auto"
    assert vit.CPU_ATTENTION in ("einsum", "dpa")
    assert vit.resolve_attention("auto", "cpu") == vit.CPU_ATTENTION
    assert vit.resolve_attention("auto", "cuda") == vit.resolve_attention("auto", "gpu") == "dpa"
    assert vit.resolve_attention("einsum", "cuda") == "einsum"
    for gone in ("fused", "fused-cpu"):  # the removed C++ kernel's names
        with pytest.raises(ValueError, match=f"unknown attention '{gone}'"):
            vit.resolve_attention(gone, "cpu")
    d = vit.describe_attention(SMALL, backend="cuda")
    assert d == {"setting": "auto", "implementation": "dpa", "backend": "cuda",
                 "description": "jax.nn.dot_product_attention, implementation=None"}
    d = vit.describe_attention()  # this process's backend (CPU in the tests)
    assert d["implementation"] == vit.resolve_attention("auto", jax.default_backend())

    class DepthConfig:  # a depth model's config: its ViT's attention
        vit = dataclasses.replace(SMALL, attention="einsum")

    assert vit.describe_attention(DepthConfig())["implementation"] == "einsum"


def test_unknown_attention_fails_when_traced():
    with pytest.raises(ValueError, match="unknown attention 'flash'"):
        ViT(dataclasses.replace(SMALL, attention="flash")).init(jax.random.PRNGKey(0), _image())


def test_auto_lowers_for_cpu_and_gpu_in_one_export(vit_params):
    # Exported for both platforms (no GPU needed): each takes its own branch of "auto", the
    # GPU's being dot_product_attention, and both lower.
    from jax import export

    exp = export.export(jax.jit(ViT(SMALL).apply), platforms=["cpu", "cuda"])(vit_params,
                                                                            _image())
    assert exp.platforms == ("cpu", "cuda")


# No attention compiles C++ (the fused CPU kernel was removed, eval/results/
# bench_depth_attention.json): with no compiler at all, the default traces and runs.
NO_CXX = """
import importlib.util, jax, jax.numpy as jnp
from jaxcomp.models.vit import ViT, ViTConfig
cfg = ViTConfig(embed_dim=128, depth=1, num_heads=2, mlp_dim=256, pos_grid=4,
                intermediate_layers=(0,))
x = jnp.ones((1, 28, 28, 3))
params = jax.jit(ViT(cfg).init)(jax.random.PRNGKey(0), x)
jax.block_until_ready(jax.jit(ViT(cfg).apply)(params, x))
print(importlib.util.find_spec("jaxcomp.models.fused_attention") is None)
"""


def test_default_needs_no_compiler(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu", CXX=str(tmp_path / "no-such-g++"),
               JAXCOMP_CACHE=str(tmp_path), PATH="/nonexistent")
    out = subprocess.run([sys.executable, "-c", NO_CXX], env=env, capture_output=True,
                         text=True, check=True, timeout=300).stdout.split()
    assert out == ["True"]
    assert not list(tmp_path.iterdir())
