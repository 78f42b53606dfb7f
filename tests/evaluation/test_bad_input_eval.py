"""Every bad input of ``eval offline`` and ``eval depth`` is refused before work, in one line.

Each case runs the command in-process and checks: the exit status (2 usage, 1 bad data or
path), exactly one error line on stderr naming the option or file (warnings aside), no
traceback, that the heavy work never started (the per-frame functions are replaced by ones that
fail the test), and that the outputs are absent or unchanged.
"""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from jaxcomp import evaluation
from jaxcomp.cli import main
from jaxcomp.data.synth import SynthConfig, generate_sequence
from jaxcomp.errors import JaxcompError, SequenceError

# Lines that may come with an error on stderr without being one.
NOISE = ("MS-SSIM: ", "LPIPS disabled")


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    """good (8 frames), short (3 frames), nodepth (no depth images), hdr (header-only
    commands.csv), badimg (frame 5's image corrupt), each 48x32."""
    root = tmp_path_factory.mktemp("bad_eval")
    good = root / "good"
    generate_sequence(SynthConfig(stage="early", width=48, height=32, n_frames=8, seed=1), good,
                      progress=False)
    generate_sequence(SynthConfig(stage="middle", width=48, height=32, n_frames=3, seed=2),
                      root / "short", progress=False)
    nodepth = root / "nodepth"
    shutil.copytree(good, nodepth)
    rows = list(csv.reader((nodepth / "frames.csv").open()))
    for r in rows[1:]:
        r[3] = ""
    with (nodepth / "frames.csv").open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    shutil.rmtree(nodepth / "depth")
    shutil.copytree(good, root / "hdr")
    (root / "hdr" / "commands.csv").write_text("timestamp,v,omega\n")
    shutil.copytree(good, root / "badimg")
    (root / "badimg" / "rgb" / "000005.png").write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    (root / "file.txt").write_text("a file\n")
    return root


@pytest.fixture(autouse=True)
def no_default_lpips(tmp_path, monkeypatch):
    # The user's ~/.cache/jaxcomp/lpips_alex.npz must not change what these runs do.
    monkeypatch.setenv("JAXCOMP_LPIPS", str(tmp_path / "no-lpips.npz"))


def _forbid(monkeypatch, *targets):
    """Replaces each "module:attr" with a function that fails the test when called."""
    import importlib

    for target in targets:
        mod, attr = target.split(":")

        def boom(*a, _t=target, **k):
            raise AssertionError(f"{_t} ran: the refusal came after work started")

        monkeypatch.setattr(importlib.import_module(mod), attr, boom)


# The per-frame work of each command, and what a usage or path error must not reach.
OFFLINE_WORK = ("jaxcomp.evaluation.protocol:run_methods", "jaxcomp.pipeline:compensate",
                "jaxcomp.baselines:crop_and_scale")
DEPTH_WORK = ("jaxcomp.models.depth:predict_depth",)
LOADING = ("jaxcomp.data:load_sequence", "jaxcomp.models.depth:load_depth_model")


def _snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            if p.is_file() else "dir" for p in sorted(root.rglob("*"))}


def _refused(argv, capsys, code: int, *names: str) -> str:
    """Runs ``jaxcomp ARGV``; asserts exit ``code`` and one error line holding ``names``."""
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's usage errors
        rc = e.code
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(NOISE)]
    assert rc == code, err
    assert len(lines) == 1, err
    for n in names:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _offline(seqs, tmp_path, *extra, data=("good",)):
    return ["eval", "offline", "--data", *(str(seqs / d) for d in data), "--out",
            str(tmp_path / "r.json"), "--no-progress", *extra]


# ------------------------------------------------------------------ numeric options, exit 2
BAD_NUMBERS = {
    "--delays": ["0", "-1", "nan", "inf", "x", "2.5"],
    "--stride": ["0", "-3", "nan", "x", "1.5"],
    "--seed": ["-1", "nan", "x"],
    "--mu": ["0", "-1", "nan", "inf", "x"],
    "--eta": ["0", "-0.5", "nan", "-inf", "x"],
    "--gamma": ["0", "-1e-5", "nan", "inf", "x"],
    "--footprint": ["0", "-0.7", "nan", "inf", "x"],
    "--cs-zref": ["0", "-1.5", "nan", "inf", "x"],
    "--ms-ssim-scales": ["0", "6", "-1", "nan", "x"],
    "--grid-frames": ["-1", "nan", "x", "0.5"],
    "--odom-lead": ["-1", "nan", "x", "1.5"],
    "--attitude-tau": ["0", "-0.1", "nan", "inf", "x"],
}
OFFLINE_CASES = [(opt, v) for opt, vals in BAD_NUMBERS.items() for v in vals] + [
    ("--methods", "magic"), ("--methods", "last,last"), ("--methods", ","),
    ("--poses", "odometry"), ("--ground", "sky"), ("--radius", "big"), ("--sky", "blue"),
    ("--interior", "all"), ("--attitude", "spin"),
]


@pytest.mark.parametrize("opt, value", OFFLINE_CASES)
def test_offline_bad_value_is_a_usage_error(seqs, tmp_path, capsys, monkeypatch, opt, value):
    _forbid(monkeypatch, *LOADING, *OFFLINE_WORK)
    argv = _offline(seqs, tmp_path, f"{opt}={value}")
    line = _refused(argv, capsys, 2, f"jaxcomp eval offline: error: argument {opt}:")
    assert "--help" in line
    assert not (tmp_path / "r.json").exists()


DEPTH_CASES = [("--delays", v) for v in ("0", "-1", "nan", "inf", "x", "2.5")] + [
    ("--delay", v) for v in ("0", "nan", "x")] + [
    ("--stride", v) for v in ("0", "-1", "nan", "x")]


@pytest.mark.parametrize("opt, value", DEPTH_CASES)
def test_depth_bad_value_is_a_usage_error(seqs, tmp_path, capsys, monkeypatch, opt, value):
    _forbid(monkeypatch, *LOADING, *DEPTH_WORK)
    argv = ["eval", "depth", "--data", str(seqs / "good"), "--ckpt", str(tmp_path / "ck"),
            "--out", str(tmp_path / "r.json"), "--no-progress", f"{opt}={value}"]
    _refused(argv, capsys, 2, f"jaxcomp eval depth: error: argument {opt}:")
    assert not (tmp_path / "r.json").exists()


def test_depth_takes_one_delay_and_the_old_spelling(seqs, tmp_path, capsys, monkeypatch):
    _forbid(monkeypatch, *LOADING, *DEPTH_WORK)
    base = ["eval", "depth", "--data", str(seqs / "good"), "--ckpt", str(tmp_path / "ck")]
    _refused([*base, "--delays", "1", "5"], capsys, 2, "argument --delays",
             "Table I takes one delay, got 2")
    from jaxcomp.cli import build_parser

    for argv in ([*base, "--delays", "3"], [*base, "--delay", "3"]):
        assert build_parser(argv).parse_args(argv).delay == 3
    assert build_parser(base).parse_args(base).delay == 5
    with pytest.raises(SystemExit):
        main(["eval", "depth", "--help"])
    text = capsys.readouterr().out
    assert "--delays K" in text and "--delay K still works" in text
    assert "--delay DELAY" not in text  # the alias is hidden


# ------------------------------------------------------------------------- paths, exit 1/2
@pytest.mark.parametrize("case", ["out_dir", "out_under_file", "out_suffix", "report_file",
                                  "report_foreign", "report_is_out"])
def test_offline_bad_output_is_refused_before_loading(seqs, tmp_path, capsys, monkeypatch,
                                                      case):
    _forbid(monkeypatch, *LOADING, *OFFLINE_WORK)
    work = tmp_path / "w"
    work.mkdir()
    (work / "dir.json").mkdir()
    (work / "old.json").write_text('{"old": 1}\n')
    (work / "rep.txt").write_text("not a folder\n")
    (work / "mine").mkdir()
    (work / "mine" / "notes.txt").write_text("keep me\n")
    before = _snapshot(work)
    out, report, code, names = str(work / "old.json"), None, 1, ()
    if case == "out_dir":
        out, names = str(work / "dir.json"), ("--out", "existing folder")
    elif case == "out_under_file":
        out, names = str(work / "rep.txt" / "r.json"), ("--out", "which is a file")
    elif case == "out_suffix":
        out, names = str(work / "r.csv"), ("--out", "must end in .json")
    elif case == "report_file":
        report, names = str(work / "rep.txt"), ("--report", "existing file")
    elif case == "report_foreign":
        report, names = str(work / "mine"), ("--report", "notes.txt")
    else:
        report, code, names = out, 2, ("--out and --report",)
    argv = ["eval", "offline", "--data", str(seqs / "good"), "--out", out, "--no-progress",
            "--methods", "last"] + (["--report", report] if report else [])
    _refused(argv, capsys, code, *names)
    assert _snapshot(work) == before


@pytest.mark.parametrize("case", ["data", "depth", "lpips", "tune"])
def test_offline_missing_input_is_one_line(seqs, tmp_path, capsys, monkeypatch, case):
    _forbid(monkeypatch, *LOADING, *OFFLINE_WORK)
    missing = str(tmp_path / f"missing-{case}")
    data = missing if case == "data" else str(seqs / "good")
    extra = {"data": [], "depth": ["--depth", missing], "lpips": ["--lpips-weights", missing],
             "tune": ["--tune-cs", missing]}[case]
    argv = ["eval", "offline", "--data", data, "--out", str(tmp_path / "r.json"),
            "--no-progress", *extra]
    _refused(argv, capsys, 1, "jaxcomp: error:", missing)
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("argv, msg", [
    ([], "give --data SEQ"),
    (["--data", "SEQ"], "--out results.json is required with --data"),
    (["--tune-cs", "SEQ", "--out", "r.json"], "--out and --report need --data"),
    (["--data", "SEQ", "--out", "r.json", "--no-lpips", "--lpips-weights", "w.npz"],
     "not allowed with argument"),
    (["--data", "SEQ", "--out", "r.json", "--dynamics", "d.json", "--eta", "0.9"],
     "--dynamics excludes --mu and --eta"),
    (["--data", "SEQ", "--out", "r.json", "--odom-lead", "1", "--attitude", "rate"],
     "--attitude, --odom-lead need --poses kinematics"),
    (["--data", "SEQ", "--out", "r.json", "--poses", "kinematics", "--attitude-tau", "0.1"],
     "--attitude-tau is the time constant of --attitude damped"),
])
def test_offline_incomplete_command_is_a_usage_error(seqs, tmp_path, capsys, monkeypatch, argv,
                                                     msg):
    _forbid(monkeypatch, *LOADING, *OFFLINE_WORK)
    argv = [str(seqs / "good") if a == "SEQ" else str(tmp_path / a) if a.endswith(
        (".json", ".npz")) else a for a in argv]
    _refused(["eval", "offline", "--no-progress", *argv], capsys, 2, "jaxcomp eval offline: "
             "error:", msg)
    assert list(tmp_path.iterdir()) == []


DYNAMICS = {"format": "jaxcomp-dynamics/1", "config": {"group_by": "sequence"},
            "groups": {"default": {"mu": 0.9, "eta": 0.8, "gamma": None, "steps": 3}}}


@pytest.mark.parametrize("case, names", [
    ("missing", ("dynamics file not found",)),
    ("not_json", ("invalid JSON",)),
    ("format", ("not a jaxcomp-dynamics/1 file", "'jaxcomp-dynamics/0'")),
    ("mu_zero", ("groups.default.mu must be a finite number > 0, got 0",)),
    ("eta_negative", ("groups.default.eta must be a finite number > 0, got -0.5",)),
    ("gamma_zero", ("groups.default.gamma must be a finite number > 0, got 0.0",)),
    ("no_default", ("'default' group",)),
    ("no_match", ("no group matches the sequences", "other-drive", "synth-early-s1")),
])
def test_offline_bad_dynamics_file_is_one_line(seqs, tmp_path, capsys, monkeypatch, case,
                                               names):
    """Refused before any frame; a file that is itself bad, before any sequence is read."""
    _forbid(monkeypatch, *OFFLINE_WORK, *(() if case == "no_match" else LOADING))
    path = tmp_path / "dyn" / "dynamics.json"
    path.parent.mkdir()
    obj = json.loads(json.dumps(DYNAMICS))
    default = obj["groups"]["default"]
    if case == "format":
        obj["format"] = "jaxcomp-dynamics/0"
    elif case == "mu_zero":
        default["mu"] = 0
    elif case == "eta_negative":
        default["eta"] = -0.5
    elif case == "gamma_zero":
        default["gamma"] = 0.0
    elif case == "no_default":
        obj["groups"] = {"synth-early-s1": default}
    elif case == "no_match":
        obj["groups"]["other-drive"] = dict(default)
    if case == "not_json":
        path.write_text("{not json\n")
    elif case != "missing":
        path.write_text(json.dumps(obj))
    _refused(_offline(seqs, tmp_path, "--poses", "kinematics", "--methods", "last,ours",
                      "--delays", "1", "--dynamics", str(path)), capsys, 1,
             "jaxcomp: error:", str(path), *names)
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("case", ["out_dir", "out_under_file", "out_suffix", "data", "ckpt"])
def test_depth_bad_path_is_refused_before_work(seqs, tmp_path, capsys, monkeypatch, case):
    _forbid(monkeypatch, *DEPTH_WORK)
    (tmp_path / "dir.json").mkdir()
    out, data, ckpt = str(tmp_path / "r.json"), str(seqs / "good"), str(tmp_path / "ck")
    if case != "ckpt":
        _forbid(monkeypatch, *LOADING)
    names = {"out_dir": ("--out", "existing folder"), "out_under_file": ("which is a file",),
             "out_suffix": ("must end in .json",), "data": ("missing sequence directory",),
             "ckpt": (ckpt,)}[case]
    if case == "out_dir":
        out = str(tmp_path / "dir.json")
    elif case == "out_under_file":
        out = str(seqs / "file.txt" / "r.json")
    elif case == "out_suffix":
        out = str(tmp_path / "r.txt")
    elif case == "data":
        data = str(tmp_path / "nope")
        names += (data,)
    before = _snapshot(tmp_path)
    _refused(["eval", "depth", "--data", data, "--ckpt", ckpt, "--out", out, "--no-progress"],
             capsys, 1, "jaxcomp: error:", *names)
    assert _snapshot(tmp_path) == before


# -------------------------------------------------------------------- corrupt data, exit 1
@pytest.mark.parametrize("data, extra, names", [
    (("good", "hdr"), ["--poses", "kinematics", "--methods", "last,homography", "--delays", "1"],
     ("hdr", "commands.csv")),
    (("good", "hdr"), ["--methods", "cs", "--delays", "1"], ("hdr", "commands.csv")),
    (("good", "short"), ["--delays", "1", "5"], ("short", "too short for a delay of 5")),
    (("good", "nodepth"), ["--methods", "last,ours", "--delays", "1"],
     ("nodepth", "no depth image")),
])
def test_offline_unusable_sequence_is_refused_before_the_first_frame(
        seqs, tmp_path, capsys, monkeypatch, data, extra, names):
    # "good" comes first: it must not be evaluated before the bad one is found.
    _forbid(monkeypatch, *OFFLINE_WORK)
    _refused(_offline(seqs, tmp_path, *extra, data=data), capsys, 1, "jaxcomp: error:", *names)
    assert not (tmp_path / "r.json").exists()


def test_sequence_without_commands_is_named(seqs, monkeypatch, capsys, tmp_path):
    """A sequence object without any command (the loader refuses the header-only file; this
    is the evaluator's own guard): one SequenceError naming it, before any frame."""
    from jaxcomp.data.sequence import reader

    _forbid(monkeypatch, *OFFLINE_WORK)
    monkeypatch.setattr(reader.Sequence, "commands",
                        lambda self: (np.zeros(0), np.zeros((0, 2))))
    for cfg in (evaluation.EvalConfig.of(delays=(1,), methods=("last", "ours"), poses="kinematics"),
                evaluation.EvalConfig.of(delays=(1,), methods=("cs",))):
        with pytest.raises(SequenceError, match=f"{seqs / 'good'}: no commands"):
            evaluation.prepare([seqs / "good"], cfg)
    with pytest.raises(SequenceError, match="no commands"):
        evaluation.tune_cs([seqs / "good"], delays=(1,), progress=False)
    # Recorded poses and no command-driven method: the sequence serves.
    plan = evaluation.prepare([seqs / "good"], evaluation.EvalConfig.of(
        delays=(1,), methods=("last", "homography")))
    assert plan.frames == [list(range(7))]
    _refused(_offline(seqs, tmp_path, "--methods", "cs", "--delays", "1"), capsys, 1, "good",
             "no commands")


def test_tune_cs_refuses_an_unusable_training_sequence_first(seqs, tmp_path, capsys,
                                                             monkeypatch):
    _forbid(monkeypatch, *OFFLINE_WORK)
    _refused(_offline(seqs, tmp_path, "--tune-cs", str(seqs / "good"), str(seqs / "short"),
                      "--delays", "5"), capsys, 1, "short", "too short")
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("data, extra, names", [
    (("good", "nodepth"), [], ("nodepth", "no depth image")),
    (("good", "short"), ["--delays", "5"], ("short", "too short for a delay of 5")),
])
def test_depth_unusable_sequence_is_refused_before_the_checkpoint(
        seqs, tmp_path, capsys, monkeypatch, data, extra, names):
    _forbid(monkeypatch, "jaxcomp.models.depth:load_depth_model", *DEPTH_WORK)
    argv = ["eval", "depth", "--data", *(str(seqs / d) for d in data), "--ckpt",
            str(tmp_path / "ck"), "--out", str(tmp_path / "r.json"), "--no-progress", *extra]
    _refused(argv, capsys, 1, "jaxcomp: error:", *names)
    assert not (tmp_path / "r.json").exists()


def test_library_settings_are_checked_too(seqs):
    from jaxcomp import baselines
    from jaxcomp.evaluation import depth

    with pytest.raises(ValueError, match="eval depth: delay must be an integer >= 1, got 0"):
        depth.depth_jobs([seqs / "good"], 0, 1)
    with pytest.raises(ValueError, match="tune cs: stride must be an integer >= 1"):
        evaluation.tune_cs([seqs / "good"], delays=(1,), stride=0, progress=False)
    with pytest.raises(ValueError, match="tune cs: grid must be a finite number > 0, got 0"):
        evaluation.tune_cs([seqs / "good"], delays=(1,), grid=(1.0, 0.0), progress=False)
    with pytest.raises(ValueError, match="z_ref must be a finite number > 0, got nan"):
        baselines.crop_and_scale(np.zeros((8, 8, 3)), np.eye(3), np.zeros((1, 3)), float("nan"))
    with pytest.raises(ValueError, match=r"CropScaleConfig.substeps must be an integer >= 1"):
        baselines.CropScaleConfig(substeps=0)


# --------------------------------------------------------------------------- all or nothing
def _earlier_run(tmp_path):
    out, report = tmp_path / "r.json", tmp_path / "rep"
    report.mkdir()
    out.write_text('{"old": true}\n')
    (report / "table.md").write_text("old table\n")
    (report / "grid_old_t0000.png").write_bytes(b"old")
    return out, report


def test_failing_report_leaves_the_earlier_results(seqs, tmp_path, capsys, monkeypatch):
    out, report = _earlier_run(tmp_path)
    before = _snapshot(tmp_path)

    def broken_plot(results):
        raise JaxcompError("eval: cannot draw the plot")

    monkeypatch.setattr(evaluation.report, "_plot", broken_plot)
    _refused(["eval", "offline", "--data", str(seqs / "good"), "--methods", "last",
              "--delays", "1", "--stride", "4", "--out", str(out), "--report", str(report),
              "--no-progress"], capsys, 1, "cannot draw the plot")
    assert _snapshot(tmp_path) == before  # no new results.json, no partial folder


def test_failure_mid_run_writes_nothing(seqs, tmp_path, capsys):
    out, report = _earlier_run(tmp_path)
    before = _snapshot(tmp_path)
    # Frame 5 of badimg is only decoded when it is scored (t = 4, k = 1).
    _refused(["eval", "offline", "--data", str(seqs / "badimg"), "--methods", "last",
              "--delays", "1", "--stride", "4", "--out", str(out), "--report", str(report),
              "--no-progress"], capsys, 1, "000005.png")
    assert _snapshot(tmp_path) == before


def test_success_replaces_results_and_report_together(seqs, tmp_path, capsys):
    out, report = _earlier_run(tmp_path)
    assert main(["eval", "offline", "--data", str(seqs / "good"), "--methods", "last",
                 "--delays", "1", "--stride", "4", "--out", str(out), "--report", str(report),
                 "--no-progress"]) == 0
    assert json.loads(out.read_text())["config"]["methods"] == ["last"]
    names = sorted(p.name for p in report.iterdir())
    assert len(names) == 3 and names[0].startswith("grid_synth-early-s1_t")
    assert names[1:] == ["psnr_vs_delay.png", "table.md"]
    assert "old table" not in (report / "table.md").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json", "rep"]
