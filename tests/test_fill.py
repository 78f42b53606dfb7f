"""Depth fill policies and push-pull."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from jaxcomp import fill


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_connected_to_top_matches_labelling(seed):
    rng = np.random.default_rng(seed)
    mask = ndimage.binary_opening(rng.uniform(size=(40, 50)) < 0.55)
    # A U-shaped channel that only horizontal propagation can follow back up.
    mask[0:20, 5] = True
    mask[20, 5:30] = True
    mask[8:21, 30] = True
    lab, _ = ndimage.label(mask)  # 4-connectivity
    top = set(lab[0][lab[0] > 0].tolist())
    want = np.isin(lab, list(top)) & mask
    got = np.asarray(fill.connected_to_top(jnp.asarray(mask)))
    np.testing.assert_array_equal(got, want)


def test_push_pull_keeps_valid_and_fills_holes():
    # Jitted, as the pipeline runs it: op by op, each pyramid level's pads, reshapes and sums
    # were ~180 small XLA compilations (the shapes halve at every level).
    push_pull = jax.jit(fill.push_pull)
    rng = np.random.default_rng(0)
    img = rng.uniform(size=(33, 47, 3)).astype(np.float32)
    valid = rng.uniform(size=(33, 47)) > 0.3
    out = np.asarray(push_pull(jnp.asarray(img), jnp.asarray(valid)))
    np.testing.assert_array_equal(out[valid], img[valid])
    assert np.all(np.isfinite(out))
    assert out.min() >= img[valid].min() - 1e-6 and out.max() <= img[valid].max() + 1e-6
    const = np.asarray(push_pull(jnp.full((20, 30), 3.0), jnp.asarray(valid[:20, :30])))
    np.testing.assert_allclose(const, 3.0, rtol=1e-6)


def scene_depth():
    d = np.full((30, 40), 4.0, np.float32)
    d[:8] = 0.0  # sky, touching the top border
    d[10:14, 10:14] = 0.0  # an interior dropout
    d[20:28, 25:35] = 0.1  # a leaf closer than the minimum range
    return d


@pytest.mark.parametrize("interior,expect", [("neighbors", 4.0), ("near", 0.2), ("far", 50.0)])
def test_fill_policies(interior, expect):
    d, keep = fill.fill_depth(jnp.asarray(scene_depth()), fill.DepthFill(interior=interior))
    d = np.asarray(d)
    assert np.all(np.asarray(keep))
    np.testing.assert_allclose(d[:8], 50.0)
    np.testing.assert_allclose(d[11, 11], expect, rtol=1e-5)
    np.testing.assert_allclose(d[24, 30], expect, rtol=1e-5)
    np.testing.assert_allclose(d[15, 5], 4.0)


def test_drop_policies():
    d, keep = fill.fill_depth(jnp.asarray(scene_depth()), fill.DepthFill(sky="drop",
                                                                          interior="drop"))
    keep = np.asarray(keep)
    assert not keep[:8].any() and not keep[11, 11] and keep[15, 5]


def test_bad_policy_names():
    with pytest.raises(ValueError, match="interior"):
        fill.DepthFill(interior="magic")
    with pytest.raises(ValueError, match="sky"):
        fill.DepthFill(sky="up")


def test_the_smooth_pull_keeps_valid_pixels_and_has_no_square_blocks():
    # A wide hole between a red left and a blue right edge: the nearest pull fills it with
    # constant squares of the coarse levels, the bilinear pull with a gradient.
    h, w = 64, 96
    img = np.zeros((h, w, 3), np.float32)
    img[:, :8, 0] = 1.0
    img[:, -8:, 2] = 1.0
    valid = np.zeros((h, w), bool)
    valid[:, :8] = valid[:, -8:] = True
    blocky = np.asarray(fill.push_pull(jnp.asarray(img), jnp.asarray(valid)))
    smooth = np.asarray(fill.push_pull(jnp.asarray(img), jnp.asarray(valid), smooth=True))
    np.testing.assert_array_equal(smooth[valid], img[valid])
    assert np.all(np.isfinite(smooth)) and smooth.min() >= 0.0 and smooth.max() <= 1.0
    # Largest jump between horizontal neighbours inside the hole: the nearest pull's square
    # edges are steps, the bilinear pull's gradient is gentle.
    jump = lambda x: np.abs(np.diff(x[:, 8:-8], axis=1)).max()  # noqa: E731
    assert jump(smooth) < 0.5 * jump(blocky), (jump(smooth), jump(blocky))
    const = np.asarray(fill.push_pull(jnp.full((20, 30), 3.0), jnp.asarray(valid[:20, :30]),
                                      smooth=True))
    np.testing.assert_allclose(const, 3.0, rtol=1e-6)
