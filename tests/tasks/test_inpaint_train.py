"""Training and evaluating the learned hole filler: `train inpaint`, `eval inpaint`."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxcomp.cli import main
from jaxcomp.errors import SequenceError
from tests.helpers.jax_cache import persistent_compilation_cache


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    """Two tiny synthetic drives (32x24, 12 frames): one straight, one turning."""
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    root = tmp_path_factory.mktemp("drives")
    for stage, seed, turning in (("early", 1, False), ("middle", 2, True)):
        generate_sequence(SynthConfig(stage=stage, width=32, height=24, n_frames=12, seed=seed,
                                      turning=turning), root / stage, progress=False)
    return root


def _config(drives, **kw):
    from jaxcomp.tasks.inpaint import InpaintTrainConfig

    # The composite's loss with both terms and a band: every part of the loss trains (MS-SSIM
    # at 24 px with the documented 2-scale fallback).
    base = dict(data=(str(drives),), delays=(1, 3), config="tiny", steps=6, batch=4,
                ckpt_every=4, log_every=1, lr=2e-3, loss="l1+ms-ssim", loss_region="holes",
                refine_band=1)
    base.update(kw)
    return InpaintTrainConfig(**base)


@pytest.fixture(scope="module", autouse=True)
def compile_once(tmp_path_factory):
    """Every fit of this module but the joint one compiles the same step: a persistent
    compilation cache, for this module only, lets each fit after the first reuse it."""
    with persistent_compilation_cache(tmp_path_factory.mktemp("xla"), 0.0):
        yield


@pytest.fixture(scope="module")
def whole(drives, tmp_path_factory):
    """An uninterrupted run of :func:`_config` (the reference of the resume test)."""
    from jaxcomp.tasks.inpaint import train_inpaint

    out = tmp_path_factory.mktemp("runs") / "whole"
    train_inpaint(_config(drives), out, progress=False)
    return out


@pytest.fixture(scope="module")
def trained(drives, tmp_path_factory):
    """A run of :func:`_config` killed by a KeyboardInterrupt while the batch of step 5 is
    drawn (just after the step-4 checkpoint), then resumed with the same call."""
    from jaxcomp.tasks import inpaint as task

    cfg = _config(drives)
    out = tmp_path_factory.mktemp("runs") / "killed"
    real = task.make_batch
    calls = {"n": 0}

    def dying(*a, **k):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(*a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(task, "make_batch", dying)
        with pytest.raises(KeyboardInterrupt):
            task.train_inpaint(cfg, out, progress=False)
    assert not (out / task.CURVE_NAME).exists()
    assert json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])["step"] == 4
    task.train_inpaint(cfg, out, progress=False)
    return out


def test_configs_are_the_models_variants():
    from jaxcomp.models.inpaint import VARIANTS
    from jaxcomp.tasks.inpaint import CONFIGS

    assert set(CONFIGS) == set(VARIANTS)


@pytest.mark.slow
def test_one_step_lowers_the_loss_on_a_fixed_batch(drives, tmp_path, monkeypatch, capsys):
    # Every step draws the same pairs: the loss logged at step 2 is that batch's loss after
    # one step (train-mode BatchNorm normalises with the batch's statistics, so the loss is
    # a function of the parameters alone). Through the command line, with _config's settings.
    from jaxcomp.tasks import inpaint as task

    pairs = task.prepare_pairs(_config(drives), progress=False)
    assert len(pairs) == 2 * (11 + 9) and pairs.renders.dtype == np.float16
    fixed = task.batch_rows(len(pairs), 0, 4, 0)
    assert pairs.holes[fixed].any()
    monkeypatch.setattr(task, "batch_rows", lambda *a: fixed)
    out = tmp_path / "fixed"
    assert main(["train", "inpaint", "--data", str(drives), "--out", str(out), "--config",
                 "tiny", "--delays", "1", "3", "--steps", "2", "--batch", "4", "--lr", "5e-4",
                 "--loss", "l1+ms-ssim", "--loss-region", "holes", "--refine-band", "1",
                 "--ckpt-every", "4", "--log-every", "1", "--no-progress"]) == 0
    assert "at step 2, 32x24, gamma 1e-05; wrote curve.png" in capsys.readouterr().out
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert np.isfinite(rows[0]["grad_norm"]) and rows[0]["grad_norm"] > 0
    assert rows[1]["loss"] < rows[0]["loss"]
    assert 0 < rows[0]["ms_ssim"] < rows[1]["ms_ssim"] < 1


def test_optimizer_skips_a_nan_step_and_freezes_the_encoder():
    import jax.numpy as jnp

    from jaxcomp.tasks.inpaint import InpaintTrainConfig, make_optimizer

    params = {"encoder": {"k": jnp.ones(3)}, "head": {"k": jnp.ones(2)}}
    cfg = InpaintTrainConfig(data=("d",), init="ckpt", freeze_encoder=True)
    tx = make_optimizer(cfg, params)
    state = tx.init(params)
    grads = {"encoder": {"k": jnp.ones(3)}, "head": {"k": jnp.ones(2)}}
    up, state = tx.update(grads, state, params)
    assert not np.any(np.asarray(up["encoder"]["k"])) and np.all(np.asarray(up["head"]["k"]) < 0)
    bad = {"encoder": {"k": jnp.ones(3)}, "head": {"k": jnp.array([1.0, jnp.nan])}}
    up, _ = tx.update(bad, state, params)
    assert not any(np.any(np.asarray(x)) for x in jax.tree.leaves(up))


@pytest.mark.slow
def test_killed_fit_resumes_with_the_same_command(whole, trained):
    # The resumed run ends where the uninterrupted one does, each step logged once; the
    # workdir loads as an inpaint model with the graph settings it was trained with.
    from jaxcomp.models.inpaint import load_inpaint_model
    from jaxcomp.tasks import inpaint as task

    want, model = load_inpaint_model(whole)
    got, _ = load_inpaint_model(trained)
    assert model.to_dict() == json.loads((trained / "config.json").read_text())["model"]
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
    rows = [json.loads(x)["step"] for x in (trained / "metrics.jsonl").read_text().splitlines()]
    assert rows == [1, 2, 3, 4, 5, 6]
    assert (trained / task.CURVE_NAME).stat().st_size > 0
    inp = task.load_inpainter(trained)
    assert inp.gamma == pytest.approx(1e-5) and inp.image_size == (32, 24) and inp.step == 6


def test_a_finished_run_refuses_other_settings_before_rendering(drives, whole, tmp_path,
                                                                capsys, monkeypatch):
    # Issue 26: --lr or other data on a finished workdir is refused in one line naming the
    # field, before any render, and config.json is left as it was.
    import shutil

    from jaxcomp.tasks import inpaint as task

    out = tmp_path / "w"
    shutil.copytree(whole, out)
    before = (out / "config.json").read_bytes()
    monkeypatch.setattr(task, "render_pairs", lambda *a, **k: pytest.fail("rendered"))
    base = ["train", "inpaint", "--out", str(out), "--delays", "1", "3", "--config", "tiny",
            "--steps", "6", "--batch", "4", "--ckpt-every", "4", "--log-every", "1",
            "--loss", "l1+ms-ssim", "--loss-region", "holes", "--refine-band", "1",
            "--no-progress"]
    assert main([*base, "--data", str(drives), "--lr", "0.01"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lr (0.002 -> 0.01)" in err[0] and "--force-new" in err[0], err
    assert main([*base, "--data", str(drives / "early"), "--lr", "2e-3"]) == 1
    assert "other settings: data (" in capsys.readouterr().err
    assert (out / "config.json").read_bytes() == before


@pytest.mark.slow
def test_learn_gamma_trains_the_renderers_gamma(drives, tmp_path):
    from jaxcomp.models.inpaint import load_inpaint_model
    from jaxcomp.tasks.inpaint import load_inpainter, train_inpaint

    out = tmp_path / "joint"
    # A soft start (gamma 0.05): the blend's slope in gamma is then far from zero.
    state, rows = train_inpaint(_config(drives, learn_gamma=True, gamma=0.05, gamma_lr=0.2,
                                        steps=2, batch=2, loss="l1", loss_region="whole",
                                        refine_band=0), out, progress=False)
    inp = load_inpainter(out)
    assert inp.gamma != pytest.approx(0.05, rel=1e-3)
    assert inp.gamma == pytest.approx(rows[-1]["gamma"], rel=0.3)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["pipeline"]["learn_gamma"] and cfg["pipeline"]["gamma"] == pytest.approx(inp.gamma)
    variables, _ = load_inpaint_model(out)  # the network alone, without log gamma
    assert set(variables) == {"params", "batch_stats"} and "log_gamma" not in variables["params"]


def test_eval_inpaint_writes_rows_for_every_filler(drives, trained, tmp_path, capsys):
    out = tmp_path / "results.json"
    assert main(["eval", "inpaint", "--data", str(drives), "--ckpt", str(trained), "--delays",
                 "5", "10", "--stride", "3", "--out", str(out), "--no-progress"]) == 0
    res = json.loads(out.read_text())
    assert res["kind"] == "inpaint_eval" and res["config"]["delays"] == [5, 10]
    assert res["config"]["ms_ssim_scales"] == 2  # 24 px: the documented fallback
    assert res["provenance"]["command"][:3] == ["jaxcomp", "eval", "inpaint"]
    rows = res["results"]
    per = [r for r in rows if r["sequence"] != "*"]
    assert {(r["method"], r["delay"]) for r in per} == {
        (m, k) for m in ("telea", "push-pull", "killed") for k in (5, 10)}
    assert len(per) == 2 * 3 * 2 and all(r["n"] == 1 for r in per)  # frame 0 only
    for r in per:
        assert 5 < r["psnr"] < 60 and 0 < r["ms_ssim"] <= 1 and r["fps"] > 0
        assert 0 < r["holes"] < 1 and (r["psnr_holes"] is None or r["psnr_holes"] > 0)
    # One render per frame and delay for every filler (the model's gamma is the baselines').
    for seq in ("synth-early-s1", "synth-middle-s2"):
        for k in (5, 10):
            assert len({r["holes"] for r in per if (r["sequence"], r["delay"]) == (seq, k)}) == 1
    alls = [r for r in rows if r["stage"] == "all"]
    assert {r["method"] for r in alls} == {"telea", "push-pull", "killed"}
    assert "telea" in capsys.readouterr().out


def test_bad_inputs_are_one_line(drives, trained, tmp_path, capsys):
    from jaxcomp.checkpoint import save_checkpoint
    from jaxcomp.tasks.inpaint import train_inpaint

    # A depth checkpoint passed as --ckpt.
    depth = save_checkpoint(tmp_path / "depth", {"w": np.zeros(2, np.float32)},
                            {"kind": "depth", "model": {}})
    assert main(["eval", "inpaint", "--data", str(drives), "--ckpt", str(depth),
                 "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert "not an inpaint model" in err and "\n" not in err
    # A delay past the end of the sequences, in training and in the evaluation.
    with pytest.raises(SequenceError, match="too short for a delay of 12") as e:
        train_inpaint(_config(drives, delays=(1, 12)), tmp_path / "o", progress=False)
    assert "\n" not in str(e.value)
    assert main(["eval", "inpaint", "--data", str(drives), "--ckpt", str(trained), "--delays",
                 "20", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert "too short for a delay of 20" in err and "\n" not in err
    # Sequences of another size than the model was trained at, without --size.
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    wide = generate_sequence(SynthConfig(stage="late", width=40, height=24, n_frames=6, seed=3),
                             tmp_path / "wide", progress=False)
    assert main(["eval", "inpaint", "--data", str(wide), "--ckpt", str(trained), "--delays",
                 "2", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert "trained at 32x24, the sequences are 40x24" in err and "\n" not in err
    # --freeze-encoder without --init: a usage error.
    assert main(["train", "inpaint", "--data", str(drives), "--out", str(tmp_path / "f"),
                 "--freeze-encoder"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--freeze-encoder needs --init" in err and "\n" not in err


def test_export_keeps_the_filler(trained, tmp_path):
    from jaxcomp.fillers import resolve_inpainter
    from jaxcomp.tasks.inpaint import export_inpainter, load_inpainter

    out = export_inpainter(trained, tmp_path / "ship", {"commit": "abc"})
    a, b = load_inpainter(trained), resolve_inpainter(out)
    assert (b.model, b.gamma, b.refine_band, b.image_size, b.step) == (
        a.model, a.gamma, a.refine_band, a.image_size, a.step) and b.step == 6
    for x, y in zip(jax.tree.leaves(a.variables), jax.tree.leaves(b.variables), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["source"] == {"workdir": str(trained), "commit": "abc"}
    assert not (out / "checkpoints").exists()  # no optimizer state


@pytest.mark.slow
def test_eval_offline_fills_ours_with_the_network(drives, trained, tmp_path, capsys):
    """``ours`` takes --inpaint's network (its gamma too); ``ours-pushpull`` stays push-pull;
    ``--inpaint none`` makes ``ours`` push-pull."""
    base = ["eval", "offline", "--data", str(drives), "--methods", "ours,ours-pushpull",
            "--delays", "1", "3", "--stride", "4", "--no-lpips", "--no-progress"]
    res = {}
    for name, spec in (("net", str(trained)), ("none", "none")):
        out = tmp_path / f"{name}.json"
        assert main([*base, "--inpaint", spec, "--out", str(out)]) == 0
        res[name] = json.loads(out.read_text())
    capsys.readouterr()
    by = {(n, r["method"], r["delay"]): r for n, d in res.items() for r in d["results"]
          if r["sequence"] == "*" and r["stage"] == "all"}
    for k in (1, 3):
        # Push-pull whatever --inpaint says; the network's fill differs from it.
        assert by[("net", "ours-pushpull", k)]["psnr"] == by[("none", "ours-pushpull", k)]["psnr"]
        assert by[("none", "ours", k)]["psnr"] == by[("none", "ours-pushpull", k)]["psnr"]
        assert by[("net", "ours", k)]["psnr"] != by[("net", "ours-pushpull", k)]["psnr"]
    net, none = res["net"]["config"], res["none"]["config"]
    assert net["filler"]["filler"] == "net" and net["filler"]["source"] == str(trained)
    assert none["filler"] == {"filler": "push-pull", "source": "push-pull"}
    used = next(iter(net["params_used"].values()))
    assert (used["gamma"], used["gamma_from"]) == (1e-5, "inpainter")
    assert str(trained) in " ".join(net["provenance"]["data"])


def test_the_filler_rule(trained, tmp_path):
    import dataclasses

    from jaxcomp import pipeline
    from jaxcomp.checkpoint import CheckpointError, save_checkpoint
    from jaxcomp.graph import (
        GraphSpec,
        build,
        check_filler_size,
        resolve_gains,
        resolve_gamma,
        resolve_inpainter,
        with_filler,
    )

    assert resolve_inpainter("none") is None and resolve_inpainter("None") is None
    with pytest.raises(CheckpointError, match="no such checkpoint directory"):
        resolve_inpainter(tmp_path / "nothing")
    depth = save_checkpoint(tmp_path / "depth", {"w": np.zeros(2, np.float32)},
                            {"kind": "depth", "model": {}})
    with pytest.raises(CheckpointError, match="a 'depth' checkpoint, not an inpaint model"):
        resolve_inpainter(depth)
    inp = resolve_inpainter(trained)
    cfg = pipeline.PipelineConfig(height=24, width=32)
    c, p = with_filler(cfg, pipeline.default_params(), inp)
    assert (c.hole_fill, c.inpaint_model, c.refine_band) == ("net", inp.model, inp.refine_band)
    assert p["inpaint"] is inp.variables
    c, p = with_filler(cfg, {**pipeline.default_params(), "inpaint": 1}, None)
    assert c.hole_fill == "push_pull" and "inpaint" not in p
    raw = dataclasses.replace(cfg, hole_fill="none")
    assert with_filler(raw, {}, inp)[0] is raw  # the unfilled render stays unfilled
    # gamma: explicit, else the inpainter's, else the dynamics file's, else the default.
    odd = inp._replace(gamma=0.02)
    assert resolve_gamma(0.5, odd, 3e-5) == (0.5, "given")
    assert resolve_gamma(None, odd, 3e-5) == (0.02, "inpainter")
    assert resolve_gamma(None, inp._replace(gamma=None), 3e-5) == (3e-5, "dynamics")
    assert resolve_gamma(None, None, None) == (pipeline.DEFAULT_GAMMA, "default")
    used = resolve_gains(GraphSpec(mu=0.9), None, None, odd)
    assert (used["gamma"], used["gamma_from"], used["mu"]) == (0.02, "inpainter", 0.9)
    # build: the checkpoint's network, rendered at its gamma.
    g = build(GraphSpec(inpaint=str(trained)), 24, 32, warn=lambda m: None)
    assert g.config.hole_fill == "net" and g.params["inpaint"] is not None
    assert g.provenance["gamma_from"] == ("inpainter" if inp.gamma is not None else "default")
    warned = []
    # 320x180 runs the network at 1/7 (inpaint_scale_for): 46x26, within 2x, no warning; a
    # 320x24 image cannot be scaled (its height is the trained one): 10x too wide.
    check_filler_size(inp, (320, 180), warn=warned.append)
    assert not warned
    check_filler_size(inp, (320, 24), warn=warned.append)
    assert len(warned) == 1 and "trained at 32x24; running it at 320x24" in warned[0]
    check_filler_size(inp, (48, 30), warn=warned.append)
    assert len(warned) == 1  # within 2x: no warning
    build(GraphSpec(inpaint=str(trained)), 24, 320, warn=warned.append)
    assert len(warned) == 2  # build warns through the same rule
