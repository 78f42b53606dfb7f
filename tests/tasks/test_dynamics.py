"""Learning mu, eta, gamma through the graph: the loss, dynamics.json and `train dynamics`."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp import camera, losses, pipeline
from jaxcomp.data import gains
from jaxcomp.errors import ConfigError, SequenceError
from tests.helpers.jax_cache import persistent_compilation_cache

T_BC = np.asarray(camera.look_from_base(0.1, 0.0, 0.35, pitch_down=0.05))
# The graphs this module's own jits compile run on 12x16 and 48x27 images: compiling them is
# nearly all of a test's time, LLVM's optimisation passes ~40% of it. Without them XLA's graph
# passes are the same and the machine code slower, which at these sizes costs nothing (float
# rounding may differ from -O3's in the last bits).
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def _plan(dtype, **kw):
    fields = {"state0": jnp.asarray([0.5, -0.2, 0.1, 0.0, 0.01, -0.02], dtype),
              "command_times": jnp.asarray([-0.05, 0.1, 0.2], dtype),
              "commands": jnp.asarray([[0.4, 0.2], [0.5, -0.3], [0.3, 0.1]], dtype),
              "display_times": jnp.asarray([0.1, 0.25], dtype),
              "T_base_camera": jnp.asarray(T_BC, dtype)}
    fields.update(kw)
    # Fields added later (e.g. attitude rates) start at zero.
    extra = {f: jnp.zeros(3, dtype) for f in pipeline.KinematicPlan._fields if f not in fields}
    return pipeline.KinematicPlan(**fields, **extra)


def _scene(dtype):
    # Smooth texture and depth: the soft blend (gamma = 0.05) is then smooth in the pose, so a
    # finite difference of the loss is meaningful.
    h, w = 12, 16
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([0.5 + 0.4 * np.sin(xx / 2.5), 0.5 + 0.4 * np.cos(yy / 2.0),
                    0.5 + 0.3 * np.sin((xx + yy) / 3.0)], -1).astype(dtype)
    depth = (2.0 + 0.3 * np.sin(xx / 4.0) + yy / 30.0).astype(dtype)
    K = np.array([[14.0, 0, 7.5], [0, 14.0, 5.5], [0, 0, 1]], dtype)
    cfg = pipeline.PipelineConfig(h, w, hole_fill="none", lowering="scatter")
    pose = np.asarray(camera.pose_from_planar(0.5, -0.2, 0.1, 0.0, 0.01, -0.02)) @ T_BC
    return rgb, depth, K, cfg, pose.astype(dtype)


def _sample(dtype, targets, group=0):
    rgb, depth, K, _, pose = _scene(dtype)
    return losses.FrameSample(rgb=rgb, depth=depth, K=K, pose=pose, plan=_plan(dtype),
                                targets=targets, target_poses=np.stack([pose, pose]),
                                group=np.int32(group))


@pytest.mark.slow
def test_check_grads_of_the_loss_in_mu_eta_gamma():
    from jax.test_util import check_vjp

    with jax.enable_x64(True):
        rgb, depth, K, cfg, pose = _scene(np.float64)
        # Targets rendered at other gains, so that the loss is away from its minimum.
        truth = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64),
                             pipeline.default_params(0.05, mu=0.8, eta=1.3))
        render = jax.jit(pipeline.compensate, static_argnums=1, compiler_options=FAST_COMPILE)
        targets = render(truth, cfg, rgb, depth, K, pose, _plan(jnp.float64)).images
        sample = _sample(np.float64, targets)
        lw = jnp.asarray([0.5, 0.5], jnp.float64)

        def f(log_gamma, log_mu, log_eta):
            params = {"log_gamma": log_gamma, "depth": None,
                      "dynamics": {"log_mu": jnp.stack([log_mu]),
                                   "log_eta": jnp.stack([log_eta])}}
            return losses.future_frame_loss(params, cfg, sample, lw)[0]

        # check_grads(f, x, order=1, modes=["rev"]) is check_vjp(f, partial(jax.vjp, f), x):
        # reverse mode against central differences of f along a random direction. Here the
        # loss and its gradient are one compiled program (jax.vjp of a jitted f compiles the
        # forward, its linearization and the transpose apart); for a scalar loss the VJP of
        # a cotangent ct is ct * gradient.
        vg = jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2)), compiler_options=FAST_COMPILE)

        def f_vjp(*args):
            value, grad = vg(*args)
            return value, lambda ct: tuple(ct * g for g in grad)

        # Strongly typed: the differences' shifted points run the same program (weakly typed
        # scalars, as jnp.log(0.05) gives, would compile it again for them).
        x = tuple(jnp.asarray(np.log(v), jnp.float64) for v in (0.05, 1.0, 1.0))
        check_vjp(lambda *a: vg(*a)[0], f_vjp, x, eps=1e-5, atol=1e-5, rtol=1e-3)
        g = vg(*x)[1]
        assert all(float(abs(v)) > 1e-6 for v in g[1:])  # the loss does see mu and eta


@pytest.mark.slow
def test_loss_is_zero_at_the_truth_and_grows_away_from_it():
    rgb, depth, K, cfg, pose = _scene(np.float32)
    truth = pipeline.default_params(1e-3, mu=0.9, eta=1.1)
    render = jax.jit(pipeline.compensate, static_argnums=1, compiler_options=FAST_COMPILE)
    targets = np.asarray(render(truth, cfg, rgb, depth, K, pose, _plan(jnp.float32)).images)
    sample = _sample(np.float32, targets)
    lw = jnp.asarray([1.0, 0.0, 0.0])
    loss = jax.jit(losses.future_frame_loss, static_argnums=1, compiler_options=FAST_COMPILE)
    values = []
    for mu in (0.9, 1.0, 1.2):
        p = pipeline.default_params(1e-3, mu=mu, eta=1.1)
        p["dynamics"] = jax.tree.map(lambda x: x[None], p["dynamics"])
        values.append(float(loss(p, cfg, sample, lw)[0]))
    assert values[0] < 1e-4 < values[1] < values[2]


def test_select_group_indexes_per_group_leaves_only():
    p = {"log_gamma": jnp.asarray(0.5), "depth": None,
         "dynamics": {"log_mu": jnp.asarray([0.1, 0.2]), "log_eta": jnp.asarray([0.3, 0.4])}}
    q = losses.select_group(p, jnp.int32(1))
    assert float(q["dynamics"]["log_mu"]) == pytest.approx(0.2)
    assert float(q["dynamics"]["log_eta"]) == pytest.approx(0.4)
    assert float(q["log_gamma"]) == pytest.approx(0.5)


def test_photometric_loss_pyramid_sees_a_shift_that_level_0_does_not():
    # A sharp stripe moved by 3 px: at full resolution the error saturates (no overlap),
    # the 4x4 block means still overlap, so the coarse loss grows with the shift: the
    # gradient reaches further.
    img = np.zeros((32, 32, 3), np.float32)
    img[:, 12:14] = 1.0
    cov = np.ones((32, 32), bool)
    shifts = [np.roll(img, s, axis=1) for s in (2, 3)]
    fine = [float(losses.photometric_loss(x, img, cov, jnp.asarray([1.0, 0, 0]))[0])
            for x in shifts]
    coarse = [float(losses.photometric_loss(x, img, cov, jnp.asarray([0, 0, 1.0]))[0])
              for x in shifts]
    assert fine[1] == pytest.approx(fine[0], rel=1e-3)
    assert coarse[1] > coarse[0] * 1.05
    zero = losses.photometric_loss(img, img, cov, jnp.asarray([0.5, 0.5]))[0]
    assert float(zero) == pytest.approx(0.0, abs=1e-7)


def test_level_weights_schedule():
    np.testing.assert_allclose(losses.level_weights(0.0, 4), [0, 0, 0, 1])
    np.testing.assert_allclose(losses.level_weights(0.7, 4), [1, 0, 0, 0])
    mid = losses.level_weights(0.3, 4)
    assert mid.sum() == pytest.approx(1.0) and np.count_nonzero(mid) <= 2
    np.testing.assert_allclose(losses.level_weights(0.3, 1), [1])


# ------------------------------------------------------------------------------- dynamics.json
class _Meta:
    def __init__(self, name="s", stage="middle", terrain=None):
        self.name, self.stage, self.terrain = name, stage, terrain


def _dyn(**groups):
    g = {k: gains.GroupDynamics(*v) for k, v in groups.items()}
    return gains.Dynamics(g, "terrain", {"steps": 3})


def test_dynamics_json_round_trip_and_groups(tmp_path):
    d = _dyn(soy=(0.8, 0.6, 2e-5, 0.01, 10, ("a", "b")), default=(0.9, 0.7))
    path = gains.write_dynamics(tmp_path / "dynamics.json", d)
    obj = json.loads(path.read_text())
    assert obj["format"] == "jaxcomp-dynamics/1"
    assert set(obj["groups"]["soy"]) == {"mu", "eta", "gamma", "loss", "steps", "sequences"}
    assert obj["config"]["group_by"] == "terrain"
    back = gains.load_dynamics(tmp_path)  # a workdir holding one works too
    assert back.groups["soy"] == d.groups["soy"]
    assert back.for_sequence(_Meta(terrain="soy"))[0] == "soy"
    assert back.for_sequence(_Meta(terrain="corn")) == ("default", back.groups["default"])
    assert back.for_sequence(_Meta())[0] == "default"
    from jaxcomp.graph import GraphSpec, resolve_gains

    used = resolve_gains(GraphSpec(), back, _Meta(terrain="soy"))
    assert (used["group"], used["mu"], used["eta"]) == ("soy", 0.8, 0.6)
    assert used["gamma_from"] == "dynamics" and used["gamma"] == pytest.approx(2e-5)
    used = resolve_gains(GraphSpec(gamma=1e-4), back, _Meta(terrain="soy"))  # given wins
    assert used["gamma_from"] == "given" and used["gamma"] == pytest.approx(1e-4)
    with pytest.warns(DeprecationWarning, match="jaxcomp.graph.build"):  # the old path
        from jaxcomp import dynamics

        params, old = dynamics.params_for(back, _Meta(terrain="soy"))
    np.testing.assert_allclose(pipeline.slip_gains(params), (0.8, 0.6), rtol=1e-6)
    assert old == {k: v for k, v in resolve_gains(GraphSpec(), back, _Meta(terrain="soy"))
                   .items() if k != "file"}
    back.check_matches([_Meta(terrain="soy")])
    with pytest.raises(ConfigError, match="no group matches"):
        back.check_matches([_Meta(terrain="corn"), _Meta()])


def test_dynamics_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "dynamics.json"
    gains.write_dynamics(path, _dyn(default=(0.9, 0.7)))
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        gains.write_dynamics(path, _dyn(default=(0.5, 0.5)))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["dynamics.json"]  # no temp file left


@pytest.mark.parametrize("obj, match", [
    ({"format": "jaxcomp-depth/1"}, "not a jaxcomp-dynamics/1 file"),
    ({"format": "jaxcomp-dynamics/1", "groups": {}}, "'default' group"),
    ({"format": "jaxcomp-dynamics/1", "groups": {"default": {"mu": 0.0, "eta": 1.0}}},
     r"groups.default.mu must be a finite number > 0"),
    ({"format": "jaxcomp-dynamics/1", "groups": {"default": {"mu": 1.0, "eta": -2}}},
     r"groups.default.eta must be"),
    ({"format": "jaxcomp-dynamics/1",
      "groups": {"default": {"mu": 1.0, "eta": 1.0, "gamma": 0}}}, "gamma must be"),
    ({"format": "jaxcomp-dynamics/1", "groups": {"default": {"mu": 1.0, "eta": 1.0}},
      "config": {"group_by": "weather"}}, "group_by must be one of"),
])
def test_bad_dynamics_json_is_one_line(tmp_path, obj, match):
    path = tmp_path / "d.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(ConfigError, match=match) as e:
        gains.load_dynamics(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)


def test_missing_and_invalid_json(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        gains.load_dynamics(tmp_path / "nope.json")
    (tmp_path / "x.json").write_text("{")
    with pytest.raises(ConfigError, match="invalid JSON"):
        gains.load_dynamics(tmp_path / "x.json")


# ------------------------------------------------------------------------ train dynamics
TRUE_MU, TRUE_ETA = 0.75, 0.7


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    """Two small synthetic drives with known gains: one turning (pins eta), one straight."""
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    root = tmp_path_factory.mktemp("drives")
    for seed, turning in ((1, True), (2, False)):
        generate_sequence(SynthConfig(stage="middle", width=160, height=90, n_frames=28,
                                      mu=TRUE_MU, eta=TRUE_ETA, seed=seed, turning=turning,
                                      terrain="loam"), root / f"s{seed}", progress=False)
    return root


def _config(drives, **kw):
    from jaxcomp.tasks.dynamics import DynamicsTrainConfig

    base = dict(data=(str(drives),), delays=(2, 5), steps=40, batch=4, levels=1, lr=0.06,
                ckpt_every=20, log_every=5)
    base.update(kw)
    return DynamicsTrainConfig(**base)


# The photometric fit of test_train_dynamics_recovers_mu_eta: 100 steps of 4 rows at lr 0.04.
# The optimum on these drives is the truth (to ~1%); what the step count buys is averaging out
# the batches. Adam moves log mu, log eta by about lr per step whatever the gradient's size, its
# momentum carries them past the truth on the way down from 1, and 4-row batches disagree by a
# few percent: 40 steps at lr 0.06 ended 5% and 8% low, 128x72 frames up to 10% off. 100 steps
# at lr 0.04 ended within 1.2% of both gains for batch seeds 0, 1 and 2.
FIT_STEPS, FIT_LR = 100, 0.04


@pytest.mark.slow
def test_train_dynamics_recovers_mu_eta(drives, tmp_path, capsys):
    # Learns a trivial task, through the command line: from mu = eta = 1 the photometric fit
    # (no pose supervision) recovers both gains of the drives to within 5%.
    from jaxcomp.cli import main

    out = tmp_path / "run"
    assert main(["train", "dynamics", "--data", str(drives), "--out", str(out), "--delays", "2",
                 "5", "--steps", str(FIT_STEPS), "--batch", "4", "--lr", str(FIT_LR),
                 "--ckpt-every", "50", "--log-every", "5", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "wrote dynamics.json" in printed and "loam: mu=" in printed
    d = gains.load_dynamics(out / "dynamics.json")
    assert set(d.groups) == {"loam", "default"} and d.group_by == "terrain"
    g = d.groups["loam"]
    assert abs(g.mu / TRUE_MU - 1) < 0.05, g
    assert abs(g.eta / TRUE_ETA - 1) < 0.05, g
    # The sequences by their folders (issue 26), not sequence.json's names.
    assert g.steps == FIT_STEPS and g.gamma is None and sorted(g.sequences) == [
        str(drives / "s1"), str(drives / "s2")]
    assert d.groups["default"].mu == g.mu  # one group holds every sequence: it is the default
    assert (out / "dynamics.png").stat().st_size > 1000
    logged = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged] == list(range(5, FIT_STEPS + 1, 5))
    assert {"mu/loam", "eta/loam", "gamma", "loss", "photo"} <= set(logged[0])


def test_per_group_parameters_have_one_entry_per_group(drives):
    from jaxcomp.tasks import dynamics as task

    cfg = _config(drives, group_by="sequence", learn=("mu", "eta", "gamma"),
                  per_group=("gamma",))
    samples = task.prepare_samples(cfg, progress=False)
    assert samples.groups == ["synth-middle-s1", "synth-middle-s2", "default"]
    assert [len(p) for p in samples.pools[:2]] == [len(samples.pools[2]) // 2] * 2
    assert samples.turn[0] > task.ETA_MIN_TURN_RAD > samples.turn[1]  # s1 turns, s2 does not
    start = task.fit_graph(cfg, samples.height, samples.width)
    assert start.provenance["gamma_from"] == "given" and start.config.hole_fill == "none"
    p = task._init_params(cfg, len(samples.groups), start.params)
    assert p["log_gamma"].shape == (3,) and p["dynamics"]["log_mu"].shape == (3,)
    idx, gids = task._batch_rows(samples, step=4, batch=6, seed=0)
    assert sorted(gids.tolist()) == [0, 0, 1, 1, 2, 2]  # round robin over the groups
    for i, g in zip(idx, gids, strict=True):
        assert i in samples.pools[g]
    with pytest.raises(ConfigError, match="per_group gamma needs gamma in learn"):
        _config(drives, per_group=("gamma",))


def _compilation_cache(path):
    """A persistent compilation cache in ``path`` for the block: every train_dynamics call jits
    a new closure of the same step (and final loss), which it then loads instead of compiling
    again."""
    return persistent_compilation_cache(path, 0.0)


def _pose_config(drives):
    # 60 steps at lr 0.1 end within 1% of both gains on these drives (150 at 0.05: within 0.6%).
    return _config(drives, fit="poses", steps=60, lr=0.1, group_by="stage")


@pytest.fixture(scope="module")
def pose_fit(drives, tmp_path_factory):
    """(workdir, compilation cache) of an uninterrupted ``fit="poses"`` run of
    :func:`_pose_config`: the reference fit, and the resume test's uninterrupted run."""
    from jaxcomp.tasks.dynamics import train_dynamics

    root = tmp_path_factory.mktemp("pose_fit")
    with _compilation_cache(root / "xla"):
        train_dynamics(_pose_config(drives), root / "whole", progress=False)
    return root / "whole", root / "xla"


def test_killed_fit_resumes_with_the_same_command(drives, pose_fit, tmp_path, monkeypatch):
    # KeyboardInterrupt while the batch of step 28 is drawn (after the step-20 checkpoint and
    # the interrupt's own save): the same call resumes and ends where an uninterrupted run
    # does, each step logged once. The pose fit runs the same loop without rendering.
    from jaxcomp.tasks import dynamics as task

    whole_dir, cache = pose_fit
    cfg = _pose_config(drives)
    whole = gains.load_dynamics(whole_dir).groups["middle"]
    killed = tmp_path / "killed"
    real = task.make_batch
    calls = {"n": 0}

    def dying(*a, **k):
        calls["n"] += 1
        if calls["n"] == 28:
            raise KeyboardInterrupt
        return real(*a, **k)

    with _compilation_cache(cache):
        monkeypatch.setattr(task, "make_batch", dying)
        with pytest.raises(KeyboardInterrupt):
            task.train_dynamics(cfg, killed, progress=False)
        assert not (killed / "dynamics.json").exists()
        monkeypatch.setattr(task, "make_batch", real)
        task.train_dynamics(cfg, killed, progress=False)
    again = gains.load_dynamics(killed).groups["middle"]
    assert again.mu == pytest.approx(whole.mu, rel=1e-5)
    assert again.eta == pytest.approx(whole.eta, rel=1e-5)
    rows = [json.loads(x)["step"] for x in (killed / "metrics.jsonl").read_text().splitlines()]
    assert rows == list(range(5, 61, 5))


def test_fit_poses_reference_recovers_gains(pose_fit):
    g = gains.load_dynamics(pose_fit[0]).groups["middle"]
    assert g.mu == pytest.approx(TRUE_MU, rel=0.05) and g.eta == pytest.approx(TRUE_ETA,
                                                                               rel=0.05)


def test_bad_training_input_is_one_line(drives, tmp_path):
    from jaxcomp.tasks.dynamics import train_dynamics
    from tests.helpers.sequences import write_sequence

    # Neither commands.csv nor v, omega in frames.csv: refused with the frame named.
    bare, _ = write_sequence(tmp_path / "bare", n=8, commands=False)
    rows = (bare / "frames.csv").read_text().splitlines()
    (bare / "frames.csv").write_text("\n".join(
        [rows[0]] + [",".join(r.split(",")[:-2] + ["", ""]) for r in rows[1:]]) + "\n")
    with pytest.raises(SequenceError, match=r"frame 0: v '' is not a number") as e:
        train_dynamics(_config(bare, delays=(1,)), tmp_path / "o1", progress=False)
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="learning depth needs --depth"):
        _config(drives, learn=("mu", "depth"))
    with pytest.raises(ConfigError, match="fit 'poses' learns mu and eta only"):
        _config(drives, fit="poses", learn=("mu", "gamma"))
    with pytest.raises(SequenceError, match="too short"):
        train_dynamics(_config(drives, delays=(40,)), tmp_path / "o2", progress=False)


def test_cli_refuses_unknown_learnable(capsys, tmp_path):
    from jaxcomp.cli import main

    with pytest.raises(SystemExit) as e:
        main(["train", "dynamics", "--data", str(tmp_path), "--learn", "mu,zeta",
              "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "unknown name(s) zeta" in err and len(err.splitlines()) == 1


@pytest.mark.slow
def test_learn_depth_end_to_end_gives_the_network_gradients(drives, tmp_path):
    # --learn mu,eta,gamma,depth: the depth network's weights get gradients from the same
    # future-frame loss as the gains (and only then: frozen, they get none).
    from jaxcomp.models.depth import init_depth_params
    from jaxcomp.tasks import dynamics as task
    from tests.helpers.training import TINY

    params0 = init_depth_params(TINY, 0)
    cfg = _config(drives, learn=("mu", "eta", "gamma", "depth"), depth="net", delays=(3,),
                  stride=12, size=(48, 27))
    samples = task.prepare_samples(_config(drives, delays=(3,), stride=12, size=(48, 27)),
                                   progress=False)
    start = task.fit_graph(cfg, samples.height, samples.width, TINY, params0)
    pcfg = start.config
    params = task._init_params(cfg, len(samples.groups), start.params)
    batch = task.make_batch(samples, samples.pools[0][:1], np.zeros(1, np.int32),
                            np.ones(1, np.float32))
    loss_fn = task.make_loss(cfg, pcfg, samples.groups)
    g = jax.jit(jax.grad(lambda p, b: loss_fn(p, b, None)[0]),
                compiler_options=FAST_COMPILE)(params, batch)
    assert max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(g["depth"])) > 0
    assert float(jnp.abs(g["log_gamma"])) > 0
    # Frozen (learn mu, eta): the same loss's gradient in the depth weights is exactly zero.
    # (Taken in them alone: the stopped gradient leaves nothing to compute, or compile.)
    frozen = task.make_loss(dataclasses.replace(cfg, learn=("mu", "eta")), pcfg, samples.groups)
    g = jax.jit(jax.grad(lambda d, p, b: frozen({**p, "depth": d}, b, None)[0]))(
        params["depth"], params, batch)
    assert max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(g)) == 0.0


def test_a_depth_checkpoint_that_records_its_step_loads_by_its_layout(tmp_path):
    # What a --learn ...,depth run writes as WORKDIR/depth: params/ plus a config that records
    # the step. The layout, not the step, makes it a converted checkpoint; the dynamics
    # workdir beside it is not a depth model.
    from jaxcomp.checkpoint import save_checkpoint
    from jaxcomp.models.depth import init_depth_params, load_depth_model
    from tests.helpers.training import TINY

    params0 = init_depth_params(TINY, 0)
    save_checkpoint(tmp_path / "depth", params0, {"kind": "depth", "model": TINY.to_dict(),
                                                  "source": {}, "step": 3})
    (tmp_path / "config.json").write_text(json.dumps({"kind": "dynamics"}))
    from jaxcomp.errors import CheckpointError

    tuned, cfg = load_depth_model(tmp_path / "depth")
    assert cfg == TINY and set(tuned) == {"encoder", "head"}
    with pytest.raises(CheckpointError):
        load_depth_model(tmp_path)
