"""The training pairs' appearance randomisation (issue 23): one draw per pair, the same on its
frame, render and target; reproducible from the key; inside [0, 1]."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp.errors import ConfigError
from jaxcomp.tasks.inpaint import InpaintTrainConfig, _blur, augment_pairs


def _pairs(b=6):
    rng = np.random.default_rng(0)
    img = jnp.asarray(rng.uniform(size=(b, 24, 32, 3)), jnp.float32)
    holes = jnp.asarray(rng.uniform(size=(b, 24, 32)) < 0.2)
    return img, holes


def test_the_same_draw_changes_frame_render_and_target_alike():
    img, holes = _pairs()
    f, r, t = augment_pairs(jax.random.key(1), img, img, holes, img)
    for x in (f, r, t):
        assert x.shape == img.shape and float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    # Equal inputs stay equal up to the independent sensor noise (sigma <= 0.03) and the
    # render's blur, which skips its holes.
    assert float(jnp.mean(jnp.abs(f - t))) < 0.06
    cov = ~np.asarray(holes)
    assert float(np.mean(np.abs(np.asarray(f - r))[cov])) < 0.08
    # ... while the appearance itself moved, differently per pair.
    assert float(jnp.mean(jnp.abs(f - img))) > 0.05
    means = np.asarray(jnp.mean(f - img, axis=(1, 2, 3)))
    assert np.ptp(means) > 0.02


def test_a_key_is_one_draw():
    img, holes = _pairs()
    a = augment_pairs(jax.random.key(3), img, img, holes, img)
    b = augment_pairs(jax.random.key(3), img, img, holes, img)
    c = augment_pairs(jax.random.key(4), img, img, holes, img)
    np.testing.assert_array_equal(a[0], b[0])
    assert float(jnp.max(jnp.abs(a[0] - c[0]))) > 0.1


def test_the_blur_is_normalised_and_zero_sigma_is_the_identity():
    img, _ = _pairs(1)
    np.testing.assert_allclose(_blur(img[0], jnp.float32(0.0)), img[0], atol=1e-6)
    flat = jnp.full((10, 10, 3), 0.4)
    np.testing.assert_allclose(_blur(flat, jnp.float32(1.0)), flat, atol=1e-6)


def test_the_settings_are_checked():
    cfg = InpaintTrainConfig(data=("x",), refine=True, augment=True)
    assert cfg.refine and cfg.augment
    with pytest.raises(ConfigError, match="augment"):
        InpaintTrainConfig(data=("x",), augment="yes")
