"""Every long-running command, interrupted at named moments, ends the same way.

Each case runs the console script in a subprocess (``python -m jaxcomp.cli``, the handlers of
:mod:`jaxcomp.interrupts` installed) with ``JAXCOMP_TEST_SIGNAL_AT`` naming the moment, so
that the signal arrives there deterministically, not after a timer: during compilation
(``compile``), during work (``work``, the second unit), during a checkpoint save
(``checkpoint``), during a writer's construction (``writer``) and while outputs are finalised
(``finalise``). Each asserts exit 130 (143 for SIGTERM), ``jaxcomp: interrupted`` as the last
line and no traceback, and that nothing complete-looking is left: no result file under its
final name unless it says it is incomplete, no ``.partial`` leftovers, a resumable training
directory. The fast cases run in the fast subset; the rest are ``slow``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from jaxcomp.interrupts import TEST_ENV

W, H = 32, 24


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> Path:
    """Two tiny synthetic drives (32x24, 12 frames), one of them turning."""
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    root = tmp_path_factory.mktemp("drives")
    for stage, seed, turning in (("early", 1, False), ("middle", 2, True)):
        generate_sequence(SynthConfig(stage=stage, width=W, height=H, n_frames=12, seed=seed,
                                      turning=turning), root / stage, progress=False)
    return root


@pytest.fixture(scope="module")
def bag(drives, tmp_path_factory) -> Path:
    """The turning drive as a ROS 1 bag (the input of ``extract``)."""
    from jaxcomp.cli import main

    out = tmp_path_factory.mktemp("bag") / "drive.bag"
    assert main(["bag", str(drives / "middle"), "--out", str(out)]) == 0
    return out


def _run(argv: list[str], at: str, cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, TEST_ENV: at, "JAXCOMP_PROGRESS_S": "0"}
    return subprocess.run([sys.executable, "-m", "jaxcomp.cli", *argv], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _ended_cleanly(r: subprocess.CompletedProcess, status: int = 130) -> None:
    assert r.returncode == status, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr and "terminate called" not in r.stderr, r.stderr[-3000:]
    assert r.stderr.strip().splitlines()[-1] == "jaxcomp: interrupted", r.stderr[-2000:]


def _no_partials(root: Path) -> None:
    left = [p for p in root.rglob("*") if ".partial" in p.name]
    assert not left, left


def _incomplete_or_absent(path: Path) -> None:
    if path.exists():
        record = json.loads(path.read_text())
        assert record.get("complete") is False, (path, record.get("complete"))


def _not_a_sequence(path: Path) -> None:
    """A half-written sequence folder must not pass for a sequence."""
    if not path.exists():
        return
    from jaxcomp.cli import main

    assert main(["check", str(path)]) != 0, f"{path} looks like a complete sequence"


# The checks of what each command left (see CASES).
def _eval(out: Path):
    _incomplete_or_absent(out / "r.json")
    assert not (out / "report").exists() or not (out / "report" / "index.html").exists()


def _bench(out: Path):
    assert not (out / "b.json").exists()


def _train(out: Path):
    assert not (out / "run" / "dynamics.json").exists()  # train dynamics' result
    config = out / "run" / "config.json"
    if config.exists():  # train inpaint's result: config.json's pipeline step, set at the end
        assert json.loads(config.read_text()).get("pipeline", {}).get("step") is None
    _no_partials(out)


def _replay(out: Path):
    _incomplete_or_absent(out / "run" / "stats.json")
    _no_partials(out)


def _demo(out: Path):
    _incomplete_or_absent(out / "run" / "stats.json")
    _incomplete_or_absent(out / "run" / "demo.json")
    _no_partials(out)


def _synth(out: Path):
    _not_a_sequence(out / "seq")
    _no_partials(out)


# command -> (its command line, DATA/BAG/OUT standing for the drives, the bag and the output
# folder; the check of what it left).
CASES = {
    "eval offline": (["eval", "offline", "--data", "DATA", "--delays", "1", "3", "--methods",
                      "last,ours", "--out", "OUT/r.json", "--report", "OUT/report"], _eval),
    "bench": (["bench", "--size", "32x24", "--repeats", "3", "--no-ground", "--out",
               "OUT/b.json"], _bench),
    "train dynamics": (["train", "dynamics", "--data", "DATA", "--out", "OUT/run", "--delays",
                        "2", "--steps", "6", "--batch", "2", "--ckpt-every", "2",
                        "--log-every", "1"], _train),
    "train inpaint": (["train", "inpaint", "--data", "DATA", "--out", "OUT/run", "--config",
                       "tiny", "--delays", "1", "--steps", "6", "--batch", "2", "--ckpt-every",
                       "2", "--log-every", "1"], _train),
    "replay": (["replay", "DATA/middle", "--out", "OUT/run"], _replay),
    "demo": (["demo", "--seconds", "1", "--size", "32x32", "--out", "OUT/run"], _demo),
    "synth": (["synth", "--stage", "early", "--frames", "6", "--size", f"{W}x{H}", "--out",
               "OUT/seq"], _synth),
    "extract": (["extract", "BAG", "--out", "OUT/seq", "--preset", "terrasentia"], _synth),
}

# Which moments each command has; the first of each is in the fast subset.
POINTS = {
    "eval offline": ["work:2", "compile"],
    "bench": ["work:2", "compile"],
    "train dynamics": ["work:3", "compile", "checkpoint:1", "work:23"],  # 20 samples load first
    "train inpaint": ["work:3", "checkpoint:1"],
    "replay": ["work:5", "compile", "writer", "finalise"],
    "demo": ["work:5", "writer", "finalise"],
    "synth": ["work:3"],
    "extract": ["work:3"],
}

PARAMS = [pytest.param(cmd, at, id=f"{cmd.replace(' ', '-')}@{at}",
                       marks=() if i == 0 else pytest.mark.slow)
          for cmd, points in POINTS.items() for i, at in enumerate(points)]


def _argv(cmd: str, drives: Path, bag: Path | None, out: Path) -> list[str]:
    words = CASES[cmd][0]
    return [w.replace("DATA", str(drives)).replace("OUT", str(out))
            .replace("BAG", str(bag) if bag else "BAG") for w in words]


@pytest.mark.parametrize("cmd, at", PARAMS)
def test_an_interrupt_ends_the_command_cleanly(cmd, at, drives, request, tmp_path):
    bag = request.getfixturevalue("bag") if cmd == "extract" else None
    out = tmp_path / "out"
    out.mkdir()
    r = _run(_argv(cmd, drives, bag, out), at, tmp_path)
    _ended_cleanly(r)
    CASES[cmd][1](out)


@pytest.mark.slow
def test_sigterm_exits_143(drives, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    r = _run(_argv("eval offline", drives, None, out), "work:2@TERM", tmp_path)
    _ended_cleanly(r, 128 + signal.SIGTERM)
    _eval(out)


@pytest.mark.slow
def test_an_interrupted_training_resumes_to_the_uninterrupted_result(drives, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    argv = _argv("train dynamics", drives, None, out)
    _ended_cleanly(_run(argv, "work:23", tmp_path))  # the 20 samples load, then step 3
    steps = sorted(int(p.name) for p in (out / "run" / "checkpoints").iterdir()
                   if p.name.isdigit())
    assert steps and steps[-1] == 3, steps  # the save on interrupt kept the last finished step
    again = _run(argv, "", tmp_path)
    assert again.returncode == 0, again.stderr[-2000:]
    assert (out / "run" / "dynamics.json").exists()


def test_a_second_signal_aborts_at_once_and_the_next_run_sweeps_up(drives, tmp_path):
    # The first signal comes inside the sequence writer's constructor, the second at the next
    # safe point, before the first is acted on: the process aborts there, leaving its
    # hidden .partial folder; the next run into the same place removes it.
    out = tmp_path / "out"
    out.mkdir()
    argv = _argv("synth", drives, None, out)
    r = _run(argv, "writer,work:1", tmp_path)
    assert r.returncode == 130 and r.stderr.strip().splitlines()[-1] == "jaxcomp: aborted"
    assert "Traceback" not in r.stderr
    _not_a_sequence(out / "seq")
    assert [p for p in out.iterdir() if ".partial" in p.name], list(out.iterdir())
    again = _run(argv, "", tmp_path)
    assert again.returncode == 0, again.stderr[-2000:]
    _no_partials(out)
    from jaxcomp.cli import main

    assert main(["check", str(out / "seq")]) == 0


def test_a_signal_during_the_final_rename_lets_the_run_finish(drives, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    r = _run(_argv("eval offline", drives, None, out), "finalise", tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "came after the work was complete" in r.stderr.strip().splitlines()[-1]
    assert json.loads((out / "r.json").read_text())["results"]
    _no_partials(out)


def test_every_loop_with_a_progress_bar_is_a_safe_point(drives, tmp_path):
    # A command without safe points of its own (check) stops at its bar's, also with
    # --no-progress (the bar is disabled, its steps still count).
    r = _run(["check", str(drives / "early"), str(drives / "middle"), "--no-progress"],
             "progress:2", tmp_path)
    _ended_cleanly(r)
    assert "valid" not in r.stdout
