"""Bad input to the data commands (check, synth, extract, bag) is refused with one line.

Every case runs ``jaxcomp.cli.main`` in-process and asserts the exit code (2: usage, 1: data or
a refused path), exactly one error line on stderr naming the option or file (no traceback, no
OpenCV or YAML dump), that a bad option or path is refused before the heavy work starts (the
heavy function is replaced by one that fails the test), and that the working folder is left
exactly as it was (a listing and every file's hash), so nothing half-written stays behind.
The good runs are in test_synth (synth, check) and test_bag (bag, extract).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxcomp.cli import main
from jaxcomp.data import load_sequence
from jaxcomp.data.bag import write_bag
from jaxcomp.data.synth import SynthConfig, generate_sequence
from jaxcomp.errors import BagError, SequenceError

_PROGRESS = re.compile(r"\d+%\|")


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> dict[str, Path]:
    """A 64x36, 6-frame synthetic sequence with its ROS 1 and ROS 2 bags (copied per case)."""
    root = tmp_path_factory.mktemp("src")
    seq = generate_sequence(SynthConfig(stage="middle", width=64, height=36, n_frames=6),
                            root / "seq", bag=root / "seq.bag", progress=False)  # fmt: skip
    write_bag(seq, root / "r2", ros2=True)
    return {"seq": seq, "bag": root / "seq.bag", "r2": root / "r2"}


@pytest.fixture
def work(tmp_path, source, monkeypatch) -> Path:
    """A working folder holding copies of the sources (seq, seq.bag, r2) and a plain file."""
    shutil.copytree(source["seq"], tmp_path / "seq")
    shutil.copy(source["bag"], tmp_path / "seq.bag")
    shutil.copytree(source["r2"], tmp_path / "r2")
    (tmp_path / "afile").write_text("not a folder\n")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _snapshot(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            if p.is_file() else "dir" for p in sorted(root.rglob("*"))}  # fmt: skip


def _run(argv: list[str], capfd) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``jaxcomp ARGV``; a usage error's SystemExit included."""
    capfd.readouterr()
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    out, err = capfd.readouterr()
    return rc, out, err


def _error_line(err: str, *needles: str) -> str:
    """The one error line of ``err`` (warnings and progress bars aside), naming ``needles``."""
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()
             and not ln.startswith("jaxcomp: warning:") and not _PROGRESS.search(ln)]
    assert len(lines) == 1, lines
    line = lines[0]
    assert line.startswith(("jaxcomp: error: ", "jaxcomp synth: error: ", "jaxcomp bag: error: ",
                            "jaxcomp extract: error: ", "FAIL ")), line  # fmt: skip
    for n in needles:
        assert n in line, f"{n!r} not in {line!r}"
    assert len(line) <= 200, (len(line), line)
    assert "np.float" not in line and "\\x" not in line, line
    return line


def _forbid(monkeypatch, target: str) -> None:
    """Replaces ``module.name`` by a function that fails the test: the work must not start."""
    module, name = target.rsplit(".", 1)

    def called(*a, **k):
        raise AssertionError(f"{target} was called: the input was not refused before work")

    monkeypatch.setattr(f"{module}.{name}", called)


def _refused(argv, capfd, work, rc: int, *needles: str) -> str:
    before = _snapshot(work)
    got, _, err = _run(argv, capfd)
    assert got == rc, (got, err)
    line = _error_line(err, *needles)
    assert _snapshot(work) == before
    return line


# ------------------------------------------------------------------------------------ synth

_SYNTH = ["synth", "--stage", "middle", "--frames", "3", "--size", "32x18", "--no-progress"]


@pytest.mark.parametrize("option, value", [
    ("--frames", "0"), ("--frames", "-3"), ("--frames", "2.5"), ("--frames", "many"),
    ("--rate", "0"), ("--rate", "-16"), ("--rate", "nan"), ("--rate", "inf"), ("--rate", "x"),
    ("--rate", "1e-9"),  # a drive of 1e9 s: a check across --frames and --rate
    ("--mu", "0"), ("--mu", "nan"), ("--eta", "-0.5"), ("--eta", "inf"),
    ("--seed", "-1"), ("--seed", "1.5"),
    ("--supersample", "0"), ("--supersample", "2"), ("--supersample", "x"),
    ("--size", "0x0"), ("--size", "1x18"), ("--size", "64"), ("--size", "axb"),
    ("--stage", "ripe"),
])  # fmt: skip
def test_synth_refuses_bad_values_while_parsing(work, capfd, monkeypatch, option, value):
    _forbid(monkeypatch, "jaxcomp.data.synth.generate_sequence")
    _refused([*_SYNTH, option, value, "--out", "o"], capfd, work, 2, option)


@pytest.mark.parametrize("paths, needle", [
    (["--out", "o", "--bag", "x.notbag"], "x.notbag"),  # was refused after rendering
    (["--out", "afile"], "afile"),  # an existing file
    (["--out", "afile/o"], "afile/o"),  # under a file
    (["--out", "seq"], "seq"),  # exists, no --overwrite
    (["--out", "o", "--bag", "seq.bag"], "seq.bag"),  # exists, no --overwrite
    (["--out", "o", "--bag", "r2", "--overwrite"], "r2"),  # a folder, not a .bag file
    (["--out", "o", "--bag", "o/x.bag"], "o/x.bag"),  # inside the sequence
    (["--out", "o", "--bag", "afile/x.bag"], "afile/x.bag"),
])  # fmt: skip
def test_synth_refuses_output_paths_before_rendering(work, capfd, monkeypatch, paths, needle):
    _forbid(monkeypatch, "jaxcomp.data.synth.generate_sequence")
    _forbid(monkeypatch, "jaxcomp.data.synth.writer.render_view")
    _refused([*_SYNTH, *paths], capfd, work, 1, needle)


def test_synth_failure_while_writing_leaves_nothing(work, capfd, monkeypatch):
    # The bag is written from the complete sequence before it is renamed into place: a bag
    # that fails leaves neither, and an existing sequence (with --overwrite) as it was.
    def broken(seq_dir, bag, **kw):
        Path(bag).write_bytes(b"half")  # what a crash would leave without the staging
        raise BagError(f"{bag}: disk full")

    monkeypatch.setattr("jaxcomp.data.bag.write_bag", broken)
    before = _snapshot(work)
    rc, _, err = _run([*_SYNTH, "--out", "seq", "--bag", "new.bag", "--overwrite"], capfd)
    assert rc == 1
    _error_line(err, "new.bag", "disk full")
    assert _snapshot(work) == {**before, "new.bag": hashlib.sha256(b"half").hexdigest()}


def test_synth_ctrl_c_exits_130_and_leaves_nothing(work, capfd, monkeypatch):
    from jaxcomp.data.synth import writer

    real, calls = writer.render_view, []

    def interrupted(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(writer, "render_view", interrupted)
    before = _snapshot(work)
    rc, _, err = _run([*_SYNTH, "--out", "o", "--bag", "o.bag"], capfd)
    assert rc == 130 and err.strip() == "jaxcomp: interrupted"
    assert _snapshot(work) == before


def test_synth_outputs_have_the_usual_permissions(work, capfd):
    old = os.umask(0o022)
    try:
        rc, _, _ = _run([*_SYNTH, "--out", "o", "--bag", "o.bag"], capfd)
    finally:
        os.umask(old)
    assert rc == 0
    modes = {p: os.stat(p).st_mode & 0o777 for p in ("o", "o/rgb", "o/sequence.json", "o.bag")}
    assert modes == {"o": 0o755, "o/rgb": 0o755, "o/sequence.json": 0o644, "o.bag": 0o644}


# ------------------------------------------------------------------- corrupt sequences


def _write_png(path: Path, img: np.ndarray) -> None:
    path.write_bytes(cv2.imencode(".png", img)[1].tobytes())


def _edit_frames(seq: Path, row: int, col: str, value: str) -> None:
    with open(seq / "frames.csv", newline="") as f:
        rows = list(csv.reader(f))
    rows[row + 1][rows[0].index(col)] = value
    with open(seq / "frames.csv", "w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)


def _edit_json(seq: Path, **changes) -> None:
    d = json.loads((seq / "sequence.json").read_text())
    d.update(changes)
    (seq / "sequence.json").write_text(json.dumps(d))


def _K(fx=None, cx=None):
    def edit(seq):
        K = json.loads((seq / "sequence.json").read_text())["K"]
        K[0][0] = K[0][0] if fx is None else fx
        K[0][2] = K[0][2] if cx is None else cx
        _edit_json(seq, K=K)
    return edit


_HEADER = "timestamp,v,omega\n"
CORRUPT = {
    "random bytes as rgb": ("rgb/000002.png",
                            lambda s: (s / "rgb/000002.png").write_bytes(bytes(range(256)) * 4)),
    "truncated rgb": ("rgb/000003.png", lambda s: (s / "rgb/000003.png").write_bytes(
        (s / "rgb/000003.png").read_bytes()[:300])),
    "PNG magic, no header": ("rgb/000001.png", lambda s: (s / "rgb/000001.png").write_bytes(
        b"\x89PNG\r\n\x1a\n" + bytes(64))),
    "wrong-size rgb": ("rgb/000004.png",
                       lambda s: _write_png(s / "rgb/000004.png", np.zeros((10, 20, 3), np.uint8))),
    "BMP named .png": ("rgb/000000.png", lambda s: (s / "rgb/000000.png").write_bytes(
        cv2.imencode(".bmp", np.zeros((36, 64, 3), np.uint8))[1].tobytes())),
    "wrong-size depth": ("depth/000001.png", lambda s: _write_png(
        s / "depth/000001.png", np.zeros((36, 32), np.uint16))),
    "8-bit depth": ("depth/000002.png",
                    lambda s: _write_png(s / "depth/000002.png", np.zeros((36, 64), np.uint8))),
    "header-only commands.csv": ("commands.csv",
                                 lambda s: (s / "commands.csv").write_text(_HEADER)),
    "NaN command": ("commands.csv",
                    lambda s: (s / "commands.csv").write_text(_HEADER + "0.0,nan,0.1\n")),
    "unsorted commands": ("commands.csv", lambda s: (s / "commands.csv").write_text(
        _HEADER + "0.5,0.1,0\n0.2,0.1,0\n")),
    "NaN pose": ("frames.csv", lambda s: _edit_frames(s, 2, "tx", "nan")),
    "non-unit quaternion": ("frames.csv", lambda s: _edit_frames(s, 1, "qw", "3")),
    "timestamps not increasing": ("frames.csv", lambda s: _edit_frames(s, 3, "timestamp", "0")),
    "depth_scale 1e-9": ("sequence.json", lambda s: _edit_json(s, depth_scale=1e-9)),
    "fx 0": ("sequence.json", _K(fx=0.0)),
}


@pytest.mark.parametrize("case", list(CORRUPT))
def test_check_and_bag_refuse_corrupt_sequences(work, capfd, case):
    needle, corrupt = CORRUPT[case]
    corrupt(work / "seq")
    before = _snapshot(work)
    rc, out, err = _run(["check", "seq", "--no-progress"], capfd)
    assert rc == 1 and not out.startswith("OK")
    assert needle in out  # the problem line names the file
    _error_line(err, "FAIL seq")
    # jaxcomp bag packs nothing check refuses: one line naming the file, and no bag.
    line = _refused(["bag", "seq", "--out", "x.bag"], capfd, work, 1, needle)
    assert _snapshot(work) == before, line
    if not needle.startswith(("rgb/", "depth/")):  # images are decoded only on access
        with pytest.raises(SequenceError, match=re.escape(needle)):
            load_sequence(work / "seq")


def test_failed_bag_keeps_the_existing_one(work, capfd):
    CORRUPT["truncated rgb"][1](work / "seq")
    _refused(["bag", "seq", "--out", "seq.bag", "--overwrite"], capfd, work, 1, "000003.png")


@pytest.mark.parametrize("edit, needle", [
    (_K(cx=5000.0), "principal point (5000"),
    (lambda s: _edit_json(s, depth_scale=2.0), "depth_scale 2 stores depth in steps of 0.5 m"),
    (lambda s: _edit_json(s, depth_scale=10000.0), "depth_scale 10000 stores depths up to"),
])  # fmt: skip
def test_check_warns_about_unlikely_values(work, capfd, edit, needle):
    edit(work / "seq")
    rc, out, err = _run(["check", "seq"], capfd)
    assert rc == 0 and out.startswith("OK seq: 6 frames")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("jaxcomp: warning: seq/sequence.json: ")
    assert needle in lines[0]


def test_check_refuses_a_missing_sequence(work, capfd):
    rc, out, err = _run(["check", "nope"], capfd)
    assert rc == 1 and "nope: missing sequence directory" in out
    _error_line(err, "FAIL nope")


# -------------------------------------------------------------------------------------- bag


@pytest.mark.parametrize("argv, rc, needle", [
    (["bag", "seq", "--out", "r2"], 1, "r2"),  # an existing folder for a ROS 1 bag
    (["bag", "seq", "--out", "seq.bag"], 1, "seq.bag"),  # exists, no --overwrite
    (["bag", "seq", "--out", "x.db"], 1, "x.db"),  # a ROS 1 bag must end in .bag
    (["bag", "seq", "--out", "afile/x.bag"], 1, "afile/x.bag"),
    (["bag", "seq", "--out", "afile", "--ros2", "--overwrite"], 1, "afile"),  # a file, not a folder
    (["bag", "seq", "--out", "r2", "--ros2"], 1, "r2"),  # exists, no --overwrite
    (["bag", "seq", "--out", "x.bag", "--storage", "mcap"], 2, "--storage"),
    (["bag", "nope", "--out", "x.bag"], 1, "nope"),
    (["bag", "afile", "--out", "x.bag"], 1, "afile"),
    (["bag", "seq", "--out", "x.bag", "--ros2", "--storage", "zip"], 2, "--storage"),
])  # fmt: skip
def test_bag_refuses_paths_before_writing(work, capfd, monkeypatch, argv, rc, needle):
    _forbid(monkeypatch, "jaxcomp.data.bag.write_bag")
    _refused(argv, capfd, work, rc, needle)


# ---------------------------------------------------------------------------------- extract

_EXTRACT = ["extract", "seq.bag", "--out", "ex", "--preset", "terrasentia", "--no-progress"]
_T_SCALED = " ".join(str(x) for x in (2 * np.eye(4)).ravel())


@pytest.mark.parametrize("option, values", [
    ("--rate", ["0"]), ("--rate", ["-1"]), ("--rate", ["nan"]), ("--rate", ["x"]),
    ("--sync-tolerance", ["-0.01"]), ("--sync-tolerance", ["inf"]),
    ("--odom-max-gap", ["0"]), ("--odom-max-gap", ["nan"]),
    ("--depth-range", ["5", "1"]), ("--depth-range", ["-1", "5"]),
    ("--depth-range", ["0.2", "100"]), ("--depth-range", ["nan", "5"]),
    ("--jpeg-quality", ["101"]), ("--jpeg-quality", ["-1"]), ("--jpeg-quality", ["x"]),
    ("--jobs", ["0"]), ("--jobs", ["-2"]),
    ("--K", ["1", "2", "3"]), ("--K", ["0,50,31.5,17.5"]), ("--K", ["nan,50,31.5,17.5"]),
    ("--K", ["a,b,c,d"]),
    ("--T-base-camera", ["1", "2", "3"]), ("--T-base-camera", _T_SCALED.split()),
    ("--topics", ["image"]), ("--topics", ["lidar=/points"]), ("--topics", ["image="]),
    ("--stage", ["ripe"]), ("--preset", ["husky"]), ("--rgb-format", ["bmp"]),
])  # fmt: skip
def test_extract_refuses_bad_values_while_parsing(work, capfd, monkeypatch, option, values):
    _forbid(monkeypatch, "jaxcomp.data.bag.extract_bag")
    _refused([*_EXTRACT, option, *values], capfd, work, 2, option)


def _bad_bags(work: Path) -> None:
    (work / "random.bag").write_bytes(bytes(range(256)) * 8)
    shutil.copytree(work / "r2", work / "yaml")
    (work / "yaml" / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: [1\n"
                                                 "  storage_identifier: }\n")  # fmt: skip
    os.replace(work / "yaml" / "r2.db3", work / "yaml" / "yaml.db3")
    shutil.copytree(work / "r2", work / "binyaml")
    (work / "binyaml" / "metadata.yaml").write_bytes(bytes(range(128, 256)))
    (work / "empty").mkdir()


@pytest.mark.parametrize("argv, needle", [
    (["seq.bag", "--out", "afile"], "afile"),
    (["seq.bag", "--out", "afile/ex"], "afile/ex"),
    (["nope.bag", "--out", "ex"], "nope.bag"),
    (["seq.bag", "seq.bag", "--out", "ex"], "seq"),  # both would write ex/seq
    (["seq.bag", "--out", ".", "--preset", "terrasentia"], "seq"),  # ./seq exists
    (["seq.bag", "--out", "ex", "--T-base-camera", "nope.json"], "nope.json"),
    (["seq.bag", "--out", "ex", "--T-base-camera", "afile"], "afile"),  # not JSON
    (["random.bag", "--out", "ex"], "random.bag: not a ROS 1 bag or ROS 2 bag folder"),
    (["seq.bag", "random.bag", "--out", "ex"], "random.bag"),  # before the good one is read
    (["yaml", "--out", "ex"], "yaml/metadata.yaml: not ROS 2 bag metadata (invalid YAML at line"),
    (["binyaml", "--out", "ex"], "binyaml/metadata.yaml"),
    (["empty", "--out", "ex"], "empty: not a ROS 2 bag folder"),
])  # fmt: skip
def test_extract_refuses_paths_before_reading(work, capfd, monkeypatch, argv, needle):
    _bad_bags(work)
    _forbid(monkeypatch, "jaxcomp.data.bag.extract_bag")
    _forbid(monkeypatch, "jaxcomp.data.bag.reader.Bag.messages")
    _refused(["extract", *argv, "--preset", "terrasentia", "--no-progress"], capfd, work, 1,
             needle)  # fmt: skip


def _truncate(path: Path, size: int) -> None:
    path.write_bytes(path.read_bytes()[:size])


@pytest.mark.parametrize("corrupt, bag", [
    (lambda w: _truncate(w / "seq.bag", (w / "seq.bag").stat().st_size // 2), "seq.bag"),
    (lambda w: _truncate(w / "seq.bag", 20), "seq.bag"),
    (lambda w: _truncate(w / "r2" / "r2.db3", 3000), "r2"),
    (lambda w: (w / "r2" / "r2.db3").unlink(), "r2"),
])  # fmt: skip
def test_extract_refuses_corrupt_bags(work, capfd, corrupt, bag):
    corrupt(work)
    _refused(["extract", bag, "--out", "ex", "--preset", "terrasentia", "--no-progress"], capfd,
             work, 1, bag)  # fmt: skip
