"""Upper bounds where physics or memory sets them, and the memory estimate before allocating.

Each case would pass without the bound (the value was accepted, then died in an
``ArrayMemoryError`` traceback or ran on garbage); here it is refused in one line naming the
option or field and its domain, before any work.
"""

from __future__ import annotations

import json

import pytest

from jaxcomp import domains
from jaxcomp.cli import main
from jaxcomp.data.synth import SynthConfig, generate_sequence
from jaxcomp.errors import ConfigError


def _usage(argv, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


@pytest.mark.parametrize("opt, value, words", [
    ("--mu", "1e6", "--mu: must be a finite number in (0, 10], got 1e+06"),
    ("--eta", "11", "--eta: must be a finite number in (0, 10], got 11"),
    ("--rate", "1e-3", "--rate: must be a finite number in [0.01, 1000], got 0.001"),
    ("--rate", "5000", "--rate: must be a finite number in [0.01, 1000], got 5000"),
    ("--size", "100000x100000", "--size: width must be an integer in [2, 8192], got 100000"),
    ("--frames", "1000000", "--frames: must be an integer in [1, 100000], got 1000000"),
])
def test_synth_refuses_absurd_numbers(opt, value, words, tmp_path, capsys):
    err = _usage(["synth", "--stage", "middle", opt, value, "--out", str(tmp_path / "s")],
                 capsys)
    assert words in err
    assert not (tmp_path / "s").exists()


def test_library_configs_have_the_same_bounds():
    with pytest.raises(ConfigError, match=r"mu must be a finite number in \(0, 10\]"):
        SynthConfig(mu=1e30)
    with pytest.raises(ConfigError, match=r"width must be an integer in \[2, 8192\]"):
        SynthConfig(width=100_000)
    from jaxcomp.apps.bench import BenchConfig
    from jaxcomp.graph import GraphSpec

    with pytest.raises(ConfigError, match=r"sizes: each size must be two integers in \[8, 8192\]"):
        BenchConfig(sizes=((100_000, 100_000),))
    with pytest.raises(ConfigError, match=r"mu must be a finite number in \(0, 10\]"):
        GraphSpec(mu=1e30)


def test_eval_offline_refuses_a_huge_mu(tmp_path, capsys):
    err = _usage(["eval", "offline", "--data", str(tmp_path), "--poses", "kinematics",
                  "--mu", "1e30", "--out", str(tmp_path / "r.json")], capsys)
    assert "--mu: must be a finite number in (0, 10], got 1e+30" in err


def test_dynamics_file_with_a_huge_gain_is_refused(tmp_path):
    from jaxcomp.data.gains import load_dynamics

    path = tmp_path / "dynamics.json"
    group = {"mu": 1e30, "eta": 0.8, "gamma": None, "loss": None, "steps": 0, "sequences": []}
    path.write_text(json.dumps({"format": "jaxcomp-dynamics/1", "config": {},
                                "groups": {"default": group}}))
    with pytest.raises(ConfigError, match=r"groups\.default\.mu must be a finite number in "
                                          r"\(0, 10\].*got 1e\+30"):
        load_dynamics(path)


# ------------------------------------------------------------------------ the memory estimate
def test_format_bytes():
    assert domains.format_bytes(512) == "512 B"
    assert domains.format_bytes(3.2 * 2**20) == "3.2 MiB"
    assert domains.format_bytes(105 * 2**30) == "105 GiB"


def test_available_memory_is_known_here():
    avail = domains.available_memory()
    assert avail is None or avail > 2**20


def test_synth_long_drive_is_refused_before_it_allocates(tmp_path, capsys, monkeypatch):
    """``synth --frames 4 --rate 0.01`` is a 300 s drive: its world's path distances need
    tens of GiB. With 1 GiB available it is refused in one line naming the size, before any
    frame is rendered (without the estimate: an ArrayMemoryError, or minutes of swapping)."""
    monkeypatch.setattr(domains, "available_memory", lambda: 2**30)
    import jaxcomp.data.synth.writer as writer

    def no_render(*a, **k):
        raise AssertionError("rendered a frame: the refusal came too late")

    monkeypatch.setattr(writer, "render_view", no_render)
    rc = main(["synth", "--stage", "middle", "--frames", "4", "--rate", "0.01",
               "--size", "32x18", "--out", str(tmp_path / "s"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    (line,) = err.strip().splitlines()
    assert line.startswith("jaxcomp: error: the synthetic world along a ")
    assert "of memory, more than the 1 GiB available; shorten the drive" in line
    assert list(tmp_path.iterdir()) == []  # no partial folder either


def test_synth_huge_frame_is_refused_before_simulating(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(domains, "available_memory", lambda: 2**30)
    import jaxcomp.data.synth.writer as writer

    def no_sim(*a, **k):
        raise AssertionError("simulated the drive: the refusal came too late")

    monkeypatch.setattr(writer, "simulate_trajectory", no_sim)
    rc = main(["synth", "--stage", "middle", "--frames", "2", "--size", "8192x8192",
               "--supersample", "3", "--out", str(tmp_path / "s"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1
    (line,) = err.strip().splitlines()
    assert "rendering a 8192x8192 frame at supersample 3 needs about 180 GiB of memory" in line


def test_synth_within_memory_still_runs(tmp_path):
    out = generate_sequence(SynthConfig(width=32, height=18, n_frames=2), tmp_path / "s",
                            progress=False)
    assert (out / "sequence.json").is_file()


def test_bench_refuses_a_size_beyond_memory(capsys, monkeypatch):
    import jaxcomp.apps.bench as bench

    monkeypatch.setattr(domains, "available_memory", lambda: 2**30)

    def no_work(*a, **k):
        raise AssertionError("started benchmarking")

    monkeypatch.setattr(bench, "_bench_size", no_work)
    monkeypatch.setattr(bench, "load_graph_files", no_work)
    rc = main(["bench", "--size", "8192x8192", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    (line,) = err.strip().splitlines()
    assert "bench at 8192x8192 needs about 32 GiB of memory, more than the 1 GiB" in line
