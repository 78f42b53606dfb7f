"""The learned filler's frame stream, encoded once per source frame in the receiver stage.

The delayed frame I_t is the same at every display tick until the next frame arrives, so
:func:`jaxcomp.pipeline.prepare_frame` runs its encoder pass
(:func:`jaxcomp.models.inpaint.encode_frame`) and :func:`jaxcomp.pipeline.display_frame` runs
only the render stream: the same output, less work per tick.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp import camera, pipeline
from jaxcomp.models import inpaint as ip

H, W = 24, 40  # not multiples of the tiny net's 8: the padding path runs too


def _variables(model, seed=0):
    """Random weights with non-trivial running statistics and mask kernel."""
    v = ip.init_inpaint_params(model, seed)
    rng = np.random.default_rng(seed + 1)

    def jitter(path, x):
        name = str(getattr(path[-1], "key", path[-1]))
        if name == "mean":
            return x + jnp.asarray(rng.normal(0, 0.1, x.shape), x.dtype)
        if name == "var":
            return x * jnp.asarray(rng.uniform(0.5, 2.0, x.shape), x.dtype)
        if name == "mask_stem":
            return jnp.asarray(rng.normal(0, 0.3, x.shape), x.dtype)
        return x

    return jax.tree_util.tree_map_with_path(jitter, v)


def _images(b, seed=0):
    rng = np.random.default_rng(seed)
    frame = jnp.asarray(rng.uniform(0, 1, (H, W, 3)), jnp.float32)
    render = jnp.asarray(rng.uniform(0, 1, (b, H, W, 3)), jnp.float32)
    holes = jnp.asarray(rng.uniform(size=(b, H, W)) < 0.3)
    return frame, render, holes


@pytest.mark.parametrize("depth_input", [False, True])
def test_encode_frame_is_the_full_pass_frame_stream(depth_input):
    model = ip.variant_config("tiny", depth_input=depth_input)
    v = _variables(model)
    frame, render, holes = _images(1)
    depth = jnp.full((1, H, W), 2.0)
    f, r = ip.preprocess(model, frame[None], render, holes, depth)
    _, aux = jax.jit(lambda v, f, r: ip.InpaintNet(model).apply(v, f, r))(v, f, r)
    got = jax.jit(ip.encode_frame, static_argnums=1)(v, model, frame)
    assert len(got) == len(aux["frame_features"]) == len(model.widths) + 1
    for a, b in zip(got, aux["frame_features"], strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-5)


@pytest.mark.parametrize("b", [1, 3])
def test_predict_with_frame_features_equals_without(b):
    model = ip.variant_config("tiny")
    v = _variables(model)
    frame, render, holes = _images(b, seed=2)
    predict = jax.jit(ip.predict_inpaint, static_argnums=1)
    ref = predict(v, model, frame, render, holes)
    feats = ip.encode_frame(v, model, frame)
    got = predict(v, model, frame, render, holes, None, feats)
    assert got.shape == (b, H, W, 3)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=0, atol=1e-5)
    # Another frame's features give another output: they are what the net reads.
    other = ip.encode_frame(v, model, 1.0 - frame)
    assert float(jnp.abs(predict(v, model, frame, render, holes, None, other) - ref).max()) > 1e-3


def test_frame_features_refused_in_training_mode():
    model = ip.variant_config("tiny")
    v = _variables(model)
    frame, render, holes = _images(2)
    feats = ip.encode_frame(v, model, frame)
    with pytest.raises(ValueError, match="inference"):
        ip.apply_inpaint(v, model, frame[None], render, holes, train=True, frame_features=feats)


def _scene():
    rng = np.random.default_rng(4)
    K = np.array([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]], np.float32)
    vv, uu = np.mgrid[0:H, 0:W]
    depth = (3.0 + 0.5 * np.sin(uu / 5.0) + 0.3 * np.cos(vv / 4.0)).astype(np.float32)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    T_src = np.eye(4, dtype=np.float32)
    T_dst = np.asarray(camera.from_rotation_translation(
        camera.rot_y(jnp.float32(np.deg2rad(6.0))), jnp.asarray([0.1, 0.0, 0.4])))
    return rgb, depth, K, T_src, pipeline.PoseTarget(jnp.asarray(T_dst[None], jnp.float32))


@pytest.mark.slow
def test_display_reads_the_receivers_frame_features_and_does_less_work():
    model = ip.variant_config("tiny")
    cfg = pipeline.PipelineConfig(height=H, width=W, hole_fill="net", inpaint_model=model)
    params = pipeline.default_params(inpaint_params=_variables(model))
    rgb, depth, K, T_src, target = _scene()
    cloud = pipeline.prepare_frame(params, cfg, rgb, depth, K, T_src)
    assert cloud.frame_features is not None and len(cloud.frame_features) == 3
    with_f = pipeline.display_frame(params, cfg, cloud, target)
    bare = cloud._replace(frame_features=None)
    without = pipeline.display_frame(params, cfg, bare, target)
    holes = np.asarray(with_f.holes)
    assert 0.02 < holes.mean() < 0.9
    np.testing.assert_allclose(np.asarray(with_f.images), np.asarray(without.images), rtol=0,
                               atol=1e-5)
    # The one-jit graph takes the same path.
    comp = pipeline.compensate(params, cfg, rgb, depth, K, T_src, target)
    np.testing.assert_allclose(np.asarray(comp.images), np.asarray(with_f.images), rtol=0,
                               atol=1e-6)

    def flops(c):
        lowered = jax.jit(pipeline.display_frame, static_argnums=1).lower(params, cfg, c, target)
        cost = lowered.compile().cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        return float(cost["flops"])

    # Without the frame's encoder pass the display does fewer operations per tick.
    assert flops(cloud) < 0.9 * flops(bare)


def test_other_fillers_carry_no_frame_features():
    for fill in ("push_pull", "none"):
        cfg = pipeline.PipelineConfig(height=H, width=W, hole_fill=fill)
        rgb, depth, K, T_src, _ = _scene()
        cloud = pipeline.prepare_frame(pipeline.default_params(), cfg, rgb, depth, K, T_src)
        assert cloud.frame_features is None
