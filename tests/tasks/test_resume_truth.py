"""Issue 26: a training run ends cleanly on an interrupt and resumes only what it is.

* ``fit`` saves the state of the step an interrupt lands after (not the previous periodic
  checkpoint), and an interrupt during a periodic save leaves that save readable, never
  repeated (no StepAlreadyExistsError);
* a workdir resumes only a run of the same settings, the data compared by content; the
  fields that may differ are recorded in config.json's history; ``--force-new`` starts again.
"""

from __future__ import annotations

import json
import shutil
import signal

import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp import interrupts
from jaxcomp.checkpoint import latest_step, load_checkpoint
from jaxcomp.cli import main
from jaxcomp.data import gains
from jaxcomp.tasks.depth import make_depth_optimizer
from jaxcomp.training import data_digests, fit, sequence_digest

# ----------------------------------------------------------------------- fit and interrupts


def _toy():
    params = {"encoder": {"w": jnp.ones((3,))}, "head": {"b": jnp.zeros(())}}

    def loss_fn(p, batch, rng):
        pred = batch["x"] @ p["encoder"]["w"] + p["head"]["b"]
        return jnp.mean((pred - batch["y"]) ** 2), {}

    def get_batch(step):
        r = np.random.default_rng(step)
        x = r.normal(size=(4, 3)).astype(np.float32)
        return {"x": x, "y": (x @ np.array([1.0, -2.0, 0.5]) + 0.3).astype(np.float32)}

    return params, loss_fn, get_batch


def _fit(workdir, steps, **kw):
    params, loss_fn, get_batch = _toy()
    return fit(workdir, init_params=params, tx=make_depth_optimizer(20, lr=0.05),
               loss_fn=loss_fn, get_batch=get_batch, steps=steps,
               config={"kind": "toy", "model": {"n": 3}, "train": {"steps": steps}},
               progress=False, **kw)


@pytest.fixture(params=["default", "installed"])
def signal_at(request, monkeypatch):
    """Sets the test hook for an in-process fit; "installed" also puts the console script's
    flag-setting handlers in place (restored afterwards)."""
    monkeypatch.setattr(interrupts, "_counts", {})
    # Recorded before install() sets it, so that monkeypatch's undo puts back False.
    monkeypatch.setattr(interrupts, "_installed", False)
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    if request.param == "installed":
        interrupts.install()

    def set_point(spec):
        monkeypatch.setenv(interrupts.TEST_ENV, spec)

    yield set_point
    for s, h in old.items():
        signal.signal(s, h)
    interrupts.clear()


def test_an_interrupt_after_step_k_keeps_checkpoint_k(tmp_path, signal_at):
    # The 3rd "work" safe point is right after step 3: the saved state is step 3's (the
    # periodic checkpoint is step 2's), alive, not donated; the resumed run ends where an
    # uninterrupted one does.
    signal_at("work:3")
    with pytest.raises(KeyboardInterrupt):
        _fit(tmp_path / "a", 10, ckpt_every=2)
    assert latest_step(tmp_path / "a") == 3
    cfg = json.loads((tmp_path / "a" / "config.json").read_text())
    assert [(h["event"], h["step"]) for h in cfg["history"]] == [("start", 0), ("interrupted", 3)]
    interrupts.clear()
    signal_at("")
    resumed, _ = _fit(tmp_path / "a", 10, ckpt_every=2)
    whole, _ = _fit(tmp_path / "b", 10, ckpt_every=2)
    np.testing.assert_allclose(resumed.params["encoder"]["w"], whole.params["encoder"]["w"],
                               rtol=1e-6)


def test_an_interrupt_during_a_periodic_save_finishes_it_once(tmp_path, signal_at):
    # SIGINT inside the step-2 save: the save completes (deferred), is not repeated by the
    # interrupt's own save (orbax would raise StepAlreadyExistsError), and reads back.
    signal_at("checkpoint:1")
    with pytest.raises(KeyboardInterrupt):
        _fit(tmp_path, 10, ckpt_every=2)
    assert latest_step(tmp_path) == 2
    params, cfg = load_checkpoint(tmp_path)
    assert cfg["step"] == 2 and params["encoder"]["w"].shape == (3,)


def test_an_interrupt_before_the_first_step_saves_nothing(tmp_path, signal_at):
    signal_at("compile")
    with pytest.raises(KeyboardInterrupt):
        _fit(tmp_path, 10, ckpt_every=2)
    # Default handling raises at once (nothing trained, nothing saved); the installed flag
    # lets the first step finish and stops at the safe point after it.
    assert latest_step(tmp_path) in (None, 1)


def test_steps_below_the_reached_step_are_refused(tmp_path):
    _fit(tmp_path, 4)
    with pytest.raises(Exception, match="at step 4, past --steps 2"):
        _fit(tmp_path, 2)


# ----------------------------------------------------------------- train dynamics, resumed
FAST = ["--fit", "poses", "--delays", "1", "2", "--batch", "2", "--ckpt-every", "2",
        "--log-every", "2", "--no-progress"]


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    """Three tiny synthetic drives A, B, C (32x24, 10 frames)."""
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    root = tmp_path_factory.mktemp("seqs")
    for name, seed in (("A", 1), ("B", 2), ("C", 3)):
        generate_sequence(SynthConfig(stage="middle", width=32, height=24, n_frames=10,
                                      seed=seed, turning=True, terrain="loam"),
                          root / name, progress=False)
    return root


def _train(seqs, out, *names, steps=4, extra=()):
    return main(["train", "dynamics", "--data", *(str(seqs / n) for n in names), "--out",
                 str(out), "--steps", str(steps), *FAST, *extra])


@pytest.fixture(scope="module")
def finished(seqs, tmp_path_factory):
    """A finished 4-step run over A B."""
    out = tmp_path_factory.mktemp("runs") / "ab"
    assert _train(seqs, out, "A", "B") == 0
    return out


@pytest.fixture
def run_dir(finished, tmp_path):
    out = tmp_path / "ab"
    shutil.copytree(finished, out)
    return out


def _files(out):
    return {n: (out / n).read_bytes() for n in ("config.json", "dynamics.json", "metrics.jsonl")}


def test_digest_reads_the_content(seqs, tmp_path):
    a = tmp_path / "A"
    shutil.copytree(seqs / "A", a)
    assert sequence_digest(a) == sequence_digest(seqs / "A")  # the path is not part of it
    assert data_digests([seqs / "A", seqs / "B"]) != data_digests([seqs / "B", seqs / "A"])
    png = sorted((a / "rgb").iterdir())[3]
    data = bytearray(png.read_bytes())
    data[-20] ^= 1  # same size; the mtime is put back: only the bytes differ
    st = png.stat()
    png.write_bytes(bytes(data))
    import os
    os.utime(png, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert sequence_digest(a) != sequence_digest(seqs / "A")


def test_dynamics_json_names_sequences_by_folder(finished, seqs):
    d = gains.load_dynamics(finished / "dynamics.json")
    assert d.groups["loam"].sequences == (str(seqs / "A"), str(seqs / "B"))


def test_other_data_on_a_finished_run_is_refused(seqs, run_dir, capsys):
    before = _files(run_dir)
    assert _train(seqs, run_dir, "A", "C") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "other settings: data (" in err[0], err
    assert str(seqs / "B") in err[0] and str(seqs / "C") in err[0] and "--force-new" in err[0]
    assert _files(run_dir) == before  # nothing rewritten: dynamics.json still says A B


def test_changed_sequence_content_is_refused(seqs, run_dir, tmp_path, capsys):
    # The same paths, other content (a sequence re-recorded in place).
    b2 = tmp_path / "data"
    shutil.copytree(seqs, b2)
    shutil.rmtree(b2 / "B")
    shutil.copytree(seqs / "C", b2 / "B")
    cfg = json.loads((run_dir / "config.json").read_text())
    cfg["train"]["data"] = [str(b2 / "A"), str(b2 / "B")]
    (run_dir / "config.json").write_text(json.dumps(cfg))
    assert _train(b2, run_dir, "A", "B") == 1
    assert "data (the sequences' content changed)" in capsys.readouterr().err


def test_another_lr_on_a_finished_run_is_refused(seqs, run_dir, capsys):
    before = _files(run_dir)
    assert _train(seqs, run_dir, "A", "B", extra=["--lr", "0.01"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lr (0.05 -> 0.01)" in err[0], err
    assert _files(run_dir) == before


def test_the_same_command_again_trains_nothing_and_rewrites_nothing(seqs, run_dir, capsys):
    config = (run_dir / "config.json").read_bytes()
    assert _train(seqs, run_dir, "A", "B") == 0
    assert "at step 4" in capsys.readouterr().out
    assert (run_dir / "config.json").read_bytes() == config


def test_a_larger_steps_resumes_and_is_recorded(seqs, run_dir):
    assert _train(seqs, run_dir, "A", "B", steps=6) == 0
    assert latest_step(run_dir) == 6
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["train"]["steps"] == 6
    last = cfg["history"][-1]
    assert last["event"] == "resume" and last["step"] == 4
    assert last["changed"] == {"steps": [4, 6]} and "--steps" in last["argv"]
    assert [h["event"] for h in cfg["history"]] == ["start", "resume"]
    assert gains.load_dynamics(run_dir / "dynamics.json").groups["loam"].steps == 6


def test_moved_data_of_the_same_content_resumes(seqs, run_dir, tmp_path):
    moved = tmp_path / "moved"
    for n in ("A", "B"):
        shutil.copytree(seqs / n, moved / n)
    assert _train(moved, run_dir, "A", "B", steps=6) == 0
    last = json.loads((run_dir / "config.json").read_text())["history"][-1]
    assert last["changed"]["data"] == [[str(seqs / "A"), str(seqs / "B")],
                                       [str(moved / "A"), str(moved / "B")]]


def test_force_new_starts_afresh(seqs, run_dir, capsys):
    assert _train(seqs, run_dir, "A", "C", extra=["--force-new"]) == 0
    assert "--force-new: removed the previous run" in capsys.readouterr().err
    cfg = json.loads((run_dir / "config.json").read_text())
    assert [h["event"] for h in cfg["history"]] == ["start"]
    assert cfg["train"]["data"] == [str(seqs / "A"), str(seqs / "C")]
    d = gains.load_dynamics(run_dir / "dynamics.json")
    assert d.groups["loam"].sequences == (str(seqs / "A"), str(seqs / "C"))
    rows = [json.loads(x)["step"] for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert rows == [2, 4]  # the new run's only


def test_an_old_dynamics_json_with_sequence_names_still_loads(tmp_path):
    path = tmp_path / "dynamics.json"
    gains.write_dynamics(path, gains.Dynamics(
        {"default": gains.GroupDynamics(mu=0.8, eta=0.9, gamma=None, loss=0.1, steps=4,
                                        sequences=("synth-middle-s1",))}, "terrain", {}))
    assert gains.load_dynamics(path).groups["default"].sequences == ("synth-middle-s1",)
