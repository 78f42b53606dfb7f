"""Setting domains (jaxcomp.domains) and the output helpers of jaxcomp._io."""

from __future__ import annotations

import argparse
import dataclasses
import os
import stat

import numpy as np
import pytest

from jaxcomp import _io
from jaxcomp.domains import arg_type, check_fields, domain_of, setting
from jaxcomp.errors import JaxcompError


@dataclasses.dataclass(frozen=True)
class Cfg:
    steps: int = setting(10, ge=1)
    gamma: float | None = setting(None, gt=0.0)
    frac: float = setting(0.5, gt=0.0, le=1.0)
    mode: str = setting("a", choices=("a", "b"))
    delays: tuple[int, ...] = setting((1, 5), ge=1, sequence=True)

    def __post_init__(self):
        check_fields(self)


@pytest.mark.parametrize("kw, msg", [
    ({"steps": 0}, "steps must be an integer >= 1, got 0"),
    ({"steps": 2.5}, "steps must be an integer >= 1, got 2.5"),
    ({"gamma": 0.0}, "gamma must be a finite number > 0, got 0"),
    ({"gamma": float("nan")}, "gamma must be a finite number > 0, got nan"),
    ({"gamma": np.float64(-0.1)}, "gamma must be a finite number > 0, got -0.1"),
    ({"frac": 1.5}, r"frac must be a finite number in \(0, 1\], got 1.5"),
    ({"mode": "c"}, "mode must be one of a, b, got 'c'"),
    ({"delays": ()}, "delays must list at least one value"),
    ({"delays": (1, 0)}, "delays must be an integer >= 1, got 0"),
])
def test_dataclass_refuses_values_outside_their_domain(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Cfg(**kw)


def test_dataclass_accepts_values_inside_and_none_where_optional():
    c = Cfg(steps=1, gamma=None, frac=1.0, mode="b", delays=(3,))
    assert c.steps == 1 and c.frac == 1.0
    assert domain_of(Cfg, "frac").describe() == "a finite number in (0, 1]"


def test_argparse_derives_its_checks_from_the_dataclass(capsys):
    p = argparse.ArgumentParser(prog="x")
    p.add_argument("--steps", type=arg_type(Cfg, "steps"))
    p.add_argument("--delays", type=arg_type(Cfg, "delays"), nargs="+")
    assert p.parse_args(["--steps", "3", "--delays", "1", "2"]).delays == [1, 2]
    for argv, msg in ((["--steps", "0"], "argument --steps: must be an integer >= 1, got 0"),
                      (["--steps", "x"], "argument --steps: must be an integer >= 1, got 'x'"),
                      (["--delays", "1", "-1"], "argument --delays: must be an integer >= 1")):
        with pytest.raises(SystemExit) as e:
            p.parse_args(argv)
        assert e.value.code == 2
        assert msg in capsys.readouterr().err


def test_outputs_get_the_usual_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        f = _io.write_json(tmp_path / "a" / "r.json", {"x": float("nan"), "y": np.float32(2)})
        assert stat.S_IMODE(f.stat().st_mode) == 0o644
        assert f.read_text() == '{\n  "x": null,\n  "y": 2.0\n}\n'
        with _io.staged_dir(tmp_path / "out") as d:
            (d / "f.txt").write_text("1")
        assert stat.S_IMODE((tmp_path / "out").stat().st_mode) == 0o755
    finally:
        os.umask(old)


def test_staged_dir_is_all_or_nothing(tmp_path):
    out = tmp_path / "out"
    with _io.staged_dir(out) as d:
        (d / "a").write_text("first")
    with pytest.raises(RuntimeError), _io.staged_dir(out) as d:
        (d / "a").write_text("second")
        raise RuntimeError("fails half way")
    assert (out / "a").read_text() == "first"  # the old output survives a failed run
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # and no temporary is left
    with pytest.raises(JaxcompError, match="exists already"), _io.staged_dir(out, replace=False):
        pass


def test_check_output_refuses_before_work(tmp_path):
    (tmp_path / "file").write_text("x")
    (tmp_path / "dir").mkdir()
    with pytest.raises(JaxcompError, match="existing folder"):
        _io.check_output(tmp_path / "dir", "file")
    with pytest.raises(JaxcompError, match="existing file"):
        _io.check_output(tmp_path / "file", "dir")
    with pytest.raises(JaxcompError, match="which is a file"):
        _io.check_output(tmp_path / "file" / "r.json")
    with pytest.raises(JaxcompError, match="must end in .bag"):
        _io.check_output(tmp_path / "x.notbag", suffixes=(".bag",))
    assert _io.check_output(tmp_path / "new" / "r.json") == tmp_path / "new" / "r.json"
