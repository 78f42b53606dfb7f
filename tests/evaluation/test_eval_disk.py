"""``eval offline`` on a full disk, an output that only looks writable, and --dynamics' line.

A full disk is an ``OSError(ENOSPC)`` injected into the writer functions; the run must end
with exit 1, one stderr line naming the path and the reason, no traceback, and no new file
under a final name (an earlier results.json and report stay as they were).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
from pathlib import Path

import pytest

from jaxcomp import evaluation
from jaxcomp.cli import main
from jaxcomp.data.synth import SynthConfig, generate_sequence

NOISE = ("MS-SSIM: ", "LPIPS disabled", "dynamics: ")


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    path = tmp_path_factory.mktemp("disk") / "good"
    generate_sequence(SynthConfig(stage="early", width=48, height=32, n_frames=8, seed=1), path,
                      progress=False)
    return path


@pytest.fixture(autouse=True)
def no_default_lpips(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXCOMP_LPIPS", str(tmp_path / "no-lpips.npz"))


def _snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            if p.is_file() else "dir" for p in sorted(root.rglob("*"))}


def _earlier_run(tmp_path):
    out, report = tmp_path / "r.json", tmp_path / "rep"
    report.mkdir()
    out.write_text('{"old": true}\n')
    (report / "table.md").write_text("old table\n")
    return out, report


def _argv(seq, out, *extra):
    return ["eval", "offline", "--data", str(seq), "--methods", "last", "--delays", "1",
            "--stride", "4", "--out", str(out), "--no-progress", *extra]


def _one_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(NOISE)]
    assert len(lines) == 1, err
    return lines[0]


def _full_disk(real, nth: int = 1, match: str = ""):
    """``real`` that raises OSError(ENOSPC) on its ``nth`` call whose path holds ``match``."""
    calls = []

    def write(path, *a, **k):
        if match in os.fspath(path):
            calls.append(path)
            if len(calls) == nth:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fspath(path))
        return real(path, *a, **k)

    return write


def test_full_disk_in_the_report_leaves_the_earlier_outputs(seq, tmp_path, capsys,
                                                            monkeypatch):
    out, report = _earlier_run(tmp_path)
    before = _snapshot(tmp_path)
    monkeypatch.setattr(evaluation.report, "atomic_write_bytes",
                        _full_disk(evaluation.report.atomic_write_bytes, nth=2))
    assert main(_argv(seq, out, "--report", str(report))) == 1
    line = _one_error(capsys)
    assert line.startswith("jaxcomp: error: ") and "No space left on device" in line
    assert _snapshot(tmp_path) == before  # no new results.json, no partial folder or file


def test_full_disk_in_results_json_leaves_the_earlier_outputs(seq, tmp_path, capsys,
                                                              monkeypatch):
    """results.json is written (hidden) before the report replaces the earlier one: a disk
    that is full for it leaves the earlier report too, not a new report beside old results."""
    import jaxcomp._io as io

    out, report = _earlier_run(tmp_path)
    before = _snapshot(tmp_path)
    monkeypatch.setattr(io, "atomic_write_bytes", _full_disk(io.atomic_write_bytes,
                                                             match="r.json"))
    assert main(_argv(seq, out, "--report", str(report))) == 1
    line = _one_error(capsys)
    assert "r.json" in line and "No space left on device" in line
    assert _snapshot(tmp_path) == before


def test_out_that_only_looks_writable_is_refused_before_work(seq, tmp_path, capsys,
                                                            monkeypatch):
    """As root, ``os.access`` says yes for /proc; the probe creates a file and fails."""
    import jaxcomp.evaluation.protocol as protocol

    def boom(*a, **k):
        raise AssertionError("scored a frame: the refusal came after work started")

    monkeypatch.setattr(protocol, "run_methods", boom)
    monkeypatch.setattr(os, "access", lambda *a, **k: True)  # what root sees
    assert main(_argv(seq, "/proc/r.json")) == 1
    line = _one_error(capsys)
    assert line.startswith("jaxcomp: error: /proc/r.json: --out cannot be written (/proc: ")


def test_dynamics_run_prints_its_gains(seq, tmp_path, capsys):
    dyn = tmp_path / "dynamics.json"
    group = {"mu": 0.9, "eta": 0.8, "gamma": None, "loss": None, "steps": 0,
             "sequences": []}
    dyn.write_text(json.dumps({"format": "jaxcomp-dynamics/1", "config": {},
                               "groups": {"default": group}}))
    assert main(_argv(seq, tmp_path / "r.json", "--poses", "kinematics", "--dynamics",
                      str(dyn))) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("dynamics: ")]
    assert lines == ["dynamics: synth-early-s1: group default, mu 0.9, eta 0.8"], err
