"""jaxcomp.training (shared loop) and the depth finetuning pieces built on it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp.checkpoint import latest_step, load_checkpoint, save_checkpoint
from jaxcomp.errors import CheckpointError
from jaxcomp.models.depth import init_depth_params, load_depth_model
from jaxcomp.tasks.depth import make_depth_loss, make_depth_optimizer, silog_loss
from jaxcomp.training import NonFiniteLossError, create_train_state, fit, make_train_step
from tests.helpers.jax_cache import persistent_compilation_cache
from tests.helpers.training import (
    BN_TX_LR,
    TINY,
    depth_batch,
    depth_tx,
    inpaint_batch,
    inpaint_loss,
    write_depth_sequence,
)

REPO = Path(__file__).resolve().parents[2]


# XLA CPU compiles a train step about twice as fast at optimisation level 0 (the time goes to
# LLVM's per-fusion passes), with the same numbers for the checks made here: the BatchNorm
# reference step and the two-device subprocesses (through XLA_FLAGS, read when jax starts) use
# it. The depth reference goes through fit instead, as the command-line runs: one compile.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
_TWO_DEVICE_FLAGS = ("--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0 "
                     "--xla_llvm_disable_expensive_passes=true")
# Every depth training step of this module, through fit or the command line, is the one of
# train/configs/depth_synth_tiny.json (lr 3e-4, head lr x1) over a 2-step schedule, at TINY with
# batch 2 (tests.helpers.training.depth_tx), so that it is compiled once (compile_once).


@pytest.fixture(scope="module", autouse=True)
def compile_once(tmp_path_factory):
    """The depth reference (``one_step``) and every command-line run of this module fit the
    same step (``depth_tx`` at TINY, batch 2), each fit with a jit of its own: a persistent
    compilation cache, for this module only, lets each fit after the first load the step
    instead of compiling it again."""
    with persistent_compilation_cache(tmp_path_factory.mktemp("xla"), 1.0):
        yield


def test_silog_loss():
    r = np.random.RandomState(0)
    pred = r.uniform(0.5, 10, (2, 5, 7)).astype(np.float32)
    label = r.uniform(0.5, 10, (2, 5, 7)).astype(np.float32)
    label[0, 0] = 0.0
    label[1, 1] = 30.0
    valid = (label >= 0.2) & (label <= 20)
    d = np.log(label[valid]) - np.log(pred[valid])
    want = np.sqrt(np.mean(d**2) - 0.5 * np.mean(d) ** 2)
    loss, n = silog_loss(jnp.asarray(pred), jnp.asarray(label))
    assert int(n) == valid.sum()
    np.testing.assert_allclose(float(loss), want, rtol=1e-5)
    # lambda = 1 is fully scale invariant.
    a, _ = silog_loss(jnp.asarray(pred), jnp.asarray(label), lam=1.0)
    b, _ = silog_loss(jnp.asarray(3 * pred), jnp.asarray(label), lam=1.0)
    np.testing.assert_allclose(float(a), float(b), rtol=1e-4)


@pytest.fixture(scope="module")
def one_step(tmp_path_factory):
    """Two depth-finetuning steps through fit on one device (shared by the 1-vs-2-device
    comparison): the state after the first, and the metrics rows of both."""
    wd = tmp_path_factory.mktemp("one_step")
    kw = dict(init_params=init_depth_params(TINY, 0), tx=depth_tx(),
              loss_fn=make_depth_loss(TINY), get_batch=lambda step: depth_batch(),
              config={"kind": "depth", "model": TINY.to_dict()}, log_every=1, progress=False)
    s1, (m1,) = fit(wd, steps=1, **kw)
    s1 = jax.device_get(s1)
    _, (m2,) = fit(wd, steps=2, **kw)  # resumes at step 1
    return s1, m1, m2


@pytest.mark.slow
def test_one_step_lowers_loss(one_step):
    # metrics["loss"] is the loss at the step's input params, so the second step's is the loss
    # after the first update (the batch is the same).
    s1, m1, m2 = one_step
    before, after = float(m1["loss"]), float(m2["loss"])
    assert int(s1.step) == 1
    assert np.isfinite(before) and after < before, (before, after)


# A small regression problem through the depth optimizer: fast to compile, same state shapes
# (multi_transform + AdamW namedtuples) as the real run.
def _toy():
    params = {"encoder": {"w": jnp.ones((3,))}, "head": {"b": jnp.zeros(())}}

    def loss_fn(p, batch, rng):
        pred = batch["x"] @ p["encoder"]["w"] + p["head"]["b"]
        loss = jnp.mean((pred - batch["y"]) ** 2) * batch["scale"][0]
        return loss, {"noise": jax.random.uniform(rng)}

    def get_batch(step):
        r = np.random.default_rng(step)
        x = r.normal(size=(4, 3)).astype(np.float32)
        y = (x @ np.array([1.0, -2.0, 0.5]) + 0.3).astype(np.float32)
        return {"x": x, "y": y, "scale": np.full((4,), 1.0, np.float32)}

    return params, loss_fn, get_batch


def _fit(workdir, steps, get_batch=None, loss_fn=None, **kw):
    params, toy_loss, toy_batch = _toy()
    cfg = {"kind": "toy", "model": {"n": 3}}
    return fit(workdir, init_params=params, tx=make_depth_optimizer(6, lr=0.05),
               loss_fn=loss_fn or toy_loss, get_batch=get_batch or toy_batch, steps=steps,
               config=cfg, progress=False, **kw)  # fmt: skip


def test_resume_matches_uninterrupted(tmp_path):
    full, rows = _fit(tmp_path / "a", 6, ckpt_every=2, log_every=1)
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert all(np.isfinite(r["loss"]) and r["steps_per_s"] > 0 for r in rows)
    part, _ = _fit(tmp_path / "b", 3, ckpt_every=2)
    assert latest_step(tmp_path / "b") == 3
    resumed, rows_b = _fit(tmp_path / "b", 6, ckpt_every=2, log_every=1)
    assert [r["step"] for r in rows_b] == [4, 5, 6]
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6),
                 resumed.params, full.params)  # fmt: skip
    assert int(resumed.step) == 6
    params, cfg = load_checkpoint(tmp_path / "b")
    assert cfg["step"] == 6 and cfg["kind"] == "toy"
    np.testing.assert_allclose(params["encoder"]["w"], full.params["encoder"]["w"], rtol=1e-6)
    lines = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(s)["step"] for s in lines] == [3, 4, 5, 6]
    with pytest.raises(CheckpointError, match=r"settings: model\.n \(3 -> 4\); .*--force-new"):
        fit(tmp_path / "b", init_params=_toy()[0], tx=make_depth_optimizer(6), loss_fn=_toy()[1],
            get_batch=_toy()[2], steps=7, config={"kind": "toy", "model": {"n": 4}},
            progress=False)  # fmt: skip


def test_freeze_encoder(tmp_path):
    init = params = _toy()[0]
    tx = make_depth_optimizer(6, lr=0.05, freeze_encoder=True)
    state, _ = fit(tmp_path, init_params=params, tx=tx, loss_fn=_toy()[1], get_batch=_toy()[2],
                   steps=2, config={"kind": "toy"}, progress=False)  # fmt: skip
    np.testing.assert_array_equal(state.params["encoder"]["w"], init["encoder"]["w"])
    assert float(state.params["head"]["b"]) != 0.0


def test_nan_stops_and_keeps_last_good(tmp_path):
    _, _, toy_batch = _toy()

    def get_batch(step):
        b = toy_batch(step)
        if step == 3:
            b["scale"][:] = np.nan
        return b

    with pytest.raises(NonFiniteLossError, match="step 4"):
        _fit(tmp_path, 6, get_batch=get_batch, ckpt_every=2)
    assert latest_step(tmp_path) == 2


def test_keyboard_interrupt_saves(tmp_path):
    _, _, toy_batch = _toy()

    def get_batch(step):
        if step == 3:
            raise KeyboardInterrupt
        return toy_batch(step)

    with pytest.raises(KeyboardInterrupt):
        _fit(tmp_path, 10, get_batch=get_batch, ckpt_every=100)
    assert latest_step(tmp_path) == 3


_TWO_DEVICES = r"""
import sys, jax, numpy as np
assert jax.device_count() == 2, jax.devices()
from jaxcomp.tasks.depth import make_depth_loss
from jaxcomp.models.depth import init_depth_params
from jaxcomp.training import create_train_state, data_mesh, make_train_step, replicate, shard_batch
from tests.helpers.training import TINY, depth_batch, depth_tx
tx = depth_tx()
mesh = data_mesh()
state = replicate(create_train_state(init_depth_params(TINY, 0), tx), mesh)
batch = shard_batch(depth_batch(), mesh)
assert len(batch["rgb"].sharding.device_set) == 2
assert batch["rgb"].addressable_shards[0].data.shape[0] == 1  # one row per device
s, m = jax.jit(make_train_step(make_depth_loss(TINY), tx))(state, batch, jax.random.key(1))
leaves = jax.tree.leaves(jax.device_get(s.params))
np.savez(sys.argv[1], loss=float(m["loss"]), grad_norm=float(m["grad_norm"]),
         **{f"p{i}": x for i, x in enumerate(leaves)})
"""


@pytest.mark.slow
def test_two_devices_match_one(one_step, tmp_path):
    # The flag must be set before jax is imported, hence the subprocess.
    env = dict(os.environ, XLA_FLAGS=_TWO_DEVICE_FLAGS, JAX_PLATFORMS="cpu",
               PYTHONPATH=str(REPO))
    out = tmp_path / "two.npz"
    r = subprocess.run([sys.executable, "-c", _TWO_DEVICES, str(out)], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    two = np.load(out)
    s1, m1, _ = one_step
    np.testing.assert_allclose(float(two["loss"]), float(m1["loss"]), rtol=1e-5)
    np.testing.assert_allclose(float(two["grad_norm"]), float(m1["grad_norm"]), rtol=1e-4)
    # Adam's first step is ~lr * sign(grad): near-zero gradients may flip sign under another
    # reduction order, so parameters agree to a small fraction of one step (lr 3e-4).
    leaves = jax.tree.leaves(s1.params)
    err = max(float(np.abs(two[f"p{i}"] - x).max()) for i, x in enumerate(leaves))
    assert err < 5e-5, err


@pytest.mark.slow
def test_cli_train_depth_and_resume(tmp_path):
    from jaxcomp.cli import main

    write_depth_sequence(tmp_path / "seq")
    params = init_depth_params(TINY, jax.random.key(0))
    save_checkpoint(tmp_path / "init", params, {"kind": "depth", "model": TINY.to_dict(),
                                                 "source": {}})  # fmt: skip
    # The optimizer of train/configs/depth_synth_tiny.json (lr 3e-4, head x1) over 2 steps, as
    # the other command-line runs here: the same step, compiled once (compile_once).
    args = ["train", "depth", "--data", str(tmp_path / "seq"), "--init", str(tmp_path / "init"),
            "--out", str(tmp_path / "wd"), "--batch", "2", "--lr", "3e-4", "--head-lr-mult", "1",
            "--no-progress", "--log-every", "1"]  # fmt: skip
    assert main(args + ["--steps", "2", "--ckpt-every", "1"]) == 0
    assert latest_step(tmp_path / "wd") == 2
    assert sorted(p.name for p in (tmp_path / "wd" / "checkpoints").iterdir()) == ["1", "2"]
    p, config = load_depth_model(tmp_path / "wd")
    assert config == TINY
    cfg = json.loads((tmp_path / "wd" / "config.json").read_text())
    assert cfg["train"]["image_size"] == [28, 28] and cfg["kind"] == "depth"
    assert (cfg["train"]["lr"], cfg["train"]["head_lr_mult"]) == (3e-4, 1.0)
    rows = [json.loads(s) for s in (tmp_path / "wd" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all(r["valid_px"] > 0 for r in rows)
    # Rerunning a finished run resumes at its last step and trains nothing more.
    assert main(args + ["--steps", "2"]) == 0
    assert latest_step(tmp_path / "wd") == 2
    assert len((tmp_path / "wd" / "metrics.jsonl").read_text().splitlines()) == 2


# ------------------------------------------------------------ settings, configs, train/run.py


def test_depth_train_config_validates_with_one_line_naming_the_option():
    from jaxcomp.errors import ConfigError
    from jaxcomp.tasks.depth import DepthTrainConfig

    c = DepthTrainConfig(data="seqs", init=Path("ck"))
    assert c.data == ("seqs",) and c.init == "ck" and c.steps == 2000 and c.lr == 5e-6
    assert c.replace(lr=1).lr == 1.0 and isinstance(c.replace(lr=1).lr, float)
    assert c.replace(batch=2.0).batch == 2 and isinstance(c.replace(batch=2.0).batch, int)
    assert DepthTrainConfig(**c.to_dict()) == c
    bad = {
        "steps": (0, r"^steps must be an integer >= 1, got 0$"),
        "batch": (2.5, r"^batch must be an integer >= 1, got 2.5$"),
        "ckpt_every": (-1, r"^ckpt_every must be an integer >= 1"),
        "log_every": (True, r"^log_every must be an integer >= 1, got True"),
        "lr": (0.0, r"^lr must be a finite number > 0, got 0$"),
        "weight_decay": (float("nan"), r"^weight_decay must be a finite number >= 0, got nan"),
        "head_lr_mult": (np.float64(-1.0), r"^head_lr_mult must be a finite number >= 0, got -1$"),
        "min_depth": (0.0, r"^min_depth must be a finite number > 0"),
        "max_depth": (0.1, r"^min_depth 0.2 must be below max_depth 0.1$"),
        "seed": (-1, r"^seed must be an integer in \[0, 4294967295\], got -1"),
        "input_size": (0, r"^input_size must be an integer in \[14, 4096\], got 0"),
        "bf16": ("yes", r"^bf16 must be true or false"),
        "data": ([], r"^data must list at least one value"),
        "init": ("", r"^init must be a checkpoint path"),
    }
    for field, (value, match) in bad.items():
        with pytest.raises(ConfigError, match=match) as e:
            c.replace(**{field: value})
        assert "\n" not in str(e.value)


def test_shipped_configs_parse():
    import dataclasses

    from jaxcomp.tasks import load_config, task_entry

    paths = sorted((REPO / "train" / "configs").glob("*.json"))
    assert {p.name for p in paths} >= {"depth_terra.json", "depth_synth_tiny.json",
                                       "dynamics_terrains.json"}
    for p in paths:
        task, config = load_config(p)
        assert isinstance(config, task_entry(task)[0]), p
        # Every field is spelled out, so a renamed or removed field cannot go unnoticed.
        fields = {f.name for f in dataclasses.fields(config)}
        assert set(json.loads(p.read_text())) == {"task", *fields}, p
    _, terra = load_config(REPO / "train" / "configs" / "depth_terra.json")
    assert (terra.lr, terra.head_lr_mult, terra.weight_decay, terra.batch) == (5e-6, 10, 0.01, 32)


def test_load_config_refuses_unknown_missing_and_bad_fields(tmp_path):
    from jaxcomp.errors import JaxcompError, UsageError
    from jaxcomp.tasks import load_config, parse_override

    assert parse_override("steps=2") == ("steps", 2)
    assert parse_override("init=ck/x") == ("init", "ck/x")
    assert parse_override('data=["a","b"]') == ("data", ["a", "b"])
    p = tmp_path / "c.json"
    cases = [
        ({"task": "depth", "data": "d", "init": "i", "stpes": 3}, r"unknown DepthTrainConfig "
         r"field\(s\) stpes"),
        ({"task": "depth", "data": "d"}, r"missing DepthTrainConfig field\(s\) init"),
        ({"data": "d", "init": "i"}, r'no "task" field'),
        ({"task": "paint", "data": "d", "init": "i"}, "unknown task 'paint'"),
        ({"task": "depth", "data": "d", "init": "i", "batch": 0}, r"c.json: batch must be an "
         r"integer >= 1, got 0$"),
    ]
    for obj, match in cases:
        p.write_text(json.dumps(obj))
        with pytest.raises(JaxcompError, match=match):
            load_config(p)
    p.write_text(json.dumps({"task": "depth", "data": "d", "init": "i"}))
    _, c = load_config(p, ["steps=7", "data=x"])
    assert c.steps == 7 and c.data == ("x",)
    with pytest.raises(UsageError, match="expected KEY=VALUE"):
        load_config(p, ["steps"])


@pytest.fixture
def tiny_run(tmp_path):
    """A 3-frame 28x28 sequence and a TINY random-init depth checkpoint."""
    write_depth_sequence(tmp_path / "seq")
    params = init_depth_params(TINY, jax.random.key(0))
    save_checkpoint(tmp_path / "init", params, {"kind": "depth", "model": TINY.to_dict(),
                                                 "source": {}})  # fmt: skip
    return tmp_path


def test_train_run_py_trains_the_tiny_config(tiny_run, capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_run", REPO / "train" / "run.py")
    run_py = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_py)
    wd = tiny_run / "wd"
    argv = [str(REPO / "train" / "configs" / "depth_synth_tiny.json"), "--out", str(wd),
            "--set", "steps=2", "--set", "batch=2", "--set", "log_every=1",
            "--set", f"data={tiny_run / 'seq'}", "--set", f"init={tiny_run / 'init'}",
            "--no-progress"]  # fmt: skip
    assert run_py.main(argv) == 0
    assert capsys.readouterr().out.startswith(f"{wd}: at step 2, last loss ")
    assert latest_step(wd) == 2
    cfg = json.loads((wd / "config.json").read_text())
    # The rest of the run's settings are the shipped config's.
    assert cfg["train"]["lr"] == 3e-4 and cfg["train"]["head_lr_mult"] == 1.0
    assert cfg["train"]["steps"] == 2 and cfg["train"]["data"] == [str(tiny_run / "seq")]
    assert run_py.main(argv[:1] + ["--set", "steps=0"]) == 1
    assert capsys.readouterr().err.strip().splitlines() == [
        "train/run.py: error: " + str(REPO / "train" / "configs" / "depth_synth_tiny.json")
        + ": steps must be an integer >= 1, got 0"
    ]


def test_cli_train_depth_config_and_flag_override(tiny_run, capsys):
    from jaxcomp.cli import main

    conf = tiny_run / "c.json"
    # The file's optimizer is the shipped tiny config's, as in the other command-line runs here
    # (one compiled step); --steps overrides its 5.
    conf.write_text(json.dumps({"task": "depth", "data": [str(tiny_run / "seq")],
                                "init": str(tiny_run / "init"), "steps": 5, "batch": 2,
                                "lr": 3e-4, "head_lr_mult": 1.0, "log_every": 1}))  # fmt: skip
    wd = tiny_run / "wd"
    assert main(["train", "depth", "--config", str(conf), "--out", str(wd), "--steps", "2",
                 "--no-progress"]) == 0  # fmt: skip
    assert latest_step(wd) == 2
    train = json.loads((wd / "config.json").read_text())["train"]
    assert train["steps"] == 2 and train["batch"] == 2
    assert train["lr"] == 3e-4 and train["head_lr_mult"] == 1.0  # the file's, not the defaults
    capsys.readouterr()
    assert main(["train", "depth", "--out", str(wd), "--init", "x"]) == 2  # a usage error
    assert capsys.readouterr().err.strip() == (
        "jaxcomp train depth: error: the following arguments are required: --data (or --config "
        "FILE.json) (see 'jaxcomp train depth --help')"
    )
    assert main(["train", "depth", "--out", str(wd), "--data", "d", "--init", "x",
                 "--min-depth", "30"]) == 1  # fmt: skip
    assert "min_depth 30 must be below max_depth 20" in capsys.readouterr().err


def test_resume_drops_metrics_logged_after_the_checkpoint(tmp_path):
    # A run killed after its last checkpoint logged steps it will train again: on resume
    # those rows go, so every step is logged once (the SIGKILL case, simulated by the log).
    _fit(tmp_path, 4, ckpt_every=2, log_every=1)
    ckpt = tmp_path / "checkpoints"
    import shutil

    shutil.rmtree(ckpt / "4")  # as if killed after logging step 4, before saving it
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 5, "loss": 1.0}\n{"step": 6, "lo')  # and a line cut short
    _, rows = _fit(tmp_path, 6, ckpt_every=2, log_every=1)
    assert [r["step"] for r in rows] == [3, 4, 5, 6]
    steps = [json.loads(s)["step"] for s in (tmp_path / "metrics.jsonl").read_text().split("\n")
             if s]
    assert steps == [1, 2, 3, 4, 5, 6]


def test_unreadable_latest_checkpoint_falls_back_to_the_previous(tmp_path, capsys):
    full, _ = _fit(tmp_path / "a", 6, ckpt_every=2)
    _fit(tmp_path / "b", 4, ckpt_every=2)
    bad = tmp_path / "b" / "checkpoints" / "4"
    for f in bad.rglob("*"):  # damage every data file of step 4
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(b"\0" * 7)
    resumed, rows = _fit(tmp_path / "b", 6, ckpt_every=2, log_every=1)
    err = capsys.readouterr().err
    assert "warning:" in err and "unreadable checkpoint" in err and "trying the previous" in err
    assert [r["step"] for r in rows] == [3, 4, 5, 6]  # resumed from step 2
    assert (tmp_path / "b" / "corrupt" / "4").is_dir()
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6),
                 resumed.params, full.params)  # fmt: skip


@pytest.mark.parametrize("kw", [{"steps": 0}, {"ckpt_every": 0}, {"log_every": -1}])
def test_fit_refuses_non_positive_periods(tmp_path, kw):
    from jaxcomp.errors import ConfigError

    steps = kw.pop("steps", 2)
    with pytest.raises(ConfigError, match="must be an integer >= 1"):
        _fit(tmp_path, steps, **kw)
    assert not (tmp_path / "checkpoints").exists()


# ----------------------------------------------------- model state (BatchNorm statistics)

@pytest.fixture(scope="module")
def bn_steps():
    """Two optimizer steps of the tiny inpainter on one fixed batch, one device."""
    import optax

    from jaxcomp.models.inpaint import init_inpaint_params, variant_config

    v = init_inpaint_params(variant_config("tiny"), 0)
    tx = optax.adam(BN_TX_LR)
    step = jax.jit(make_train_step(inpaint_loss, tx, with_model_state=True),
                   compiler_options=FAST_COMPILE)
    s0 = create_train_state(v["params"], tx, {"batch_stats": v["batch_stats"]})
    batch = jax.tree.map(jnp.asarray, inpaint_batch())
    s1, m1 = step(s0, batch, jax.random.key(1))
    s1 = jax.device_get(s1)
    _, m2 = step(jax.tree.map(jnp.asarray, s1), batch, jax.random.key(1))
    return jax.device_get(s0), s1, jax.device_get(m1), jax.device_get(m2)


@pytest.mark.slow
def test_one_step_with_batch_norm_state_lowers_the_loss(bn_steps):
    s0, s1, m1, m2 = bn_steps
    assert float(m2["loss"]) < float(m1["loss"]), (m1["loss"], m2["loss"])
    # The statistics moved (momentum 0.9 toward the batch's), the optimizer never saw them.
    moved = jax.tree.map(lambda a, b: float(np.abs(a - b).max()), s1.model_state,
                         s0.model_state)  # fmt: skip
    assert min(jax.tree.leaves(moved)) > 0
    assert "batch_stats" not in s1.params and len(jax.tree.leaves(s1.opt_state)) > 1


def _toy_with_state():
    params, toy_loss, toy_batch = _toy()

    def loss_fn(p, state, batch, rng):
        loss, metrics = toy_loss(p, batch, rng)
        # A running mean of the inputs, as BatchNorm keeps one: not trained, only updated.
        mean = 0.9 * state["mean"] + 0.1 * jnp.mean(batch["x"], axis=0)
        return loss, (metrics, {"mean": mean, "count": state["count"] + 1})

    return params, loss_fn, toy_batch, {"mean": jnp.zeros((3,)), "count": jnp.zeros((),
                                                                                   jnp.int32)}


def test_model_state_is_saved_and_restored_on_resume(tmp_path):
    params, loss_fn, get_batch, state0 = _toy_with_state()
    kw = dict(init_params=params, tx=make_depth_optimizer(6, lr=0.05), loss_fn=loss_fn,
              get_batch=get_batch, config={"kind": "toy"}, progress=False, ckpt_every=2,
              init_model_state=state0)  # fmt: skip
    full, _ = fit(tmp_path / "a", steps=6, **kw)
    assert int(full.model_state["count"]) == 6
    fit(tmp_path / "b", steps=3, **kw)
    resumed, rows = fit(tmp_path / "b", steps=6, log_every=1, **kw)
    assert [r["step"] for r in rows] == [4, 5, 6]
    # Restored at step 3, not restarted from init_model_state: the count runs on to 6.
    assert int(resumed.model_state["count"]) == 6
    np.testing.assert_allclose(resumed.model_state["mean"], full.model_state["mean"], rtol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6),
                 resumed.params, full.params)  # fmt: skip
    # A task without model state keeps the checkpoint it always had.
    plain, _ = _fit(tmp_path / "c", 2)
    assert plain.model_state == {}
    assert "model_state" in (tmp_path / "b" / "checkpoints" / "6" / "state" / "_METADATA"
                             ).read_text()  # fmt: skip
    assert "model_state" not in (tmp_path / "c" / "checkpoints" / "2" / "state" / "_METADATA"
                                 ).read_text()  # fmt: skip


_TWO_DEVICES_BN = r"""
import sys, jax, numpy as np, optax
assert jax.device_count() == 2, jax.devices()
from jaxcomp.models.inpaint import init_inpaint_params, variant_config
from jaxcomp.training import create_train_state, data_mesh, make_train_step, replicate, shard_batch
from tests.helpers.training import BN_TX_LR, inpaint_batch, inpaint_loss
v = init_inpaint_params(variant_config("tiny"), 0)
tx = optax.adam(BN_TX_LR)
mesh = data_mesh()
state = replicate(create_train_state(v["params"], tx, {"batch_stats": v["batch_stats"]}), mesh)
batch = shard_batch(inpaint_batch(), mesh)
assert batch["frame"].addressable_shards[0].data.shape[0] == 1  # one row per device
step = jax.jit(make_train_step(inpaint_loss, tx, with_model_state=True))
s, m = step(state, batch, jax.random.key(1))
s = jax.device_get(s)
np.savez(sys.argv[1], loss=float(m["loss"]), grad_norm=float(m["grad_norm"]),
         **{f"p{i}": x for i, x in enumerate(jax.tree.leaves(s.params))},
         **{f"s{i}": x for i, x in enumerate(jax.tree.leaves(s.model_state))})
"""


@pytest.mark.slow
def test_two_devices_match_one_with_batch_norm(bn_steps, tmp_path):
    # BatchNorm over a batch sharded one row per device: the statistics are the global batch's
    # (XLA all-reduces them), so the step is the one-device step.
    env = dict(os.environ, XLA_FLAGS=_TWO_DEVICE_FLAGS, JAX_PLATFORMS="cpu",
               PYTHONPATH=str(REPO))
    out = tmp_path / "two.npz"
    r = subprocess.run([sys.executable, "-c", _TWO_DEVICES_BN, str(out)], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    two = np.load(out)
    _, s1, m1, _ = bn_steps
    np.testing.assert_allclose(float(two["loss"]), float(m1["loss"]), rtol=1e-5)
    np.testing.assert_allclose(float(two["grad_norm"]), float(m1["grad_norm"]), rtol=1e-4)
    stats = jax.tree.leaves(s1.model_state)
    assert len(stats) > 10
    for i, x in enumerate(stats):
        np.testing.assert_allclose(two[f"s{i}"], x, rtol=1e-4, atol=1e-6)
    # Adam's first step is ~lr * sign(grad): near-zero gradients may flip sign under another
    # reduction order, so parameters agree to a fraction of one step (lr 3e-3).
    err = max(float(np.abs(two[f"p{i}"] - x).max())
              for i, x in enumerate(jax.tree.leaves(s1.params)))  # fmt: skip
    assert err < 1e-4, err


@pytest.mark.slow
def test_an_inpaint_workdir_loads_as_an_inpaint_model(tmp_path):
    import optax

    from jaxcomp.models.inpaint import init_inpaint_params, load_inpaint_model, variant_config

    tiny = variant_config("tiny")
    v = init_inpaint_params(tiny, 0)
    state, _ = fit(tmp_path, init_params=v["params"], tx=optax.adam(BN_TX_LR),
                   loss_fn=inpaint_loss, get_batch=lambda step: inpaint_batch(),
                   steps=1, config={"kind": "inpaint", "model": tiny.to_dict()},
                   progress=False, init_model_state={"batch_stats": v["batch_stats"]})
    got, config = load_inpaint_model(tmp_path)
    assert config == tiny
    jax.tree.map(np.testing.assert_array_equal, got,
                 {"params": state.params, "batch_stats": state.model_state["batch_stats"]})
