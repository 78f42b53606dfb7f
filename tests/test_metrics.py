"""Metrics: PSNR/SSIM/MS-SSIM/LPIPS values, parity with pytorch_msssim and lpips, the LPIPS
converter CLI, the no-weights path, and gradients."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import warnings

import cv2
import jax
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxcomp import metrics as M
from jaxcomp.cli import main as cli_main
from jaxcomp.errors import CheckpointError
from jaxcomp.models import lpips as lp
from jaxcomp.models.convert_lpips import convert_lpips, default_lin_path, load_torch_state_dict
from tests.helpers.torch_helpers import import_torch

# One MS-SSIM size: > 160 px for 5 scales, odd sides so the padded avg-pool path runs
# (177 -> 89 -> 45 -> 23 -> 12, 191 -> 96 -> 48 -> 24 -> 12).
MS_SHAPE = (2, 177, 191, 3)
TOL = 1e-4  # the required parity
# SSIM/MS-SSIM are held 10x tighter: measured differences are <= 3e-7, and a 1-ulp change of the
# Gaussian window alone moves SSIM on flat natural images by ~1e-5, which 1e-4 would not see.
SSIM_TOL = 1e-5


def _nchw(torch, a: np.ndarray):
    return torch.from_numpy(np.ascontiguousarray(a.transpose(0, 3, 1, 2)))


def _natural_pair(shape: tuple[int, ...], seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A smooth procedural scene (sky gradient, crop rows, blobs, edges) and a JPEG'd, blurred,
    slightly shifted copy, float32 in [0, 1]."""
    b, h, w, _ = shape
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for _ in range(b):
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        img = np.zeros((h, w, 3), np.float32)
        img[..., 2] = 0.4 + 0.5 * yy / h  # sky-to-ground gradient
        img[..., 1] = 0.5 + 0.3 * np.sin(2 * np.pi * (xx + 0.4 * yy) / rng.uniform(18, 30))
        noise = rng.standard_normal((h, w, 3)).astype(np.float32)
        img += 0.25 * cv2.GaussianBlur(noise, (0, 0), 4.0)
        for _ in range(6):
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            colour = tuple(float(v) for v in rng.random(3))
            cv2.circle(img, c, int(rng.integers(5, 30)), colour, -1, lineType=cv2.LINE_AA)
        cv2.rectangle(img, (w // 5, h // 3), (w // 2, h // 2), (0.9, 0.8, 0.2), 2)
        img = np.clip(img, 0, 1)
        u8 = (img * 255).round().astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, 25])
        assert ok
        dist = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).astype(np.float32) / 255
        dist = cv2.GaussianBlur(dist, (0, 0), 0.8)
        dist = np.roll(dist, 1, axis=1)
        xs.append(u8.astype(np.float32) / 255)
        ys.append(dist)
    return np.stack(xs), np.stack(ys)


# ------------------------------------------------------------------------------------- PSNR


def test_psnr_known_values_mask_and_unbatched():
    x = np.full((2, 8, 10, 3), 0.5, np.float32)
    y = x.copy()
    y[0] += 0.1  # MSE 0.01 -> 20 dB
    y[1] += 0.01  # MSE 1e-4 -> 40 dB
    np.testing.assert_allclose(M.psnr(x, y), [20.0, 40.0], atol=1e-4)
    # Unbatched input gives a scalar; jit of the public function compiles.
    assert M.psnr(x[0], y[0]).shape == ()
    np.testing.assert_allclose(jax.jit(M.psnr)(x, y), [20.0, 40.0], atol=1e-4)
    assert np.isinf(M.psnr(x, x)).all()
    # Only the masked pixels count: an error outside the mask is ignored.
    z = x.copy()
    z[:, :4] += 0.1
    z[:, 4:] += 0.5
    mask = np.zeros((2, 8, 10), bool)
    mask[:, :4] = True
    np.testing.assert_allclose(M.psnr(x, z, mask=mask), [20.0, 20.0], atol=1e-4)
    np.testing.assert_allclose(M.psnr(x[0], z[0], mask=mask[0]), 20.0, atol=1e-4)
    with pytest.raises(ValueError, match="mask shape"):
        M.psnr(x, z, mask=mask[:, :, :5])
    with pytest.raises(ValueError, match="differ in shape"):
        M.psnr(x, z[:, :7])
    with pytest.raises(ValueError, match="expected float images in .0, 1., got dtype uint8"):
        M.psnr((x * 255).astype(np.uint8), (z * 255).astype(np.uint8))


# ---------------------------------------------------------------------------- SSIM, MS-SSIM


def test_gaussian_window_is_pytorch_msssims():
    import_torch()
    from pytorch_msssim.ssim import _fspecial_gauss_1d

    ref = _fspecial_gauss_1d(M.WIN_SIZE, M.WIN_SIGMA).numpy().reshape(-1)
    np.testing.assert_array_equal(M.GAUSS_WINDOW.view(np.int32), ref.view(np.int32))
    # And it is the sampled Gaussian it claims to be.
    i = np.arange(M.WIN_SIZE) - M.WIN_SIZE // 2
    g = np.exp(-(i**2) / (2 * M.WIN_SIGMA**2))
    np.testing.assert_allclose(M.GAUSS_WINDOW, g / g.sum(), rtol=1e-6)


def test_ssim_parity_random_small():
    torch = import_torch()
    from pytorch_msssim import ssim as ref_ssim

    rng = np.random.default_rng(1)
    x = rng.random((3, 24, 40, 3), dtype=np.float32)
    y = np.clip(x + 0.3 * rng.standard_normal(x.shape, dtype=np.float32), 0, 1)
    y[2] = rng.random(y[2].shape, dtype=np.float32)  # an independent pair
    ref = ref_ssim(_nchw(torch, x), _nchw(torch, y), data_range=1, size_average=False).numpy()
    got = np.asarray(jax.jit(M.ssim)(x, y))
    assert got.shape == (3,)
    np.testing.assert_allclose(got, ref, atol=SSIM_TOL, rtol=0)
    np.testing.assert_allclose(M.ssim(x[1], y[1]), ref[1], atol=SSIM_TOL, rtol=0)
    np.testing.assert_allclose(M.ssim(x, x), 1.0, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["random", "natural"])
def test_ssim_and_ms_ssim_parity(kind):
    torch = import_torch()
    from pytorch_msssim import ms_ssim as ref_ms_ssim
    from pytorch_msssim import ssim as ref_ssim

    if kind == "natural":
        x, y = _natural_pair(MS_SHAPE, seed=2)
    else:
        rng = np.random.default_rng(3)
        x = rng.random(MS_SHAPE, dtype=np.float32)
        y = np.clip(x + 0.25 * rng.standard_normal(MS_SHAPE, dtype=np.float32), 0, 1)
    tx, ty = _nchw(torch, x), _nchw(torch, y)
    ref_s = ref_ssim(tx, ty, data_range=1, size_average=False).numpy()
    ref_ms = ref_ms_ssim(tx, ty, data_range=1, size_average=False).numpy()
    got_s = np.asarray(M.ssim(x, y))
    got_ms = np.asarray(M.ms_ssim(x, y))
    # The pairs are far from trivial agreement (a wrong pooling or weight would show).
    assert (0.2 < ref_ms).all() and (ref_ms < 0.99).all(), ref_ms
    np.testing.assert_allclose(got_s, ref_s, atol=SSIM_TOL, rtol=0)
    np.testing.assert_allclose(got_ms, ref_ms, atol=SSIM_TOL, rtol=0)
    # The fewer-scales fallback equals pytorch_msssim with the renormalised leading weights.
    w = np.array(M.MS_SSIM_WEIGHTS[:3]) / sum(M.MS_SSIM_WEIGHTS[:3])
    ref3 = ref_ms_ssim(tx, ty, data_range=1, size_average=False, weights=list(w)).numpy()
    np.testing.assert_allclose(M.ms_ssim(x, y, scales=3), ref3, atol=SSIM_TOL, rtol=0)


def test_ms_ssim_independent_noise_matches_reference():
    """Unrelated images drive some cs below 0, where both clamp with relu."""
    torch = import_torch()
    from pytorch_msssim import ms_ssim as ref_ms_ssim

    rng = np.random.default_rng(4)
    x = rng.random(MS_SHAPE, dtype=np.float32)
    y = rng.random(MS_SHAPE, dtype=np.float32)
    ref = ref_ms_ssim(_nchw(torch, x), _nchw(torch, y), data_range=1, size_average=False)
    np.testing.assert_allclose(M.ms_ssim(x, y), ref.numpy(), atol=SSIM_TOL, rtol=0)
    np.testing.assert_allclose(M.ms_ssim(x, x), 1.0, atol=1e-4)


def test_ms_ssim_small_inputs_raise_clear_errors():
    assert M.ms_ssim_max_scales(160, 500) == 4
    assert M.ms_ssim_max_scales(161, 161) == 5
    assert M.ms_ssim_max_scales(120, 90) == 4
    assert M.ms_ssim_max_scales(21, 40) == 2
    assert M.ms_ssim_max_scales(10, 40) == 0
    x = np.zeros((1, 120, 160, 3), np.float32)
    with pytest.raises(ValueError, match=r">= 161 px, got 120x160.*scales=4"):
        M.ms_ssim(x, x)
    with pytest.raises(ValueError, match=r"3 scales needs both image sides >= 41 px, got 24x40"):
        M.ms_ssim(x[:, :24, :40], x[:, :24, :40], scales=3)
    with pytest.raises(ValueError, match="scales must be in 1..5"):
        M.ms_ssim(x, x, scales=6)
    with pytest.raises(ValueError, match=r"SSIM.*>= 11 px, got 10x12"):
        M.ssim(x[:, :10, :12], x[:, :10, :12])
    with pytest.raises(ValueError, match="expected .B, H, W, C. or .H, W, C."):
        M.ssim(x[0, :, :, 0], x[0, :, :, 0])


# ------------------------------------------------------------------------------------ LPIPS


@pytest.fixture(scope="module")
def lpips_ref(tmp_path_factory):
    """lpips' random-AlexNet model, its trunk saved as torchvision does, and our converted file.

    The conversion goes through the CLI with no --lin: the lin layers must then come from the
    installed lpips package, which is what ``LPIPS(pretrained=True)`` loaded too.
    """
    torch = import_torch()
    import lpips

    torch.manual_seed(0)
    with warnings.catch_warnings():  # lpips 0.1.4 still passes torchvision's old `pretrained=`
        warnings.simplefilter("ignore", UserWarning)
        model = lpips.LPIPS(net="alex", pnet_rand=True, version="0.1", verbose=False)
    d = tmp_path_factory.mktemp("lpips")
    sd = model.state_dict()
    # net.sliceK.N.* -> features.N.*: the layout of torchvision's alexnet-owt-7be5be79.pth.
    features = {
        "features." + k.split(".", 2)[2]: v for k, v in sd.items() if k.startswith("net.slice")
    }
    assert len(features) == 10
    alex_path = d / "alexnet_random.pth"
    torch.save(features, alex_path)
    out = d / "sub" / "lpips_alex.npz"
    rc = cli_main(["convert", "lpips", "--alexnet", str(alex_path), "--out", str(out)])
    assert rc == 0 and out.is_file()
    return {"torch": torch, "model": model, "dir": d, "alexnet": alex_path, "npz": out}


@pytest.mark.slow
@pytest.mark.parametrize("shape", [(2, 64, 64, 3), (2, 48, 80, 3)])
def test_lpips_parity_with_lpips_package(lpips_ref, shape):
    torch = lpips_ref["torch"]
    params = M.load_lpips(lpips_ref["npz"])
    rng = np.random.default_rng(5)
    x = rng.random(shape, dtype=np.float32)
    y = rng.random(shape, dtype=np.float32)
    y[1] = np.clip(x[1] + 0.05 * rng.standard_normal(shape[1:], dtype=np.float32), 0, 1)
    with torch.no_grad():
        ref = lpips_ref["model"](_nchw(torch, x), _nchw(torch, y), normalize=True)
    ref = ref.numpy().reshape(-1)
    got = np.asarray(M.lpips(params, x, y))
    assert got.shape == (2,)
    assert ref[1] < ref[0]  # a near copy is closer than an unrelated image
    # A small error in the scaling constants would hide inside the tolerance: check them exactly.
    layer = lpips_ref["model"].scaling_layer
    np.testing.assert_array_equal(layer.shift.numpy().reshape(-1), np.float32(lp.SHIFT))
    np.testing.assert_array_equal(layer.scale.numpy().reshape(-1), np.float32(lp.SCALE))
    np.testing.assert_allclose(got, ref, atol=TOL, rtol=0)
    # Random-trunk distances are only ~0.1, so hold the relative error to 1e-4 as well.
    np.testing.assert_allclose(got, ref, atol=0, rtol=TOL)
    np.testing.assert_allclose(M.lpips(params, x, x), 0.0, atol=1e-6)


def test_convert_sources_agree(lpips_ref, tmp_path):
    """A full lpips state dict (own lin) and explicit --lin give the same file as the CLI run."""
    torch = lpips_ref["torch"]
    full = tmp_path / "lpips_full.pth"
    torch.save(lpips_ref["model"].state_dict(), full)
    out_a, lin_a = convert_lpips(full, tmp_path / "a.npz")
    assert lin_a == str(full)
    out_b, _ = convert_lpips(lpips_ref["alexnet"], tmp_path / "b.npz", lin=default_lin_path())
    ref = lp.load_arrays(lpips_ref["npz"])
    for out in (out_a, out_b):
        arrays = lp.load_arrays(out)
        assert arrays.keys() == ref.keys()
        for k in ref:
            np.testing.assert_array_equal(arrays[k], ref[k], err_msg=k)
    # The lin weights are the lpips package's, reshaped, not the random ones.
    pkg = load_torch_state_dict(default_lin_path())
    np.testing.assert_array_equal(ref["lin3.weight"], pkg["lin2.model.1.weight"].reshape(-1))
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())


def test_convert_errors_are_one_line(lpips_ref, tmp_path, capsys):
    torch = lpips_ref["torch"]
    missing = tmp_path / "nope.pth"
    out = tmp_path / "o.npz"
    rc = cli_main(["convert", "lpips", "--alexnet", str(missing), "--out", str(out)])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"jaxcomp: error: {missing}: AlexNet weights file not found"]
    # A file torch cannot read gets one line, without torch's advice to unpickle it unsafely.
    for name, data, why in (
        ("text.pth", b"not a torch file\n", "not a file written by torch.save"),
        ("pickle.pth", b"\x80\x04N.", "not a file written by torch.save"),
    ):  # fmt: skip
        (tmp_path / name).write_bytes(data)
        rc = cli_main(["convert", "lpips", "--alexnet", str(tmp_path / name), "--out", str(out)])
        assert rc == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"jaxcomp: error: {tmp_path / name}: not a torch checkpoint ({why})"]
    partial = {k: v for k, v in torch.load(lpips_ref["alexnet"]).items() if "features.8" not in k}
    torch.save(partial, tmp_path / "partial.pth")
    with pytest.raises(CheckpointError, match=r"partial.pth: no AlexNet conv4"):
        convert_lpips(tmp_path / "partial.pth", tmp_path / "o.npz")
    assert not (tmp_path / "o.npz").exists()
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(CheckpointError, match="not a jaxcomp LPIPS weights file"):
        M.load_lpips(tmp_path / "other.npz")


def test_lpips_metric_without_weights_warns_once_and_is_none(lpips_ref, capsys):
    assert M.LpipsMetric.from_file(None) is None
    err = capsys.readouterr().err
    assert err.splitlines() == [M.LPIPS_DISABLED_WARNING]
    assert "--lpips-weights FILE" in err and "jaxcomp convert lpips" in err
    with pytest.raises(CheckpointError, match="LPIPS weights file not found"):
        M.LpipsMetric.from_file(lpips_ref["dir"] / "absent.npz")
    metric = M.LpipsMetric.from_file(lpips_ref["npz"])
    rng = np.random.default_rng(6)
    x, y = rng.random((2, 2, 64, 64, 3), dtype=np.float32)
    np.testing.assert_allclose(metric(x, y), M.lpips(metric.params, x, y), atol=1e-7)
    assert metric(x[0], y[0]).shape == ()
    with pytest.raises(ValueError, match=r"LPIPS \(AlexNet\) needs both image sides >= 31 px"):
        metric(x[:, :30], y[:, :30])


@pytest.mark.slow
def test_runtime_loads_and_runs_without_torch(lpips_ref):
    code = textwrap.dedent(
        f"""
        import sys, numpy as np
        from jaxcomp import metrics
        m = metrics.LpipsMetric.from_file({str(lpips_ref["npz"])!r})
        x = np.linspace(0, 1, 32 * 32 * 3, dtype=np.float32).reshape(32, 32, 3)
        v = float(m(x, x[::-1]))
        assert v > 0, v
        assert "torch" not in sys.modules, "torch imported at runtime"
        print("ok")
        """
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"


# -------------------------------------------------------------------------------- gradients


@pytest.mark.slow
def test_gradients(lpips_ref):
    """Reverse-mode gradients (they serve as training losses) against central differences.

    Run in float64: in float32 the finite differences of PSNR (~20 dB) and of a mean over
    thousands of SSIM pixels are dominated by rounding, so a check there would be flaky. The
    float32 path is the same code (the metrics keep the input's float dtype).
    """
    rng = np.random.default_rng(7)
    x = rng.random((1, 32, 32, 3))
    y = np.clip(x + 0.1 * rng.standard_normal(x.shape), 0, 1)
    with jax.enable_x64(True):
        # Converted on the host: eager astype compiled one XLA convert per weight shape.
        params = jax.tree.map(lambda a: jax.numpy.asarray(np.asarray(a, np.float64)),
                              M.load_lpips(lpips_ref["npz"]))
        assert M.lpips(params, x, y).dtype == np.float64
        check_grads(lambda a: M.psnr(a, y).sum(), (x,), order=1, modes=["rev"])
        check_grads(lambda a: M.ssim(a, y).sum(), (x,), order=1, modes=["rev"])
        # A small step: the default 1e-4 often straddles a ReLU or max-pool switch in AlexNet.
        check_grads(lambda a: M.lpips(params, a, y).sum(), (x,), order=1, modes=["rev"], eps=1e-6)
