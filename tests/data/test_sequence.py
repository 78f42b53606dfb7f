"""The jaxcomp-sequence/1 format: poses helpers, writer/reader round trip, validator, check CLI."""

from __future__ import annotations

import csv
import json
import os
import stat
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxcomp._io import json_text
from jaxcomp.cli import main
from jaxcomp.data import sequence as seqmod
from jaxcomp.data.poses import (
    interpolate_poses,
    matrix_to_quat,
    orthonormalize,
    pose_from_tq,
    pose_to_tq,
    quat_to_matrix,
    slerp,
)
from jaxcomp.data.sequence import (
    FORMAT,
    SequenceMeta,
    SequenceWriter,
    load_sequence,
    validate_sequence,
)
from jaxcomp.errors import SequenceError


def _random_quats(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[:, 3:] < 0, -q, q)


def _angle(qa, qb):
    return 2 * np.arccos(np.clip(np.abs(np.sum(qa * qb, -1)), 0, 1))


# ---------------------------------------------------------------------------------------- poses


def test_quat_matrix_round_trip():
    q = _random_quats(500)
    R = quat_to_matrix(q)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat(R), q, atol=1e-12)
    # 180-degree rotations, where the trace-based formula is singular.
    for R1 in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R1)), R1, atol=1e-12)
    # Rotation by +90 degrees about z maps x to y; qw >= 0 convention.
    qz = matrix_to_quat(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]))
    np.testing.assert_allclose(qz, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    assert np.all(matrix_to_quat(quat_to_matrix(-q))[:, 3] >= 0)


def test_pose_tq_round_trip():
    q = _random_quats(10, seed=1)
    t = np.random.default_rng(2).normal(size=(10, 3))
    T = pose_from_tq(t, q)
    assert T.shape == (10, 4, 4)
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0, 0, 0, 1.0], (10, 4)))
    t2, q2 = pose_to_tq(T)
    np.testing.assert_allclose(t2, t, atol=0)
    np.testing.assert_allclose(q2, q, atol=1e-12)


def test_slerp_endpoints_midpoint_shortest_arc():
    q0, q1 = _random_quats(2, seed=3)
    np.testing.assert_allclose(slerp(q0, q1, 0.0), q0, atol=1e-12)
    assert _angle(slerp(q0, q1, 1.0), q1) < 1e-7
    mid = slerp(q0, q1, 0.5)
    np.testing.assert_allclose(_angle(q0, mid), _angle(mid, q1), atol=1e-9)
    np.testing.assert_allclose(_angle(q0, mid), _angle(q0, q1) / 2, atol=1e-9)
    # -q1 is the same rotation: slerp must take the same (short) path.
    np.testing.assert_allclose(np.abs(np.sum(slerp(q0, -q1, 0.3) * slerp(q0, q1, 0.3))), 1.0,
                               atol=1e-12)  # fmt: skip
    # Explicit: 0 -> 90 degrees about z, midpoint is 45 degrees.
    qa = np.array([0, 0, 0, 1.0])
    qb = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(slerp(qa, qb, 0.5), [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)],
                               atol=1e-12)  # fmt: skip
    # Nearly identical quaternions (the sin(theta) ~ 0 branch) stay unit and between.
    qc = qa + np.array([0, 0, 1e-12, 0])
    np.testing.assert_allclose(np.linalg.norm(slerp(qa, qc, 0.5)), 1.0, atol=1e-12)


def test_interpolate_poses():
    times = np.array([0.0, 1.0, 3.0])
    yaw = np.array([0.0, np.pi / 2, np.pi])
    q = np.stack([np.zeros(3), np.zeros(3), np.sin(yaw / 2), np.cos(yaw / 2)], -1)
    t = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0.0]])
    poses = pose_from_tq(t, q)
    out = interpolate_poses(times, poses, np.array([0.0, 0.5, 1.0, 2.0, 3.0]))
    np.testing.assert_allclose(out[[0, 2, 4]], poses, atol=1e-12)
    np.testing.assert_allclose(out[1, :3, 3], [0.5, 0, 0], atol=1e-12)
    np.testing.assert_allclose(out[3, :3, 3], [1, 1, 0], atol=1e-12)
    _, qo = pose_to_tq(out)
    yaw_o = 2 * np.arctan2(qo[:, 2], qo[:, 3])
    np.testing.assert_allclose(yaw_o, [0, np.pi / 4, np.pi / 2, 3 * np.pi / 4, np.pi], atol=1e-9)
    with pytest.raises(ValueError, match="outside"):
        interpolate_poses(times, poses, np.array([3.5]))
    with pytest.raises(ValueError, match="outside"):
        interpolate_poses(times, poses, np.array([-1e-9]))


def test_orthonormalize():
    R = quat_to_matrix(_random_quats(1, seed=4)[0])
    noisy = R + 1e-3 * np.random.default_rng(5).normal(size=(3, 3))
    Ro = orthonormalize(noisy)
    np.testing.assert_allclose(Ro.T @ Ro, np.eye(3), atol=1e-12)
    assert np.linalg.det(Ro) == pytest.approx(1.0)
    assert np.abs(Ro - R).max() < 5e-3
    np.testing.assert_allclose(orthonormalize(R), R, atol=1e-12)
    # A reflection is mapped to a proper rotation (det +1), not to itself.
    assert np.linalg.det(orthonormalize(np.diag([1.0, 1, -1]))) == pytest.approx(1.0)
    # The reference node's base->camera matrix (REFERENCE.md) is close to a rotation.
    M = np.array([[0, -1, 0], [-0.05, 0, -0.9987], [0.9987, 0, -0.05]])
    assert np.abs(orthonormalize(M) - M).max() < 2e-3


# ------------------------------------------------------------------------------- round trips


def test_round_trip_png(tmp_path, make_sequence):
    path, frames = make_sequence(tmp_path / "seq", n=5)
    assert sorted(os.listdir(tmp_path)) == ["seq"]  # no partial dir left
    seq = load_sequence(path)
    assert len(seq) == 5 and seq.has_depth
    assert seq.meta.name == "tiny" and seq.meta.source == {"kind": "test"}
    np.testing.assert_array_equal(seq.timestamps, [f[0] for f in frames])
    np.testing.assert_allclose(seq.poses, np.stack([f[3] for f in frames]), atol=1e-9, rtol=0)
    np.testing.assert_array_equal(seq.frame_commands, [[f[4], f[5]] for f in frames])
    for i, (ts, rgb, depth, _pose, v, om) in enumerate(frames):
        np.testing.assert_array_equal(seq.rgb(i), rgb)
        d = seq.depth(i)
        assert d.dtype == np.float32 and d.shape == depth.shape
        # Whole millimetres survive exactly.
        np.testing.assert_array_equal(np.round(d.astype(np.float64) * 1000),
                                      np.round(depth.astype(np.float64) * 1000))  # fmt: skip
        np.testing.assert_allclose(d, depth, atol=1e-6)
        fr = seq[i]
        assert fr.index == i and fr.timestamp == ts and fr.v == v and fr.omega == om
        np.testing.assert_array_equal(fr.rgb, rgb)
    assert seq[-1].index == 4
    with pytest.raises(IndexError):
        seq.rgb(5)
    times, values = seq.commands()
    assert times.shape == (15,) and values.shape == (15, 2)
    np.testing.assert_array_equal(times, frames[0][0] + np.arange(15) * 0.05)
    np.testing.assert_array_equal(values[:, 0], 0.1 * np.arange(15))
    meta2 = SequenceMeta.from_json(json.loads((path / "sequence.json").read_text()))
    assert meta2 == seq.meta
    assert validate_sequence(path) == []


def test_round_trip_jpeg_no_depth_no_commands(tmp_path, make_sequence):
    # Smooth images: JPEG error is small on them, unlike on noise.
    path = tmp_path / "j"
    meta = seqmod.SequenceMeta(**{**_meta_kwargs(), "width": 64, "height": 48})
    yy, xx = np.mgrid[0:48, 0:64]
    rgb = np.stack([xx * 3, yy * 4, (xx + yy) * 2], -1).astype(np.uint8)
    with SequenceWriter(path, meta, rgb_format="jpg", jpeg_quality=95) as w:
        w.add_frame(0.0, rgb, None, np.eye(4), 0.3, 0.0)
        w.add_frame(0.1, rgb[::-1].copy(), None, np.eye(4), 0.4, 0.1)
    seq = load_sequence(path)
    assert not seq.has_depth and seq.depth(0) is None and seq[0].depth is None
    assert not (path / "commands.csv").exists() and not (path / "depth").exists()
    assert seq.rgb_path(0).suffix == ".jpg"
    err = np.abs(seq.rgb(1).astype(int) - rgb[::-1]).mean()
    assert 0 < err < 2.0
    times, values = seq.commands()  # falls back to the per-frame commands
    np.testing.assert_array_equal(times, [0.0, 0.1])
    np.testing.assert_array_equal(values, [[0.3, 0.0], [0.4, 0.1]])
    assert validate_sequence(path) == []


def test_depth_unknowns_stored_as_zero(tmp_path, make_meta):
    meta = make_meta(4, 2)
    depth = np.array([[np.nan, np.inf, -1.0, 0.0], [70.0, 0.0004, 0.0006, 1.5]], np.float32)
    with SequenceWriter(tmp_path / "s", meta) as w:
        w.add_frame(0.0, np.zeros((2, 4, 3), np.uint8), depth, np.eye(4), 0, 0)
    raw = cv2.imread(str(tmp_path / "s" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, [[0, 0, 0, 0], [0, 0, 1, 1500]])


def test_lazy_reader_decodes_nothing_until_asked(tiny_sequence, monkeypatch):
    calls = []
    real = cv2.imdecode

    def counting_imdecode(buf, flags):
        calls.append(bytes(buf[:8]))
        return real(buf, flags)

    monkeypatch.setattr(cv2, "imdecode", counting_imdecode)
    seq = load_sequence(tiny_sequence)
    len(seq), seq.poses, seq.timestamps, seq.commands()
    assert calls == []
    seq.rgb(2)
    assert calls == [(tiny_sequence / "rgb" / "000002.png").read_bytes()[:8]]
    seq.depth(1)
    assert len(calls) == 2


# ---------------------------------------------------------------------------------- writer


def test_writer_exception_leaves_nothing(tmp_path, make_meta):
    with pytest.raises(RuntimeError, match="boom"):
        with SequenceWriter(tmp_path / "s", make_meta()) as w:
            w.add_frame(0.0, np.zeros((24, 32, 3), np.uint8), None, np.eye(4), 0, 0)
            assert any(p.name.startswith(".s.partial-") for p in tmp_path.iterdir())
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_written_sequence_has_the_usual_permissions(tmp_path, make_sequence, make_meta):
    old = os.umask(0o022)
    try:
        p, _ = make_sequence(tmp_path / "s", n=1)
    finally:
        os.umask(old)
    modes = {q.relative_to(p).as_posix(): stat.S_IMODE(q.stat().st_mode)
             for q in [p, *p.rglob("*")]}  # fmt: skip
    assert modes["."] == 0o755 and modes["rgb"] == 0o755
    assert modes["sequence.json"] == modes["frames.csv"] == modes["rgb/000000.png"] == 0o644
    # sequence.json in the one JSON layout of jaxcomp (jaxcomp._io.write_json)
    assert (p / "sequence.json").read_text() == json_text(make_meta(32, 24).to_json())


def test_writer_refuses_bad_input(tmp_path, make_meta, make_sequence):
    meta = make_meta()
    img = np.zeros((24, 32, 3), np.uint8)
    with pytest.raises(SequenceError, match="frame 1: non-monotonic"):
        with SequenceWriter(tmp_path / "a", meta) as w:
            w.add_frame(1.0, img, None, np.eye(4), 0, 0)
            w.add_frame(1.0, img, None, np.eye(4), 0, 0)
    with pytest.raises(SequenceError, match="rgb must be uint8"):
        with SequenceWriter(tmp_path / "b", meta) as w:
            w.add_frame(1.0, img[:, :16], None, np.eye(4), 0, 0)
    bad_pose = np.eye(4)
    bad_pose[0, 0] = 2.0
    with pytest.raises(SequenceError, match="not a proper rotation"):
        with SequenceWriter(tmp_path / "c", meta) as w:
            w.add_frame(1.0, img, None, bad_pose, 0, 0)
    with pytest.raises(SequenceError, match="no frames"):
        with SequenceWriter(tmp_path / "d", meta):
            pass
    assert list(tmp_path.iterdir()) == []
    make_sequence(tmp_path / "e", n=1)
    with pytest.raises(SequenceError, match="already exists"):
        SequenceWriter(tmp_path / "e", meta)
    with SequenceWriter(tmp_path / "e", meta, overwrite=True) as w:
        w.add_frame(5.0, img, None, np.eye(4), 0, 0)
    assert load_sequence(tmp_path / "e").timestamps.tolist() == [5.0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e"]


# ------------------------------------------------------------------------------- validator


def _meta_kwargs():
    return dict(name="x", stage="early", rate_hz=16.0, width=32, height=24,
                K=np.array([[40.0, 0, 15.5], [0, 40, 11.5], [0, 0, 1]]), depth_scale=1000.0,
                depth_range=(0.2, 20.0), T_base_camera=np.eye(4))  # fmt: skip


def _edit_json(path: Path, **changes):
    f = path / "sequence.json"
    d = json.loads(f.read_text())
    for k, v in changes.items():
        if v is None:
            d.pop(k)
        else:
            d[k] = v
    f.write_text(json.dumps(d))


def _edit_frames(path: Path, fn):
    f = path / "frames.csv"
    with open(f, newline="") as fh:
        rows = list(csv.reader(fh))
    rows = fn(rows)
    with open(f, "w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows(rows)


def _set(row: int, col: str, value: str):
    j = seqmod.FRAMES_HEADER.index(col)

    def fn(rows):
        rows[row + 1][j] = value
        return rows

    return fn


def _one_error(path, pattern, check_images=True):
    errors = validate_sequence(path, check_images=check_images)
    assert len(errors) == 1, errors
    assert pattern in errors[0], errors[0]
    with pytest.raises(SequenceError):
        load_sequence(path)
    return errors[0]


def test_valid_sequence_has_no_errors(tiny_sequence):
    assert validate_sequence(tiny_sequence) == []


def test_missing_files(tmp_path, make_sequence):
    assert "missing sequence directory" in validate_sequence(tmp_path / "nope")[0]
    p, _ = make_sequence(tmp_path / "a")
    (p / "sequence.json").unlink()
    assert _one_error(p, "missing file").startswith(str(p / "sequence.json"))
    p, _ = make_sequence(tmp_path / "b")
    (p / "frames.csv").unlink()
    assert _one_error(p, "missing file").startswith(str(p / "frames.csv"))
    p, _ = make_sequence(tmp_path / "c")
    (p / "rgb" / "000002.png").unlink()
    e = _one_error(p, "missing rgb image (frame 2)")
    assert e.startswith(str(p / "rgb" / "000002.png"))
    p, _ = make_sequence(tmp_path / "d")
    (p / "depth" / "000001.png").unlink()
    _one_error(p, "missing depth image (frame 1)")


def test_format_string(tiny_sequence):
    _edit_json(tiny_sequence, format="jaxcomp-sequence/2")
    e = _one_error(tiny_sequence, "unknown format 'jaxcomp-sequence/2'")
    assert e.startswith(str(tiny_sequence / "sequence.json"))
    _edit_json(tiny_sequence, format=None)
    _one_error(tiny_sequence, "missing 'format'")
    (tiny_sequence / "sequence.json").write_text("{not json")
    _one_error(tiny_sequence, "invalid JSON")


def test_bad_headers(tiny_sequence):
    _edit_frames(tiny_sequence, lambda rows: [["index", "time", *rows[0][2:]], *rows[1:]])
    _one_error(tiny_sequence, "frames.csv: bad header")
    _edit_frames(tiny_sequence, lambda rows: [list(seqmod.FRAMES_HEADER), *rows[1:]])
    assert validate_sequence(tiny_sequence) == []
    (tiny_sequence / "commands.csv").write_text("t,v,w\n0,0,0\n")
    _one_error(tiny_sequence, "commands.csv: bad header")


def test_non_monotonic_timestamp_names_frame(tiny_sequence):
    ts = load_sequence(tiny_sequence).timestamps
    _edit_frames(tiny_sequence, _set(2, "timestamp", repr(float(ts[1]) - 0.001)))
    _one_error(tiny_sequence, "frame 2: non-monotonic timestamp")


def test_nan_in_pose(tiny_sequence):
    _edit_frames(tiny_sequence, _set(3, "ty", "nan"))
    _one_error(tiny_sequence, "frame 3: NaN/inf in pose")


def test_inf_in_pose(tiny_sequence):
    _edit_frames(tiny_sequence, _set(0, "qw", "inf"))
    _one_error(tiny_sequence, "frame 0: NaN/inf in pose")


def test_non_unit_quaternion(tiny_sequence):
    _edit_frames(tiny_sequence, _set(1, "qw", "5"))
    _one_error(tiny_sequence, "frame 1: non-unit quaternion")


def test_wrong_image_size(tiny_sequence):
    f = tiny_sequence / "rgb" / "000001.png"
    cv2.imwrite(str(f), np.zeros((10, 20, 3), np.uint8))
    e = _one_error_images_only(tiny_sequence, "wrong image size 20x10 (sequence.json says 32x24)")
    assert e.startswith(str(f))
    seq = load_sequence(tiny_sequence)  # size is not known until decoded ...
    with pytest.raises(SequenceError, match="wrong image size"):
        seq.rgb(1)  # ... and then it is refused


def test_depth_must_be_16_bit(tiny_sequence):
    f = tiny_sequence / "depth" / "000000.png"
    cv2.imwrite(str(f), np.zeros((24, 32), np.uint8))
    e = _one_error_images_only(tiny_sequence, "depth image must be 16-bit single channel")
    assert e.startswith(str(f))
    with pytest.raises(SequenceError, match="16-bit"):
        load_sequence(tiny_sequence).depth(0)


def test_undecodable_image(tiny_sequence):
    (tiny_sequence / "rgb" / "000003.png").write_bytes(b"\x89PNG truncated")
    _one_error_images_only(tiny_sequence, "cannot decode rgb image (frame 3)")


def _one_error_images_only(path, pattern):
    assert validate_sequence(path, check_images=False) == []
    errors = validate_sequence(path)
    assert len(errors) == 1, errors
    assert pattern in errors[0], errors[0]
    return errors[0]


@pytest.mark.parametrize(
    "change, pattern",
    [
        ({"K": [[0, 0, 1], [0, 40, 1], [0, 0, 1]]}, "invalid K"),
        ({"K": [[40, 0, 1], [0, 40, 1]]}, "invalid K"),
        ({"K": [[40, 0, 1], [0, 40, 1], [0, 0, 2]]}, "invalid K"),
        ({"stage": "ripe"}, "bad stage 'ripe'"),
        ({"depth_scale": 0}, "depth_scale must be > 0"),
        ({"depth_scale": -1000}, "depth_scale must be > 0"),
        ({"width": 0}, "width must be a positive integer"),
        ({"rate_hz": "fast"}, "rate_hz must be a positive number"),
        ({"depth_range": [5, 1]}, "depth_range"),
        ({"T_base_camera": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
         "T_base_camera rotation"),
        ({"name": None}, "missing key 'name'"),
    ],
)
def test_bad_metadata(tiny_sequence, change, pattern):
    _edit_json(tiny_sequence, **change)
    e = _one_error(tiny_sequence, pattern, check_images=False)
    assert e.startswith(str(tiny_sequence / "sequence.json"))
    with pytest.raises(SequenceError, match="sequence.json"):
        SequenceMeta.from_json(json.loads((tiny_sequence / "sequence.json").read_text()))


def test_several_problems_listed_one_per_line(tiny_sequence):
    _edit_json(tiny_sequence, stage="ripe", depth_scale=0)
    _edit_frames(tiny_sequence, _set(1, "tx", "nan"))
    errors = validate_sequence(tiny_sequence)
    assert len(errors) == 3 and all("\n" not in e for e in errors)
    with pytest.raises(SequenceError, match=r"and 2 more problems"):
        load_sequence(tiny_sequence)


def test_meta_json_round_trip(make_meta):
    m = make_meta()
    d = m.to_json()
    assert d["format"] == FORMAT
    assert json.loads(json.dumps(d)) == d
    m2 = SequenceMeta.from_json(d)
    assert m2 == m
    np.testing.assert_array_equal(m2.K, m.K)
    assert m2.K.dtype == np.float64 and m2.T_base_camera.shape == (4, 4)


# ------------------------------------------------------------------------------------- CLI


def test_check_cli(tmp_path, make_sequence, capsys):
    good, _ = make_sequence(tmp_path / "good", n=3, commands=True)
    nodepth, _ = make_sequence(tmp_path / "nodepth", n=2, depth=False, commands=False)
    assert main(["check", str(good), str(nodepth)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [
        f"OK {good}: 3 frames, 32x24, depth yes, commands 9",
        f"OK {nodepth}: 2 frames, 32x24, depth no, commands 0",
    ]
    bad, _ = make_sequence(tmp_path / "bad", n=3)
    _edit_frames(bad, _set(1, "qx", "nan"))
    assert main(["check", str(good), str(bad)]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("OK ")
    assert len(out) == 2 and "frame 1: NaN/inf in pose" in out[1]
    assert main(["check", str(tmp_path / "missing")]) == 1


def test_malformed_rows(tiny_sequence, make_sequence, tmp_path):
    _edit_frames(tiny_sequence, _set(2, "tx", "abc"))
    _one_error(tiny_sequence, "frame 2: tx 'abc' is not a number")
    p, _ = make_sequence(tmp_path / "short")
    _edit_frames(p, lambda rows: [*rows[:2], rows[2][:5], *rows[3:]])
    _one_error(p, "line 3: 5 fields, expected 13")
    p, _ = make_sequence(tmp_path / "idx")
    _edit_frames(p, _set(1, "index", "7"))
    _one_error(p, "index 7 should be 1")
    p, _ = make_sequence(tmp_path / "cmd")
    (p / "commands.csv").write_text("timestamp,v,omega\n1,0,0\n0.5,0,0\n")
    _one_error(p, "commands.csv: line 3: non-monotonic timestamp")


def test_unvalidated_load_reports_missing_image_on_access(tiny_sequence):
    (tiny_sequence / "rgb" / "000001.png").unlink()
    seq = load_sequence(tiny_sequence, validate=False)
    assert len(seq) == 4
    with pytest.raises(SequenceError, match="000001.png: missing rgb image"):
        seq.rgb(1)
    np.testing.assert_array_equal(seq.rgb(0).shape, (24, 32, 3))


def test_terrain_is_optional_validated_and_round_trips(tiny_sequence, tmp_path):
    # Absent: None, and not written. Present: read back as written.
    assert load_sequence(tiny_sequence).meta.terrain is None
    assert "terrain" not in json.loads((tiny_sequence / "sequence.json").read_text())
    meta = SequenceMeta(**_meta_kwargs(), terrain="soy_2026-field.3")
    assert meta.to_json()["terrain"] == "soy_2026-field.3"
    assert SequenceMeta.from_json(meta.to_json()).terrain == "soy_2026-field.3"
    for bad in ("two words", "a/b", "", "x" * 65):
        with pytest.raises(ValueError, match="terrain must match"):
            SequenceMeta(**_meta_kwargs(), terrain=bad)
    _edit_json(tiny_sequence, terrain="not/a name")
    _one_error(tiny_sequence, "'terrain' must be a name matching")


def test_synth_and_extract_write_the_terrain(tmp_path):
    from jaxcomp.data.bag import ExtractConfig, extract_bag, write_bag

    out = tmp_path / "s"
    assert main(["synth", "--stage", "early", "--frames", "3", "--size", "48x28",
                 "--terrain", "clay", "--out", str(out), "--no-progress"]) == 0
    assert load_sequence(out).meta.terrain == "clay"
    bag = write_bag(out, tmp_path / "s.bag")
    seq = extract_bag(bag, tmp_path / "ex", ExtractConfig(preset="terrasentia", terrain="loam"),
                      progress=False)
    assert load_sequence(seq).meta.terrain == "loam"
    with pytest.raises(ValueError, match="terrain must be a string matching"):
        ExtractConfig(terrain="two words")
