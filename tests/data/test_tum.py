"""``jaxcomp extract --format tum``: TUM RGB-D directories to sequences without commands.

A tiny TUM-layout directory made here (offset clocks, a colour frame without depth, a gap in
the ground truth, comment lines) round-trips; association and interpolation are checked
against hand-computed values; malformed inputs get one line and leave nothing behind; the
real frames vendored in ``tests/fixtures/teddy`` (TUM RGB-D, CC BY 4.0: Computer Vision Group,
TUM; Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems", IROS 2012) go
through the command line. The last part checks the format's no-commands state: what accepts
it and what refuses it.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxcomp.cli import main
from jaxcomp.data import load_sequence, validate_sequence
from jaxcomp.data.poses import matrix_to_quat, pose_from_tq
from jaxcomp.data.sequence import SequenceWriter
from jaxcomp.data.tum import (
    CAMERAS,
    TumConfig,
    associate,
    extract_tum,
    interpolate_groundtruth,
    undistort_maps,
)
from jaxcomp.errors import ConfigError, DatasetError, JaxcompError, SequenceError
from tests.helpers.sequences import small_meta

TEDDY = Path(__file__).resolve().parents[1] / "fixtures" / "teddy"
TEDDY_K = "133.85,134.8,79.65,61.525"  # fr3 at 160x120 (tests/fixtures/teddy/README.md)
W, H = 32, 24
K_TINY = "40,40,15.5,11.5"

# The tiny directory: colour at 10 Hz from t = 100 s; depth 4 ms after each colour frame but
# frame 2's; ground truth at 10 Hz 50 ms off the colour clock, with a 0.4 s gap (100.35 to
# 100.75 s) over frames 4 to 7. Kept: frames 0, 1, 3, 8.
COLOUR_T = [100.0 + 0.1 * i for i in range(9)]
GT_T = [99.95 + 0.1 * k for k in range(5)] + [100.75, 100.85]
KEPT = [0, 1, 3, 8]


def truth(t: float) -> np.ndarray:
    """The ground truth's motion: translation linear in t, a rotation about z linear in t (so
    that linear interpolation and slerp reproduce it exactly)."""
    s = t - 100.0
    angle = 0.2 + 1.5 * s
    q = [0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)]
    return pose_from_tq(np.array([[s, 2 * s, 0.5 - s]]), np.array([q]))[0]


def make_tum(root: Path, seed: int = 0, size=(W, H)) -> dict:
    """Writes the tiny TUM directory; returns its images by colour frame."""
    rng = np.random.default_rng(seed)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines = ["# color images", "# timestamp filename"]
    depth_lines = ["# depth maps", "# timestamp filename"]
    images = {}
    for i, t in enumerate(COLOUR_T):
        rgb = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        name = f"rgb/{t:.6f}.png"
        cv2.imwrite(str(root / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        rgb_lines.append(f"{t:.6f} {name}")
        depth = rng.integers(1000, 40000, (size[1], size[0])).astype(np.uint16)
        depth[0, :3] = 0  # no depth there
        if i != 2:
            td = t + 0.004
            cv2.imwrite(str(root / f"depth/{td:.6f}.png"), depth)
            depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
        images[i] = (rgb, depth)
    gt_lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw", ""]
    for k, t in enumerate(GT_T):
        T = truth(t)
        q = matrix_to_quat(T[:3, :3])
        if k == 1:
            q = -q  # the same rotation: slerp takes the short arc
        vals = [*T[:3, 3], *q]
        gt_lines.append(f"{t:.4f} " + " ".join(f"{v:.9f}" for v in vals))
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    (root / "README.md").write_text("licence: CC BY 4.0, attribution: test\n")
    return images


def extract(src: Path, out: Path, *extra: str) -> int:
    return main(["extract", "--format", "tum", str(src), "--out", str(out), "--no-progress",
                 *extra])


# ------------------------------------------------------------------------------ round trip
def test_tiny_directory_round_trips(tmp_path, capsys):
    images = make_tum(tmp_path / "tiny")
    assert extract(tmp_path / "tiny", tmp_path / "out", "--K", K_TINY) == 0
    out = capsys.readouterr().out.strip().splitlines()
    seq_dir = tmp_path / "out" / "tiny"
    assert out == [f"{seq_dir}: kept 4 of 9 colour frames, dropped 1 without depth, 4 without "
                   "pose"]
    assert validate_sequence(seq_dir) == []
    seq = load_sequence(seq_dir)
    assert len(seq) == len(KEPT)
    np.testing.assert_array_equal(seq.timestamps, [COLOUR_T[i] for i in KEPT])
    for j, i in enumerate(KEPT):
        rgb, depth = images[i]
        np.testing.assert_array_equal(seq.rgb(j), rgb)
        # The depth values are stored unchanged (depth_scale 5000).
        np.testing.assert_array_equal(cv2.imread(str(seq.depth_path(j)), -1), depth)
        np.testing.assert_allclose(seq.depth(j) * 5000.0, depth, atol=1e-3)
        np.testing.assert_allclose(seq.poses[j], truth(COLOUR_T[i]), atol=1e-7)
    m = seq.meta
    assert (m.width, m.height, m.depth_scale) == (W, H, 5000.0)
    np.testing.assert_array_equal(m.T_base_camera, np.eye(4))
    np.testing.assert_array_equal(m.K, [[40, 0, 15.5], [0, 40, 11.5], [0, 0, 1]])
    assert m.has_commands is False and seq.has_commands is False
    assert m.source["frames_dropped"] == {"without depth": 1, "without pose": 4}
    assert m.source["undistorted"] is False
    assert (seq_dir / "README.md").read_text().startswith("licence")  # the notice travels
    assert not (seq_dir / "commands.csv").exists()
    assert json.loads((seq_dir / "sequence.json").read_text())["has_commands"] is False


def test_rate_keeps_the_frame_nearest_each_tick(tmp_path, capsys):
    make_tum(tmp_path / "tiny")
    # The synced frames are at 100.0, 100.1, 100.3, 100.8 s: a 2.5 Hz clock ticks at 100.0,
    # 100.4 and 100.8 s and keeps 100.0, 100.3 and 100.8.
    assert extract(tmp_path / "tiny", tmp_path / "out", "--K", K_TINY, "--rate", "2.5") == 0
    assert capsys.readouterr().out.strip().endswith(", 1 between the rate's ticks")
    seq = load_sequence(tmp_path / "out" / "tiny")
    np.testing.assert_allclose(seq.timestamps, [100.0, 100.3, 100.8])
    assert seq.meta.rate_hz == 2.5


def test_tolerances_are_the_shared_options(tmp_path, capsys):
    make_tum(tmp_path / "tiny")
    # Depth 4 ms off: a 3 ms tolerance drops every frame; a 0.5 s ground-truth gap bridges
    # the 0.4 s one.
    assert extract(tmp_path / "tiny", tmp_path / "a", "--K", K_TINY,
                   "--sync-tolerance", "0.003") == 1
    assert "none of the 9 colour frames" in capsys.readouterr().err
    assert extract(tmp_path / "tiny", tmp_path / "b", "--K", K_TINY,
                   "--odom-max-gap", "0.5") == 0
    assert "kept 8 of 9 colour frames, dropped 1 without depth, 0 without pose" in \
        capsys.readouterr().out
    seq = load_sequence(tmp_path / "b" / "tiny")
    t = seq.timestamps[3]  # frame 4, halfway across the gap: 100.35 -> 100.75 s
    assert t == pytest.approx(100.4)
    T0, T1 = truth(100.35), truth(100.75)
    alpha = (100.4 - 100.35) / 0.4
    np.testing.assert_allclose(seq.poses[3][:3, 3], (1 - alpha) * T0[:3, 3] + alpha * T1[:3, 3],
                               atol=1e-7)


# ----------------------------------------------------------- association and interpolation
def test_associate_nearest_within_tolerance():
    index, ok = associate(np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.99, 2.05, 2.99, 3.02]),
                          0.02)
    np.testing.assert_array_equal(index, [0, 1, 2, 3])
    np.testing.assert_array_equal(ok, [True, False, True, False])
    # Exactly at the tolerance counts as within it (stamps carry microseconds).
    assert associate(np.array([1.0]), np.array([1.02]), 0.02)[1].tolist() == [True]


def test_interpolation_hand_computed():
    q0 = [0.0, 0.0, 0.0, 1.0]
    q1 = [0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)]  # 90 degrees about z
    stamps = np.array([0.0, 1.0, 3.0])
    tq = np.array([[0.0, 0.0, 0.0, *q0], [2.0, -4.0, 1.0, *q1], [2.0, -4.0, 1.0, *q1]])
    query = np.array([0.5, 1.0, 2.0, -1.0, 3.0, 0.25])
    poses, ok = interpolate_groundtruth(stamps, tq, query, max_gap_s=1.5)
    # 2.0 lies in a 2 s gap; -1.0 before the first sample; 1.0 and 3.0 are samples.
    np.testing.assert_array_equal(ok, [True, True, False, False, True, True])
    # Halfway: translation (1, -2, 0.5), rotation 45 degrees about z.
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    np.testing.assert_allclose(poses[0], [[c, -s, 0, 1.0], [s, c, 0, -2.0], [0, 0, 1, 0.5],
                                          [0, 0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat(poses[0][:3, :3]),
                               [0, 0, math.sin(math.pi / 8), math.cos(math.pi / 8)], atol=1e-12)
    # A quarter of the way: 22.5 degrees, translation (0.5, -1, 0.25).
    np.testing.assert_allclose(poses[5][:3, 3], [0.5, -1.0, 0.25], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat(poses[5][:3, :3]),
                               [0, 0, math.sin(math.pi / 16), math.cos(math.pi / 16)],
                               atol=1e-12)
    np.testing.assert_allclose(poses[1], pose_from_tq(tq[1:2, :3], tq[1:2, 3:])[0], atol=1e-12)
    np.testing.assert_array_equal(poses[2], np.eye(4))


def test_fr1_is_undistorted_colour_bilinear_depth_nearest(tmp_path):
    src = tmp_path / "fr1"
    images = make_tum(src, size=(640, 480))
    res = extract_tum(src, tmp_path / "out", TumConfig(camera="fr1"))
    seq = load_sequence(res.path)
    cam = CAMERAS["fr1"]
    np.testing.assert_array_equal(seq.meta.K, cam.K)
    assert seq.meta.source["undistorted"] is True
    maps = undistort_maps(cam.K, cam.distortion, (640, 480))
    rgb, depth = images[0]
    np.testing.assert_array_equal(
        seq.rgb(0), cv2.remap(rgb, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
    stored = cv2.imread(str(seq.depth_path(0)), -1)
    np.testing.assert_array_equal(
        stored, cv2.remap(depth, *maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT))
    # Nearest neighbour: no depth value that was not in the input; the corners fall outside.
    assert set(np.unique(stored)) <= set(np.unique(depth)) | {0}
    assert stored[0, 0] == 0 and not np.array_equal(stored, depth)


# ------------------------------------------------------------------------- bad input
def _nothing_written(out: Path) -> bool:
    return not out.exists() or not any(out.iterdir())


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def _remove_groundtruth(d: Path):
    (d / "groundtruth.txt").unlink()


def _remove_an_image(d: Path):
    sorted((d / "depth").iterdir())[0].unlink()


def _unsort(d: Path):
    lines = (d / "rgb.txt").read_text().splitlines()
    lines[3], lines[4] = lines[4], lines[3]
    (d / "rgb.txt").write_text("\n".join(lines) + "\n")


def _not_a_number(d: Path):
    text = (d / "groundtruth.txt").read_text().replace("100.0500", "100.05x0", 1)
    (d / "groundtruth.txt").write_text(text)


def _wrong_fields(d: Path):
    with open(d / "depth.txt", "a") as f:
        f.write("101.0 depth/a.png extra\n")


def _no_overlap(d: Path):
    lines = []
    for line in (d / "groundtruth.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            t, rest = line.split(" ", 1)
            line = f"{float(t) + 1000:.4f} {rest}"
        lines.append(line)
    (d / "groundtruth.txt").write_text("\n".join(lines) + "\n")


def _not_an_image(d: Path):
    sorted((d / "rgb").iterdir())[0].write_bytes(b"not a png")


@pytest.mark.parametrize("spoil, needle", [
    (_remove_groundtruth, "groundtruth.txt: missing file"),
    (_remove_an_image, "missing depth image (depth.txt line 3"),
    (_unsort, "rgb.txt: line 5: timestamp 100.1 is not after the previous line's 100.2"),
    (_not_a_number, "groundtruth.txt: line 5: timestamp '100.05x0' is not a number"),
    (_wrong_fields, "depth.txt: line 11: 3 fields, expected 2"),
    (_no_overlap, "none of the 9 colour frames has both a depth image within 0.02 s and "
                  "ground truth"),
    (_not_an_image, "cannot decode colour image"),
])  # fmt: skip
def test_malformed_directory_one_line_nothing_written(tmp_path, capsys, spoil, needle):
    make_tum(tmp_path / "tiny")
    spoil(tmp_path / "tiny")
    out = tmp_path / "out"
    assert extract(tmp_path / "tiny", out, "--K", K_TINY) == 1
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("jaxcomp: error: ") and needle in line, line
    assert _nothing_written(out)


@pytest.mark.parametrize("args, needle", [
    (["--camera", "fr4"], "invalid choice: 'fr4'"),
    ([], "needs intrinsics: --K fx,fy,cx,cy or --camera fr1|fr2|fr3"),
    (["--K", K_TINY, "--preset", "terrasentia", "--no-depth"],
     "--preset, --no-depth: for bags only, not with --format tum"),
    (["--K", K_TINY, "--depth-range", "0.2", "20"], "depth_range must be MIN MAX with MIN < MAX "
                                                    "<= 13.107 m"),
])  # fmt: skip
def test_bad_options_are_usage_errors(tmp_path, capsys, args, needle):
    make_tum(tmp_path / "tiny")
    out = tmp_path / "out"
    try:
        status = extract(tmp_path / "tiny", out, *args)
    except SystemExit as e:  # argparse's own choices
        status = e.code
    assert status == 2
    line = _one_line(capsys.readouterr().err)
    assert needle in line, line
    assert _nothing_written(out)


def test_camera_is_for_tum_only_and_for_its_image_size(tmp_path, capsys):
    make_tum(tmp_path / "tiny")
    assert main(["extract", str(tmp_path / "tiny"), "--out", str(tmp_path / "o"),
                 "--camera", "fr3"]) == 2
    assert "--camera: for --format tum only" in _one_line(capsys.readouterr().err)
    assert extract(tmp_path / "tiny", tmp_path / "o", "--camera", "fr3") == 1
    assert "32x24 image, but the fr3 calibration is for 640x480; give --K" in \
        _one_line(capsys.readouterr().err)
    assert _nothing_written(tmp_path / "o")


def test_missing_directory_and_existing_output(tmp_path, capsys):
    assert extract(tmp_path / "nope", tmp_path / "o", "--K", K_TINY) == 1
    assert "nope: no such folder" in _one_line(capsys.readouterr().err)
    make_tum(tmp_path / "tiny")
    assert extract(tmp_path / "tiny", tmp_path / "o", "--K", K_TINY) == 0
    capsys.readouterr()
    assert extract(tmp_path / "tiny", tmp_path / "o", "--K", K_TINY) == 1
    assert "output sequence exists already (use --overwrite)" in \
        _one_line(capsys.readouterr().err)
    assert extract(tmp_path / "tiny", tmp_path / "o", "--K", K_TINY, "--overwrite") == 0


def test_config_refuses_bad_K():
    with pytest.raises(ConfigError, match="not pinhole intrinsics"):
        TumConfig(K=((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0)))
    with pytest.raises(DatasetError, match="no such folder"):
        extract_tum("/nonexistent/tum", "/tmp", TumConfig(camera="fr3"))


# ------------------------------------------------------------------- real frames (teddy)
def test_teddy_fixture_through_the_command_line(tmp_path, capsys):
    assert extract(TEDDY, tmp_path / "real", "--K", TEDDY_K) == 0
    seq_dir = tmp_path / "real" / "teddy"
    assert capsys.readouterr().out.strip() == (f"{seq_dir}: kept 6 of 6 colour frames, "
                                               "dropped 0 without depth, 0 without pose")
    assert main(["check", str(seq_dir)]) == 0
    assert capsys.readouterr().out.strip() == (
        f"OK {seq_dir}: 6 frames, 160x120, depth yes, commands none (has_commands false)")
    seq = load_sequence(seq_dir)
    assert "IROS 2012" in (seq_dir / "README.md").read_text()  # the attribution travels
    # The handheld camera moves about 5 cm between these frames; depth is metric.
    steps = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)
    assert np.all((steps > 0.01) & (steps < 0.2)), steps
    d = seq.depth(0)
    assert 0.5 < np.median(d[d > 0]) < 5.0
    # Every 4th frame of a 30 Hz stream: 7.5 Hz; a 3.75 Hz clock keeps every other one.
    assert seq.meta.rate_hz == pytest.approx(7.5, rel=0.05)
    assert extract(TEDDY, tmp_path / "half", "--K", TEDDY_K, "--rate", "3.75") == 0
    assert capsys.readouterr().out.strip().endswith("3 between the rate's ticks")
    assert len(load_sequence(tmp_path / "half" / "teddy")) == 3


# ------------------------------------------------------- sequences without commands
@pytest.fixture
def no_commands(tmp_path) -> Path:
    make_tum(tmp_path / "tiny")
    return extract_tum(tmp_path / "tiny", tmp_path / "seqs", TumConfig(K=(
        (40.0, 0.0, 15.5), (0.0, 40.0, 11.5), (0.0, 0.0, 1.0)))).path


def test_no_commands_state_is_read_and_checked(no_commands, tmp_path):
    seq = load_sequence(no_commands)
    times, values = seq.commands()
    assert times.shape == (0,) and values.shape == (0, 2)
    assert math.isnan(seq[0].v) and math.isnan(seq[0].omega)
    assert load_sequence(no_commands, validate=False).has_commands is False
    # A number where has_commands is false, or a commands.csv, is a problem.
    bad = tmp_path / "bad"
    shutil.copytree(no_commands, bad)
    rows = (bad / "frames.csv").read_text().splitlines()
    rows[1] = rows[1][:-2] + ",0.0,"  # v = 0.0, omega empty
    (bad / "frames.csv").write_text("\n".join(rows) + "\n")
    (bad / "commands.csv").write_text("timestamp,v,omega\n100.0,0.1,0.0\n")
    errors = validate_sequence(bad)
    assert any("frame 0: v '0.0' given, but sequence.json says has_commands false" in e
               for e in errors), errors
    assert any("commands.csv: sequence.json says has_commands false" in e for e in errors)
    # Earlier sequences do not carry the key, and stay valid.
    assert "has_commands" not in small_meta().to_json()


def test_writer_keeps_commands_and_no_commands_apart(tmp_path):
    pose = np.eye(4)
    rgb = np.zeros((24, 32, 3), np.uint8)
    with pytest.raises(SequenceError, match="has no commands"), \
            SequenceWriter(tmp_path / "a", small_meta(has_commands=False)) as w:
        w.add_frame(1.0, rgb, None, pose, 0.0, 0.0)
    with pytest.raises(SequenceError, match="has no commands"), \
            SequenceWriter(tmp_path / "b", small_meta(has_commands=False)) as w:
        w.add_command(1.0, 0.0, 0.0)
    with pytest.raises(SequenceError, match="no command"), \
            SequenceWriter(tmp_path / "c", small_meta()) as w:
        w.add_frame(1.0, rgb, None, pose, None, None)
    assert not any(p.name.startswith(("a", "b", "c", ".")) for p in tmp_path.iterdir())


def test_methods_that_need_commands_refuse_in_one_line(no_commands, tmp_path, capsys):
    from jaxcomp import pipeline
    from jaxcomp.data.bag import write_bag
    from jaxcomp.runtime.sources import SequenceSource

    seq = load_sequence(no_commands)
    with pytest.raises(SequenceError, match="has no commands"):
        pipeline.plan_from_sequence(seq, 0, np.array([0.1]))
    with pytest.raises(SequenceError, match="has no commands"):
        SequenceSource(no_commands)
    with pytest.raises(JaxcompError, match="has no commands"):
        write_bag(no_commands, tmp_path / "x.bag")
    for args in (["--methods", "cs"], ["--methods", "ours", "--poses", "kinematics"]):
        assert main(["eval", "offline", "--data", str(no_commands), "--delays", "1", "--no-lpips",
                     "--out", str(tmp_path / "r.json"), *args]) == 1
        line = _one_line(capsys.readouterr().err)
        assert line.startswith(f"jaxcomp: error: {no_commands}: the sequence has no commands")
    assert main(["train", "dynamics", "--data", str(no_commands), "--delays", "1",
                 "--out", str(tmp_path / "fit"), "--no-progress"]) == 1
    assert "the sequence has no commands" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "r.json").exists()


def test_recorded_pose_rows_serve_a_sequence_without_commands(no_commands):
    from jaxcomp import evaluation

    plan = evaluation.prepare([no_commands], evaluation.EvalConfig.of(
        delays=(1, 2), methods=("last", "ours", "ours-pushpull", "ours-telea"), no_lpips=True))
    assert plan.frames == [[0, 1]]


@pytest.mark.slow
def test_eval_offline_recorded_poses_on_the_teddy_frames(tmp_path, capsys):
    assert extract(TEDDY, tmp_path, "--K", TEDDY_K) == 0
    out = tmp_path / "r.json"
    assert main(["eval", "offline", "--data", str(tmp_path / "teddy"), "--delays", "1",
                 "--methods", "last,ours-pushpull,ours-telea", "--no-lpips", "--no-progress",
                 "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    psnr = {r["method"]: r["psnr"] for r in rows if r.get("delay") == 1}
    assert set(psnr) >= {"last", "ours-pushpull", "ours-telea"}, rows
    # The render at the recorded pose beats holding the last frame on real images.
    assert psnr["ours-pushpull"] > psnr["last"] + 1.0, psnr
