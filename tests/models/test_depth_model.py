"""Depth Anything V2 in flax: parity with transformers, converters, preprocessing, CLI.

The reference is transformers' DepthAnythingForDepthEstimation built offline with random
weights (perturbed so the depth map varies). Official-format files are written through our
inverse key mapping and held against the official tensor list in tests/fixtures.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp.errors import CheckpointError
from jaxcomp.models import convert_depth as cd
from jaxcomp.models.depth import (
    DepthConfig,
    depth_forward,
    load_depth_model,
    network_input_size,
    predict_depth,
    preprocess,
    variant_config,
)
from jaxcomp.models.dpt import resize_bilinear_align_corners
from jaxcomp.models.vit import interpolate_pos_embed
from tests.helpers.jax_cache import persistent_compilation_cache
from tests.helpers.torch_helpers import import_torch

# The official tensor list of DAv2 ViT-S (names and shapes; Apache-2.0): tests/fixtures/README.md.
FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "dav2_vits_official_tensors.json"

# The checks against torch (and bf16 against float32) run each graph once or twice on small
# inputs: XLA's optimisation level 0 halves their compile time (mostly LLVM's per-fusion
# passes) and moves no number by more than float32 rounding, far below their tolerances. The
# checks against a command's output keep the command's own settings (compile_once).
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
forward = jax.jit(depth_forward, static_argnums=1, compiler_options=FAST_COMPILE)
TINY_KW = dict(num_heads=2, intermediate_layers=(0, 1, 2, 3))  # not visible in .pth shapes
TINY_SIZES = [(42, 70), (56, 56)]  # non-square (interpolated pos-embed) and the trained grid


def _perturb(torch, model, conv3_scale=1.0, seed=0):
    """Re-draws weights at unit gain so the random model's depth map varies across pixels."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias") or p.ndim < 2:
                p.copy_(torch.randn(p.shape, generator=g) * 0.1 + (1.0 if "lambda" in name else 0))
            else:
                fan_in = int(np.prod(p.shape[1:]))
                p.copy_(torch.randn(p.shape, generator=g) / np.sqrt(fan_in))
        model.head.conv3.weight.mul_(conv3_scale)
    return model.eval()


def _hf_model(torch, size: str, head: str = "metric"):
    # transformers multiplies the relative head by max_depth too; the official one does not.
    max_depth = 20 if head == "metric" else 1
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    if size == "vits":
        bb = Dinov2Config(
            hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
            image_size=518, patch_size=14, out_indices=[3, 6, 9, 12], apply_layernorm=True,
            reshape_hidden_states=False,
        )  # fmt: skip
        cfg = DepthAnythingConfig(
            backbone_config=bb, depth_estimation_type=head, max_depth=max_depth
        )
    else:
        bb = Dinov2Config(
            hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=128,
            image_size=56, patch_size=14, out_indices=[1, 2, 3, 4], apply_layernorm=True,
            reshape_hidden_states=False,
        )  # fmt: skip
        cfg = DepthAnythingConfig(
            backbone_config=bb, depth_estimation_type=head, max_depth=max_depth,
            reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
            head_hidden_size=8,
        )  # fmt: skip
    return _perturb(torch, DepthAnythingForDepthEstimation(cfg))


def _torch_depth(torch, model, x_nhwc: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(x_nhwc.transpose(0, 3, 1, 2)))
        return model(pixel_values=x).predicted_depth.numpy()


def _inputs(h, w, seed=0):
    return np.random.RandomState(seed).randn(1, h, w, 3).astype(np.float32)


def _assert_parity(params, config, model, torch, sizes):
    for h, w in sizes:
        x = _inputs(h, w)
        ref = _torch_depth(torch, model, x)
        spread = float(ref.max() - ref.min())
        assert spread > 1.0 and ref.std() > 0.2, f"flat reference depth map ({spread=})"
        out = np.asarray(forward(params, config, jnp.asarray(x)))
        assert out.shape == ref.shape
        err = float(np.abs(out - ref).max())
        assert err <= 1e-4 * spread, f"{h}x{w}: max error {err} vs spread {spread}"


def _official_state(torch, model):
    """The HF model's tensors under official names, via our inverse mapping."""
    sd = {k: v.numpy() for k, v in model.state_dict().items()}
    return cd.hf_to_official(sd)


def _save_pth(torch, state, path, wrapped=False):
    sd = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state.items()}
    if wrapped:
        sd = {"model": {f"module.{k}": v for k, v in sd.items()}, "epoch": 3}
    torch.save(sd, path)


# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module", autouse=True)
def compile_once(tmp_path_factory):
    """The command-line checks compare the command's depth with ``predict_depth`` jitted here,
    the same graph: a persistent compilation cache, for this module only, lets the second
    compile load the first's (exactly the same executable, so the comparison stays exact)."""
    with persistent_compilation_cache(tmp_path_factory.mktemp("xla"), 0.5):
        yield


@pytest.fixture(scope="module")
def torch():
    return import_torch()


@pytest.fixture(scope="module")
def tiny(torch):
    return _hf_model(torch, "tiny")


@pytest.mark.slow
def test_vits_official_names_and_parity(torch, tmp_path):
    """ViT-S: official-format file matches the official tensor list; both formats match torch."""
    model = _hf_model(torch, "vits")
    official = _official_state(torch, model)
    pth = tmp_path / "depth_anything_v2_metric_hypersim_vits.pth"
    _save_pth(torch, official, pth)
    want = json.loads(FIXTURE.read_text())["tensors"]
    obj = torch.load(pth, weights_only=True)
    got = {k: list(v.shape) for k, v in obj.items()}
    assert sorted(set(want) - set(got)) == [], "missing official tensors"
    assert sorted(set(got) - set(want)) == [], "extra tensors"
    assert {k: got[k] for k in want} == want

    hf_dir = tmp_path / "hf"
    model.save_pretrained(hf_dir)
    config = cd.convert_depth_weights(hf_dir / "model.safetensors", tmp_path / "ck_hf")
    assert config == variant_config("vits", interpolate_offset=0.0, max_depth=20.0)
    params, config2 = load_depth_model(tmp_path / "ck_hf")
    assert config2 == config
    # Official .pth -> flax must give the same tree as safetensors -> flax.
    cd.convert_depth_weights(pth, tmp_path / "ck_pth", interpolate_offset=0.0)
    params_pth, config_pth = load_depth_model(tmp_path / "ck_pth")
    assert config_pth == config
    jax.tree.map(np.testing.assert_array_equal, params_pth, params)
    _assert_parity(params, config, model, torch, [(98, 126)])


@pytest.mark.slow
def test_tiny_parity_all_formats(torch, tiny, tmp_path):
    """Official .pth, {'model': module.*} .pth, old- and new-name safetensors, two sizes."""
    from safetensors.numpy import save_file

    official = _official_state(torch, tiny)
    kw = dict(TINY_KW, interpolate_offset=0.0)
    srcs = {}
    srcs["official"] = tmp_path / "depth_anything_v2_metric_tiny.pth"
    _save_pth(torch, official, srcs["official"])
    srcs["decomp"] = tmp_path / "depth_anything_v2_metric_terra_tiny.pth"
    _save_pth(torch, official, srcs["decomp"], wrapped=True)
    tiny.save_pretrained(tmp_path / "hf_old")
    srcs["hf_old"] = tmp_path / "hf_old" / "model.safetensors"
    new = {k: v.numpy() for k, v in tiny.state_dict().items()}
    assert any(".q_proj." in k for k in new)
    srcs["hf_new"] = tmp_path / "hf_new.safetensors"  # no config.json beside: pass the shape info
    save_file(new, str(srcs["hf_new"]))
    old_names = set(cd.official_to_hf(official))
    assert any("attention.attention.query" in k for k in old_names)

    ref_params = None
    for name, src in srcs.items():
        extra = {} if name == "hf_old" else kw
        cd.convert_depth_weights(src, tmp_path / f"ck_{name}", **extra)
        params, config = load_depth_model(tmp_path / f"ck_{name}")
        assert config.head == "metric" and config.max_depth == 20.0
        if ref_params is None:
            ref_params = params
            _assert_parity(params, config, tiny, torch, TINY_SIZES)
        else:
            jax.tree.map(np.testing.assert_array_equal, params, ref_params)
    meta = json.loads((tmp_path / "ck_decomp" / "config.json").read_text())
    assert "wrapped" in meta["source"]["format"]
    # Our inverse mapping round-trips the flax tree exactly.
    back = cd.params_to_official(ref_params, config)
    assert set(back) == set(official)
    for k in official:
        np.testing.assert_array_equal(back[k], official[k])


def test_relative_head(torch, tmp_path):
    """A relative HF model converts with --relative to ReLU inverse depth, matching torch."""
    model = _hf_model(torch, "tiny", head="relative")
    model.save_pretrained(tmp_path / "hf")
    cd.convert_depth_weights(tmp_path / "hf", tmp_path / "ck", relative=True)
    params, config = load_depth_model(tmp_path / "ck")
    assert config.head == "relative"
    x = _inputs(42, 70)
    ref = _torch_depth(torch, model, x)
    out = np.asarray(forward(params, config, jnp.asarray(x)))
    assert ref.max() - ref.min() > 0.1
    np.testing.assert_allclose(out, ref, atol=1e-4 * float(ref.max() - ref.min()))


def test_official_relative_file_is_not_metric(torch, tiny, tmp_path):
    """The relative official .pth converts to a metric-head init that inference refuses."""
    import cv2

    from jaxcomp.cli import main

    pth = tmp_path / "depth_anything_v2_vits.pth"
    _save_pth(torch, _official_state(torch, tiny), pth)
    cd.convert_depth_weights(pth, tmp_path / "ck", **TINY_KW)
    cfg = json.loads((tmp_path / "ck" / "config.json").read_text())
    assert cfg["source"]["trained_head"] == "relative"
    assert cfg["model"]["interpolate_offset"] == 0.1  # DINOv2's own resize for .pth sources
    with pytest.raises(CheckpointError, match="relative-depth weights"):
        load_depth_model(tmp_path / "ck")  # what `depth`, `eval depth` and `eval offline` use
    img = tmp_path / "im.png"
    cv2.imwrite(str(img), np.zeros((28, 42, 3), np.uint8))
    assert main(["depth", "--ckpt", str(tmp_path / "ck"), str(img),
                 "--out", str(tmp_path / "out")]) == 1


def test_converter_rejects_bad_files(torch, tiny, tmp_path):
    official = _official_state(torch, tiny)
    del official["depth_head.scratch.output_conv1.bias"]
    pth = tmp_path / "broken_metric.pth"
    _save_pth(torch, official, pth)
    with pytest.raises(CheckpointError, match="missing"):
        cd.convert_depth_weights(pth, tmp_path / "ck", **TINY_KW)
    with pytest.raises(CheckpointError, match="not found"):
        cd.convert_depth_weights(tmp_path / "nope.pth", tmp_path / "ck")
    assert not (tmp_path / "ck").exists()


@pytest.mark.parametrize("variant", ["vits", "vitb", "vitl"])
def test_options_left_unset_fall_back_to_the_official_variant(variant):
    """Heads and tapped blocks are not in the tensor shapes: without --num-heads and
    --intermediate-layers (None) they come from width / 64 and the official variant table."""
    want = variant_config(variant)

    def z(*shape):
        return np.zeros(shape, np.float32)

    d = want.embed_dim
    state = {"pretrained.cls_token": z(1, 1, d), "pretrained.pos_embed": z(1, 1 + 37 * 37, d),
             "pretrained.blocks.0.mlp.fc1.weight": z(want.mlp_dim, d),
             "pretrained.patch_embed.proj.weight": z(d, 3, 14, 14),
             "depth_head.scratch.layer1_rn.weight": z(want.features, 1, 3, 3),
             "depth_head.scratch.output_conv2.0.weight": z(32, 1, 3, 3),
             **{f"pretrained.blocks.{i}.ls1.gamma": z(d) for i in range(want.depth)},
             **{f"depth_head.projects.{i}.weight": z(c, 1, 1, 1)
                for i, c in enumerate(want.out_channels)}}  # fmt: skip
    got = cd.infer_depth_config(state, None, num_heads=None, intermediate_layers=None)
    assert (got.num_heads, got.intermediate_layers) == (want.num_heads, want.intermediate_layers)
    with pytest.raises(CheckpointError, match=f"num_heads 5 does not divide the width {d}"):
        cd.infer_depth_config(state, None, num_heads=5)


def test_pos_embed_interpolation_matches_dinov2(torch):
    """Offset 0.1 = DINOv2's scale_factor resize; offset 0 = transformers' size resize."""
    import torch.nn.functional as F

    g, d = 5, 3
    pe = np.random.RandomState(1).randn(1, 1 + g * g, d).astype(np.float32)
    grid = torch.from_numpy(pe[:, 1:].reshape(1, g, g, d)).permute(0, 3, 1, 2)
    for gh, gw in [(3, 7), (8, 6)]:
        ref01 = F.interpolate(grid, scale_factor=((gh + 0.1) / g, (gw + 0.1) / g), mode="bicubic")
        ref0 = F.interpolate(grid, size=(gh, gw), mode="bicubic", align_corners=False)
        for off, ref in ((0.1, ref01), (0.0, ref0)):
            ref = ref.permute(0, 2, 3, 1).reshape(1, gh * gw, d).numpy()
            out = np.asarray(interpolate_pos_embed(jnp.asarray(pe), gh, gw, off))
            np.testing.assert_allclose(out[:, 1:], ref, atol=1e-5)
            np.testing.assert_array_equal(out[:, :1], pe[:, :1])
    np.testing.assert_array_equal(np.asarray(interpolate_pos_embed(jnp.asarray(pe), g, g, 0.1)), pe)


def test_preprocessing_matches_official(torch):
    """Resize rule, cv2 INTER_CUBIC resize + normalisation, align_corners output resize."""
    import cv2
    import torch.nn.functional as F

    assert network_input_size(468, 832) == (518, 924)
    assert network_input_size(720, 1280) == (518, 924)
    assert network_input_size(518, 518) == (518, 518)
    assert network_input_size(300, 200) == (784, 518)
    config = DepthConfig(input_size=42)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    for h, w in [(30, 50), (60, 100)]:  # upsampling and downsampling
        img = np.random.RandomState(h).randint(0, 256, (h, w, 3)).astype(np.uint8)
        nh, nw = network_input_size(h, w, 42)
        ref = cv2.resize(img / 255.0, (nw, nh), interpolation=cv2.INTER_CUBIC)
        ref = (ref - mean) / std
        out = np.asarray(preprocess(jnp.asarray(img[None] / 255.0, jnp.float32), config))[0]
        np.testing.assert_allclose(out, ref, atol=2e-5)
    d = np.random.RandomState(2).rand(1, 1, 28, 42).astype(np.float32)
    ref = F.interpolate(torch.from_numpy(d), (50, 61), mode="bilinear", align_corners=True)
    out = resize_bilinear_align_corners(jnp.asarray(d[0, 0][None, ..., None]), (50, 61))
    np.testing.assert_allclose(np.asarray(out)[0, ..., 0], ref.numpy()[0, 0], atol=1e-5)


@pytest.mark.slow
def test_predict_depth_end_to_end(torch, tiny, tmp_path):
    """predict_depth equals the official infer_image pipeline around the torch network."""
    import cv2
    import torch.nn.functional as F

    tiny.save_pretrained(tmp_path / "hf")
    cd.convert_depth_weights(tmp_path / "hf", tmp_path / "ck", input_size=56)
    params, config = load_depth_model(tmp_path / "ck")
    img = np.random.RandomState(3).randint(0, 256, (40, 66, 3)).astype(np.uint8)
    nh, nw = network_input_size(40, 66, 56)  # (56, 84): a non-square grid
    x = cv2.resize(img / 255.0, (nw, nh), interpolation=cv2.INTER_CUBIC)
    x = ((x - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225]).astype(np.float32)
    with torch.no_grad():
        net = tiny(pixel_values=torch.from_numpy(x.transpose(2, 0, 1)[None])).predicted_depth
        ref = F.interpolate(net[:, None], (40, 66), mode="bilinear", align_corners=True)[0, 0]
    ref = ref.numpy()
    pred = jax.jit(predict_depth, static_argnums=1, compiler_options=FAST_COMPILE)
    out = np.asarray(pred(params, config, jnp.asarray(img / 255.0, jnp.float32)))
    assert out.shape == (40, 66)
    spread = float(ref.max() - ref.min())
    assert spread > 1.0
    assert np.abs(out - ref).max() <= 1e-3 * spread  # float32 vs cv2's float64 resize
    batched = np.asarray(pred(params, config, jnp.asarray(img[None] / 255.0, jnp.float32)))
    np.testing.assert_allclose(batched[0], out, atol=1e-5)


def test_cli_convert_and_depth(torch, tiny, tmp_path, capsys):
    import cv2

    from jaxcomp.cli import main

    tiny.save_pretrained(tmp_path / "hf")
    assert main(["convert", "depth", str(tmp_path / "hf"), "--out", str(tmp_path / "ck"),
                 "--input-size", "42"]) == 0  # fmt: skip
    img = np.random.RandomState(4).randint(0, 256, (30, 45, 3)).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "frame.png"), img[..., ::-1])
    args = ["depth", "--ckpt", str(tmp_path / "ck"), str(tmp_path / "frame.png"),
            "--out", str(tmp_path / "out"), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    depth = np.load(tmp_path / "out" / "frame.npy")
    assert depth.dtype == np.float32 and depth.shape == (30, 45)
    params, config = load_depth_model(tmp_path / "ck")
    pred = jax.jit(predict_depth, static_argnums=1)
    want = np.asarray(pred(params, config, jnp.asarray(img / 255.0, jnp.float32)))
    np.testing.assert_allclose(depth, want, atol=1e-5)
    mm = cv2.imread(str(tmp_path / "out" / "frame.png"), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16 and np.abs(mm / 1000.0 - depth).max() <= 5e-4
    preview = cv2.imread(str(tmp_path / "out" / "frame_preview.png"))
    assert preview.shape == (30, 45, 3)
    # Errors are one-line CLI failures naming the path.
    assert main(["depth", "--ckpt", str(tmp_path / "nope"), str(tmp_path / "frame.png"),
                 "--out", str(tmp_path / "o2")]) == 1  # fmt: skip
    assert "nope" in capsys.readouterr().err


def test_depth_metrics():
    from jaxcomp.evaluation.depth import depth_metrics

    gt = np.array([[1.0, 2.0], [0.0, 30.0]])
    m = depth_metrics(gt, gt, (0.2, 20.0))
    assert m == {"absrel": 0.0, "delta1": 1.0, "valid_px": 2}
    m = depth_metrics(np.array([[1.5, 2.0], [5.0, 5.0]]), gt, (0.2, 20.0))
    assert np.isclose(m["absrel"], 0.25) and m["delta1"] == 0.5


def test_cli_eval_depth(tmp_path):
    """Table I end to end on two tiny synthetic sequences (two stages)."""
    from jaxcomp.checkpoint import save_checkpoint
    from jaxcomp.cli import main
    from jaxcomp.data.sequence import load_sequence
    from jaxcomp.data.synth import SynthConfig, generate_sequence
    from jaxcomp.evaluation.depth import depth_metrics
    from jaxcomp.models.depth import init_depth_params

    for stage, seed in (("early", 1), ("late", 2)):
        generate_sequence(SynthConfig(stage=stage, width=42, height=28, n_frames=7, seed=seed),
                          tmp_path / "seqs" / stage, progress=False)  # fmt: skip
    config = DepthConfig(embed_dim=32, depth=1, num_heads=2, mlp_dim=64, pos_grid=2,
                         intermediate_layers=(0, 0, 0, 0), features=8, out_channels=(4, 8, 8, 8),
                         head_hidden=4, input_size=28)  # fmt: skip
    params = init_depth_params(config, 0)
    save_checkpoint(tmp_path / "ck", params, {"kind": "depth", "model": config.to_dict()})
    out = tmp_path / "results.json"
    assert main(["eval", "depth", "--data", str(tmp_path / "seqs"), "--ckpt",
                 str(tmp_path / "ck"), "--out", str(out), "--no-progress"]) == 0  # fmt: skip
    rows = json.loads(out.read_text())["results"]
    assert [(r["sequence"], r["stage"]) for r in rows] == [
        ("synth-early-s1", "early"), ("synth-late-s2", "late"),
        ("*", "early"), ("*", "late"), ("*", "all")]  # fmt: skip
    for r in rows:
        assert set(r) == {"sequence", "stage", "absrel", "delta1", "psnr_t5", "fps", "n"}
        assert r["psnr_t5"] > 5 and r["fps"] > 0
    assert rows[0]["n"] == 2 and rows[-1]["n"] == 4  # frames 0 and 1 have a t+5 frame
    seq = load_sequence(tmp_path / "seqs" / "early")
    pred = jax.jit(predict_depth, static_argnums=1)
    want = [depth_metrics(np.asarray(pred(params, config, jnp.asarray(seq.rgb(t) / 255.0,
                                                                      jnp.float32))),
                          seq.depth(t), seq.meta.depth_range) for t in (0, 1)]  # fmt: skip
    assert np.isclose(rows[0]["absrel"], np.mean([m["absrel"] for m in want]), rtol=1e-5)
    assert np.isclose(rows[0]["delta1"], np.mean([m["delta1"] for m in want]), rtol=1e-5)
    assert np.isclose(rows[-1]["absrel"], (rows[0]["absrel"] + rows[1]["absrel"]) / 2)


def test_bf16_close_to_float32():
    from jaxcomp.models.depth import init_depth_params

    config = DepthConfig(embed_dim=32, depth=1, num_heads=2, mlp_dim=64, pos_grid=2,
                         intermediate_layers=(0, 0, 0, 0), features=8, out_channels=(4, 8, 8, 8),
                         head_hidden=4, input_size=28)  # fmt: skip
    params = init_depth_params(config, 0)
    rgb = jnp.asarray(np.random.RandomState(5).rand(30, 40, 3).astype(np.float32))
    pred = jax.jit(predict_depth, static_argnums=1, compiler_options=FAST_COMPILE)
    f32 = np.asarray(pred(params, config, rgb))
    bf16 = np.asarray(pred(params, config.replace(dtype="bfloat16"), rgb))
    assert bf16.dtype == np.float32 and f32.max() - f32.min() > 0.5
    assert np.abs(bf16 - f32).max() < 0.05 * (f32.max() - f32.min())
