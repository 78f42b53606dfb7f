"""sequence.json's optional "robot" block: the wheel geometry (wheelbase, track)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from jaxcomp.cli import main
from jaxcomp.data.sequence import (
    RobotGeometry,
    SequenceMeta,
    SequenceWriter,
    load_sequence,
    validate_sequence,
)
from jaxcomp.errors import SequenceError


def _meta(**kw) -> SequenceMeta:
    return SequenceMeta(name="x", stage="early", rate_hz=16.0, width=32, height=24,
                        K=np.array([[40.0, 0, 15.5], [0, 40, 11.5], [0, 0, 1]]),
                        depth_scale=1000.0, depth_range=(0.2, 20.0), T_base_camera=np.eye(4),
                        **kw)


def _set_robot(seq: Path, robot) -> None:
    f = seq / "sequence.json"
    d = json.loads(f.read_text())
    d["robot"] = robot
    f.write_text(json.dumps(d))


def test_robot_is_optional_and_round_trips(tiny_sequence, tmp_path):
    assert load_sequence(tiny_sequence).meta.robot is None  # earlier sequences stay valid
    assert "robot" not in json.loads((tiny_sequence / "sequence.json").read_text())
    meta = _meta(robot={"wheelbase_m": 0.29, "track_m": 0.26})
    assert meta.robot == RobotGeometry(0.29, 0.26)
    assert meta.to_json()["robot"] == {"wheelbase_m": 0.29, "track_m": 0.26}
    assert SequenceMeta.from_json(meta.to_json()) == meta
    with SequenceWriter(tmp_path / "s", meta) as w:
        w.add_frame(0.0, np.zeros((24, 32, 3), np.uint8), None, np.eye(4), 0.0, 0.0)
    assert load_sequence(tmp_path / "s").meta.robot == RobotGeometry(0.29, 0.26)
    _set_robot(tiny_sequence, None)  # null is "unknown", like absent
    assert validate_sequence(tiny_sequence) == []


@pytest.mark.parametrize("robot, why", [
    ({"wheelbase_m": 0.29}, "missing 'track_m'"),
    ({"wheelbase_m": 0.29, "track_m": 0.0}, "track_m 0.0"),
    ({"wheelbase_m": -1, "track_m": 0.26}, "wheelbase_m -1"),
    ({"wheelbase_m": "0.29", "track_m": 0.26}, "wheelbase_m '0.29'"),
    ({"wheelbase_m": True, "track_m": 0.26}, "wheelbase_m True"),
    ({"wheelbase_m": 0.29, "track_m": 0.26, "wheel_radius_m": 0.086},
     "unknown key 'wheel_radius_m'"),
    ([0.29, 0.26], "got list"),
])
def test_malformed_robot_is_refused_in_one_line(tiny_sequence, robot, why, capsys):
    _set_robot(tiny_sequence, robot)
    errors = validate_sequence(tiny_sequence)
    assert len(errors) == 1, errors
    assert "'robot' must be" in errors[0] and why in errors[0], errors[0]
    with pytest.raises(SequenceError, match="'robot' must be") as e:
        load_sequence(tiny_sequence)
    assert "\n" not in str(e.value)
    assert main(["check", str(tiny_sequence)]) == 1
    out = capsys.readouterr()
    lines = [ln for ln in (out.out + out.err).splitlines() if "'robot'" in ln]
    assert len(lines) == 1 and why in lines[0], out


def test_non_finite_values_are_refused():
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="must be a finite number > 0"):
            RobotGeometry(bad, 0.26)
    # JSON has no NaN literal, but Python's json module reads one.
    d = _meta().to_json()
    d["robot"] = {"wheelbase_m": float("nan"), "track_m": 0.26}
    with pytest.raises(SequenceError, match="'robot' must be"):
        SequenceMeta.from_json(d)
