"""The learned inpainter (jaxcomp.models.inpaint), its torchvision init and its checkpoints."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp.checkpoint import save_checkpoint
from jaxcomp.errors import CheckpointError
from jaxcomp.models import inpaint as ip
from jaxcomp.models.inpaint import load_inpaint_model
from tests.helpers.torch_helpers import import_torch

TINY = ip.variant_config("tiny")
# XLA's optimisation level 0 halves the compile time of these small graphs, each run a few
# times (mostly LLVM's per-fusion passes); it moves no number by more than float32 rounding.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
# One compile per shape and config instead of op-by-op dispatch (much faster on a small CPU).
apply = jax.jit(ip.apply_inpaint, static_argnames=("config", "train"),
                compiler_options=FAST_COMPILE)


def _inputs(b=2, h=20, w=28, seed=0, bf=1):
    r = np.random.default_rng(seed)
    frame = r.uniform(size=(bf, h, w, 3)).astype(np.float32)
    render = r.uniform(size=(b, h, w, 3)).astype(np.float32)
    holes = np.zeros((b, h, w), bool)
    holes[:, 4:11, 6:15] = True
    holes |= r.uniform(size=(b, h, w)) < 0.05
    depth = r.uniform(1.0, 9.0, size=(b, h, w)).astype(np.float32)
    return frame, render, holes, np.where(holes, 0.0, depth).astype(np.float32)


def _perturbed(variables, seed=1):
    """Variables with non-trivial BatchNorm statistics and mask-channel weights (at init they
    are 0/1 and zero, which would hide a wrong statistic or an ignored channel)."""
    r = np.random.default_rng(seed)
    stats = jax.tree_util.tree_map_with_path(
        lambda p, x: jnp.asarray(r.uniform(0.5, 1.5, x.shape) if p[-1].key == "var"
                                 else r.normal(0, 0.1, x.shape), jnp.float32),
        variables["batch_stats"])  # fmt: skip
    params = dict(variables["params"])
    params["mask_stem"] = jnp.asarray(r.normal(0, 0.3, params["mask_stem"].shape), jnp.float32)
    return {"params": params, "batch_stats": stats}


def test_configs_shapes_and_parameter_counts():
    f, r, m, _ = (jax.ShapeDtypeStruct(x.shape, x.dtype) for x in _inputs(2, 180, 320))
    counts = {"resnet18": 22_133_859, "small": 362_075, "tiny": 7_015}
    for name, count in counts.items():
        c = ip.variant_config(name)
        v = ip.variable_shapes(c)
        assert ip.count_params(v) == count, name
        out = jax.eval_shape(lambda v, f, r, m, c=c: ip.apply_inpaint(v, c, f, r, m)[0],
                             v, f, r, m)  # fmt: skip
        assert out.shape == (2, 180, 320, 3) and out.dtype == jnp.float32, name
    c = ip.variant_config("resnet18")
    assert c.multiple == 32 and ip.variant_config("small").multiple == 16
    v = ip.variable_shapes(c)
    # torchvision's resnet18 without fc (11,176,512 parameters) plus its BN running statistics.
    enc = ip.count_params(v["params"]["encoder"]) + ip.count_params(v["batch_stats"]["encoder"])
    assert enc == 11_176_512 + 9_600
    assert v["params"]["mask_stem"].shape == (7, 7, 1, 64)
    assert ip.variable_shapes(c.replace(depth_input=True))["params"]["mask_stem"].shape == \
        (7, 7, 2, 64)
    assert ip.InpaintConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="decoder needs 5 stages"):
        c.replace(decoder=(8, 8))
    with pytest.raises(ValueError, match="unknown inpaint config 'big'"):
        ip.variant_config("big")


def test_tiny_forward_pads_crops_broadcasts_and_ignores_the_hole_colour():
    v = _perturbed(ip.init_inpaint_params(TINY, 0))
    frame, render, holes, _ = _inputs()
    out, aux = apply(v, TINY, frame, render, holes)
    assert out.shape == (2, 20, 28, 3) and float(out.min()) >= 0 and float(out.max()) <= 1
    assert aux["frame_features"][0].shape == (2, 12, 16, 4)  # padded to 24x32, at 1/2 size
    # One frame broadcast over the renders is the same frame given per render.
    rep, _ = apply(v, TINY, np.repeat(frame, 2, 0), render, holes)
    np.testing.assert_allclose(rep, out, atol=1e-6)
    # Whatever the renderer painted in the holes, the network sees the same input.
    green = np.where(holes[..., None], np.array([0.0, 1.0, 0.0], np.float32), render)
    np.testing.assert_allclose(apply(v, TINY, frame, green, holes)[0], out,
                               atol=1e-6)  # fmt: skip
    # The mask is an input: other holes over the same colours give another output.
    other = apply(v, TINY, frame, green, np.roll(holes, 3, axis=2))[0]
    assert float(jnp.abs(other - out).max()) > 1e-3
    one = jax.jit(ip.predict_inpaint, static_argnums=1, compiler_options=FAST_COMPILE)(
        v, TINY, frame[0], render[0], holes[0])
    np.testing.assert_allclose(one, out[0], atol=1e-6)


def test_train_flag_updates_batch_stats_and_bf16_runs():
    v = ip.init_inpaint_params(TINY, 0)
    frame, render, holes, depth = _inputs()
    _, aux = apply(v, TINY, frame, render, holes)
    jax.tree.map(np.testing.assert_array_equal, aux["batch_stats"], v["batch_stats"])
    _, aux = apply(v, TINY, frame, render, holes, train=True)
    diff = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), aux["batch_stats"],
                        v["batch_stats"])  # fmt: skip
    assert all(d > 0 for d in jax.tree.leaves(diff))
    f32 = apply(v, TINY, frame, render, holes)[0]
    bf16 = apply(v, TINY.replace(dtype="bfloat16"), frame, render, holes)[0]
    assert bf16.dtype == jnp.float32 and float(jnp.abs(bf16 - f32).max()) < 0.05
    cd = TINY.replace(depth_input=True)
    with pytest.raises(ValueError, match="takes the render's depth"):
        apply(ip.init_inpaint_params(cd), cd, frame, render, holes)
    vd = _perturbed(ip.init_inpaint_params(cd, 0))
    near = apply(vd, cd, frame, render, holes, depth)[0]
    far = apply(vd, cd, frame, render, holes, 3 * depth)[0]
    assert float(jnp.abs(near - far).max()) > 1e-3  # the depth channel is read


def _torchvision_resnet18(seed=0):
    """torchvision's resnet18 with random weights and random BatchNorm statistics, in eval."""
    torch = import_torch()
    torchvision = pytest.importorskip("torchvision")
    torch.manual_seed(seed)
    m = torchvision.models.resnet18(weights=None)
    g = torch.Generator().manual_seed(seed + 1)
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            n = mod.num_features
            mod.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
            mod.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            mod.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            mod.bias.data.copy_(torch.randn(n, generator=g) * 0.1)
    return m.eval(), torch


@pytest.fixture(scope="module")
def resnet18():
    """One random torchvision ResNet-18 (eval, read only) for the module's tests."""
    return _torchvision_resnet18()


def test_encoder_matches_torchvision_resnet18(resnet18):
    from jaxcomp.models.convert_resnet import state_to_encoder

    m, torch = resnet18
    x = torch.randn(2, 3, 64, 96, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        y = m.relu(m.bn1(m.conv1(x)))
        want = [y]
        y = m.maxpool(y)
        for layer in (m.layer1, m.layer2, m.layer3, m.layer4):
            y = layer(y)
            want.append(y)
    c = ip.variant_config("resnet18")
    p, s = state_to_encoder({k: v.numpy() for k, v in m.state_dict().items()}, c)
    variables = {"params": {"encoder": p}, "batch_stats": {"encoder": s}}
    got = jax.jit(ip.encode, static_argnums=1, compiler_options=FAST_COMPILE)(
        variables, c, jnp.asarray(x.numpy().transpose(0, 2, 3, 1)))
    assert len(got) == 5
    for a, b in zip(got, want, strict=True):
        b = b.numpy().transpose(0, 2, 3, 1)
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(a), b, atol=1e-4, rtol=0)


def test_convert_resnet18_cli_writes_an_inpaint_checkpoint(resnet18, tmp_path, capsys):
    from jaxcomp.cli import main

    m, torch = resnet18
    pth = tmp_path / "r18.pth"
    torch.save(m.state_dict(), pth)
    out = tmp_path / "ck"
    assert main(["convert", "resnet18", str(pth), "--out", str(out), "--seed", "2"]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {out}: inpaint resnet18, encoder from ")
    v, config = load_inpaint_model(out)
    assert config == ip.variant_config("resnet18")
    sd = m.state_dict()
    np.testing.assert_array_equal(v["params"]["encoder"]["conv1"]["kernel"],
                                  sd["conv1.weight"].numpy().transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(v["batch_stats"]["encoder"]["layer2_0"]["downsample_bn"]["var"],
                                  sd["layer2.0.downsample.1.running_var"].numpy())
    assert not np.any(np.asarray(v["params"]["mask_stem"]))  # the mask starts unseen
    # Refused with one line each: a config whose encoder is not ResNet-18's, a file of other
    # tensors, a deeper ResNet.
    cases = [(["--config", "small"], "not ResNet-18's (stem_width 16"),
             (["--config", "big"], "unknown inpaint config 'big'")]
    torch.save({"weight": torch.zeros(3)}, tmp_path / "other.pth")
    deeper = dict(sd, **{"layer1.2.conv1.weight": sd["layer1.0.conv1.weight"]})
    torch.save({"state_dict": {f"module.{k}": t for k, t in deeper.items()}},
               tmp_path / "r34ish.pth")  # fmt: skip
    cases += [(["other.pth"], "not a torchvision ResNet state dict (no layer1.0.conv1.weight"),
              (["r34ish.pth"], "a ResNet-18 encoder lacks (e.g. layer1.2.conv1.weight)")]
    for extra, match in cases:
        src = str(tmp_path / extra[0]) if extra[0].endswith(".pth") else str(pth)
        args = ["convert", "resnet18", src, "--out", str(tmp_path / "bad")]
        assert main(args + [x for x in extra if not x.endswith(".pth")]) == 1
        err = capsys.readouterr().err.strip()
        assert match in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "bad").exists()


def test_load_inpaint_model_refuses_another_kind_and_a_mismatch(tmp_path):
    from jaxcomp.models.depth import DepthConfig, init_depth_params

    v = ip.init_inpaint_params(TINY, 0)
    save_checkpoint(tmp_path / "ok", v, {"kind": "inpaint", "model": TINY.to_dict()})
    got, config = load_inpaint_model(tmp_path / "ok")
    assert config == TINY
    jax.tree.map(np.testing.assert_array_equal, got, v)
    depth = DepthConfig(embed_dim=32, depth=1, num_heads=2, mlp_dim=64, pos_grid=2,
                        intermediate_layers=(0, 0, 0, 0), features=8, out_channels=(4, 8, 8, 8),
                        head_hidden=4, input_size=28)  # fmt: skip
    save_checkpoint(tmp_path / "depth", init_depth_params(depth, 0),
                    {"kind": "depth", "model": depth.to_dict()})  # fmt: skip
    wider = TINY.replace(stem_width=8)
    save_checkpoint(tmp_path / "wrong", v, {"kind": "inpaint", "model": wider.to_dict()})
    for name, match in [("depth", "a 'depth' checkpoint, not an inpaint model"),
                        ("wrong", "do not match its model config")]:
        with pytest.raises(CheckpointError, match=match) as e:
            load_inpaint_model(tmp_path / name)
        assert "\n" not in str(e.value)
