"""The refine filler (issue 23): push-pull's fill corrected by the network and blended back by
its own confidence, and the graph running a network at its trained scale."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxcomp import pipeline
from jaxcomp.fill import push_pull
from jaxcomp.graph import inpaint_scale_for
from jaxcomp.models import inpaint as ip


@pytest.fixture(scope="module")
def inputs():
    rng = np.random.default_rng(0)
    frame = jnp.asarray(rng.uniform(size=(1, 32, 48, 3)), jnp.float32)
    render = jnp.asarray(rng.uniform(size=(2, 32, 48, 3)), jnp.float32)
    holes = jnp.asarray(rng.uniform(size=(2, 32, 48)) < 0.3)
    return frame, render, holes


def _with_confidence_bias(variables, bias: float):
    head = dict(variables["params"]["head"])
    head["bias"] = head["bias"].at[3].set(bias)
    head["kernel"] = head["kernel"].at[..., 3].set(0.0)
    return {**variables, "params": {**variables["params"], "head": head}}


def test_the_confidence_blends_between_push_pull_and_the_network(inputs):
    frame, render, holes = inputs
    model = ip.variant_config("tiny", refine=True)
    v = ip.init_inpaint_params(model, seed=1)
    pp = jax.vmap(lambda r, h: push_pull(r, ~h))(render, holes)
    # Confidence pinned to 0: exactly push-pull's fill, whatever the network's image.
    off, aux = ip.apply_inpaint(_with_confidence_bias(v, -60.0), model, frame, render, holes)
    np.testing.assert_allclose(off, pp, atol=1e-6)
    assert float(jnp.max(aux["blend"])) < 1e-20
    # Pinned to 1: the network's own image, which is not push-pull's.
    on, aux = ip.apply_inpaint(_with_confidence_bias(v, 60.0), model, frame, render, holes)
    assert float(jnp.min(aux["blend"])) == pytest.approx(1.0)
    assert float(jnp.mean(jnp.abs(on - pp)[holes])) > 1e-2
    # In between: a convex blend, inside [0, 1] and between the two images.
    mid, aux = ip.apply_inpaint(v, model, frame, render, holes)
    a = aux["blend"][..., None]
    np.testing.assert_allclose(mid, pp + a * (on - pp), atol=1e-5)
    assert float(jnp.min(mid)) >= 0.0 and float(jnp.max(mid)) <= 1.0


def test_a_refine_network_sees_push_pulls_fill_in_its_holes(inputs):
    frame, render, holes = inputs
    plain = ip.variant_config("tiny")
    refine = ip.variant_config("tiny", refine=True)
    _, r_plain = ip.preprocess(plain, frame, render, holes)
    _, r_refine = ip.preprocess(refine, frame, render, holes)
    covered = ~holes[:, :, :, None]
    # Covered pixels the same; the holes the ImageNet mean (0) for one, push-pull's for the other.
    np.testing.assert_array_equal(np.asarray(r_plain[:, :32, :48][..., :3] * covered),
                                  np.asarray(r_refine[:, :32, :48][..., :3] * covered))
    assert float(jnp.max(jnp.abs(r_plain[:, :32, :48][..., :3][holes]))) == 0.0
    assert float(jnp.mean(jnp.abs(r_refine[:, :32, :48][..., :3][holes]))) > 0.1


def test_refine_gradients_are_right():
    # The network computes in float32 (its dtype is float32 or bfloat16), so the check is a
    # float32 one: central differences of step 1e-2 at a 2% tolerance.
    model = ip.variant_config("tiny", refine=True)
    v = ip.init_inpaint_params(model, seed=2)
    rng = np.random.default_rng(3)
    frame = jnp.asarray(rng.uniform(size=(1, 16, 16, 3)), jnp.float32)
    render = jnp.asarray(rng.uniform(0.2, 0.8, size=(1, 16, 16, 3)), jnp.float32)
    holes = jnp.asarray(rng.uniform(size=(1, 16, 16)) < 0.3)

    def f(head_bias, render):
        vv = {**v, "params": {**v["params"], "head": {**v["params"]["head"], "bias": head_bias}}}
        out, _ = ip.apply_inpaint(vv, model, frame, render, holes)
        return jnp.mean(out ** 2)

    check_grads(f, (v["params"]["head"]["bias"], render), order=1, modes=["rev"], eps=1e-2,
                atol=2e-2, rtol=2e-2)


def test_the_scale_rule():
    assert inpaint_scale_for((320, 180), 1280, 720) == 4
    assert inpaint_scale_for((320, 180), 640, 480) == 2
    assert inpaint_scale_for((320, 180), 320, 180) == 1
    assert inpaint_scale_for((320, 180), 160, 90) == 1
    assert inpaint_scale_for(None, 1280, 720) == 1
    with pytest.raises(ValueError, match="inpaint_scale"):
        pipeline.PipelineConfig(height=8, width=8, inpaint_scale=0)


@pytest.mark.parametrize("refine", [False, True])
def test_a_scaled_network_fills_only_holes_and_keeps_the_frame_encoding(inputs, refine):
    _, render, holes = inputs
    rgb = render[0]
    model = ip.variant_config("tiny", refine=refine)
    p = {"inpaint": ip.init_inpaint_params(model)}
    full = pipeline.PipelineConfig(height=32, width=48, hole_fill="net", inpaint_model=model)
    half = dataclasses.replace(full, inpaint_scale=2)
    a = pipeline.net_fill(p, half, rgb, render, holes)
    b = pipeline.net_fill(p, half, rgb, render, holes,
                          frame_features=pipeline.frame_features(p, half, rgb))
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(a)[~np.asarray(holes)],
                                  np.asarray(render)[~np.asarray(holes)])
    # The network ran on a 16x24 input: the scaled inputs are the 2x2 block means.
    rgb_in, img_in, holes_in, _ = pipeline.net_inputs(half, rgb, render, holes)
    assert img_in.shape == (2, 16, 24, 3) and holes_in.shape == (2, 16, 24)
    np.testing.assert_allclose(rgb_in[0], np.asarray(rgb).reshape(16, 2, 24, 2, 3).mean((1, 3)),
                               atol=1e-6)
    assert pipeline.net_fill(p, full, rgb, render, holes).shape == a.shape
