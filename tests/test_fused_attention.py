"""The fused CPU attention kernel against XLA's einsums: parity, gradients, vmap, the ViT, and
the build's failure path."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxcomp.models import fused_attention as fa
from jaxcomp.models.vit import ViT, ViTConfig

# float32 flash attention vs the two-pass softmax: the online rescaling and the kernel's exp
# (relative error ~2e-7) differ from XLA's by a few ulps of the output's scale.
RTOL = 2e-5


def _qkv(shape, seed, spread=1.0):
    rng = np.random.default_rng(seed)
    return tuple(jnp.asarray(spread * rng.standard_normal(shape), jnp.float32)
                 for _ in range(3))


@pytest.fixture(scope="module", autouse=True)
def kernel():
    # The kernel is opt-in (attention "fused-cpu"): without a compiler its tests skip.
    if not fa.available():
        pytest.skip(fa.unavailable_reason())


@pytest.mark.parametrize("shape", [(1, 64), (2, 3, 31, 64), (2, 65, 32), (1, 129, 128),
                                   (3, 300, 64), (1, 1, 257, 64)])
def test_matches_einsums(shape):
    q, k, v = _qkv(shape, seed=sum(shape))
    scale = shape[-1] ** -0.5
    got = jax.jit(lambda q, k, v: fa.attention(q, k, v, scale, require=True))(q, k, v)
    want = fa.reference_attention(q, k, v, scale)
    assert got.shape == want.shape and got.dtype == jnp.float32
    np.testing.assert_allclose(got, want, rtol=0, atol=RTOL * float(jnp.abs(v).max()))


def test_peaked_logits_are_stable():
    # Logits of +-400: the running max must keep every exp finite (a plain exp overflows).
    q, k, v = _qkv((2, 200, 64), seed=1, spread=5.0)
    got = fa.attention(q, k, v, 1.0, require=True)
    want = fa.reference_attention(q, k, v, 1.0)
    assert bool(jnp.isfinite(got).all())
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4 * float(jnp.abs(v).max()))


def test_takes_the_kernel():
    # The kernel, not the fallback, is what the jitted graph calls.
    q, k, v = _qkv((1, 2, 40, 64), seed=2)
    hlo = jax.jit(lambda q, k, v: fa.attention(q, k, v, 0.125)).lower(q, k, v).as_text()
    assert fa.TARGET in hlo
    q16 = q[..., :48]  # a head dim it was not compiled for: the einsums
    hlo = jax.jit(lambda q: fa.attention(q, q, q, 0.125)).lower(q16).as_text()
    assert fa.TARGET not in hlo


def test_gradients_are_the_einsums():
    q, k, v = _qkv((2, 9, 32), seed=3)
    check_grads(lambda q, k, v: fa.attention(q, k, v, 32**-0.5), (q, k, v), order=1,
                modes=("rev",), atol=2e-2, rtol=2e-2)
    g = jax.grad(lambda q: fa.attention(q, k, v, 0.2).sum())(q)
    g_ref = jax.grad(lambda q: fa.reference_attention(q, k, v, 0.2).sum())(q)
    np.testing.assert_allclose(g, g_ref, rtol=1e-5, atol=1e-6)


def test_vmap():
    q, k, v = _qkv((4, 2, 33, 64), seed=4)
    f = lambda q, k, v: fa.attention(q, k, v, 0.125, require=True)  # noqa: E731
    np.testing.assert_allclose(jax.jit(jax.vmap(f))(q, k, v), f(q, k, v), rtol=0, atol=1e-6)


def test_vit_fused_equals_einsum():
    # head dim 64: the fused kernel in every block, against the einsum model, same params.
    cfg = ViTConfig(embed_dim=128, depth=1, num_heads=2, mlp_dim=256, patch_size=14,
                    pos_grid=4, intermediate_layers=(0,), attention="fused-cpu")
    x = jnp.asarray(np.random.default_rng(5).standard_normal((1, 56, 70, 3)), jnp.float32)
    model = ViT(cfg)
    params = jax.jit(model.init)(jax.random.PRNGKey(0), x)
    out, aux = jax.jit(model.apply)(params, x)
    ref, ref_aux = jax.jit(ViT(dataclasses.replace(cfg, attention="einsum")).apply)(params, x)
    scale = float(jnp.abs(ref).max())
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-5 * scale)
    for a, b in zip(aux["intermediates"], ref_aux["intermediates"], strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * float(jnp.abs(b).max()))


def test_unbuildable_kernel(monkeypatch, tmp_path):
    # No compiler: required attention names the reason in one line; "auto" falls back.
    monkeypatch.setenv("JAXCOMP_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-g++"))
    monkeypatch.setattr(fa, "_state", {})
    assert not fa.available()
    reason = fa.unavailable_reason()
    assert "no C++ compiler" in reason and "\n" not in reason
    q, k, v = _qkv((1, 20, 64), seed=6)
    with pytest.raises(fa.FusedAttentionUnavailable, match="no C.. compiler"):
        fa.attention(q, k, v, 0.125, require=True)
    np.testing.assert_allclose(fa.attention(q, k, v, 0.125),
                               fa.reference_attention(q, k, v, 0.125), rtol=0, atol=0)
    assert not list(tmp_path.glob("*.so"))


def test_built_once_per_key(monkeypatch, tmp_path):
    # A fresh cache builds the library atomically under the key's name; a second load reuses it.
    monkeypatch.setenv("JAXCOMP_CACHE", str(tmp_path))
    path = fa.library_path()
    assert path.parent == tmp_path and path.name.startswith("attention-")
    fa._build(path)
    assert path.is_file() and [p.name for p in tmp_path.iterdir()] == [path.name]
    monkeypatch.setenv("CXX", "clang++-does-not-exist")
    assert fa.library_path() != path  # the compiler is part of the key
