"""The options that ``jaxcomp replay``, ``jaxcomp ros`` and ``jaxcomp demo`` share
(:mod:`jaxcomp.cli.runtime_options`): one definition, ros's own link defaults and help, one
``--dynamics`` check. Parsing only: nothing compiles or runs."""

from __future__ import annotations

import argparse
import ast
import inspect

import pytest

from jaxcomp.cli import demo, main, replay, ros, runtime_options
from jaxcomp.cli.runtime_options import (
    GRAPH_OPTIONS,
    LINK_OPTIONS,
    TOPIC_OPTIONS,
    graph_spec,
    runtime_kwargs,
)
from jaxcomp.graph import GraphSpec

# Every shared option given, with values that differ from the defaults.
GIVEN = ["--preset", "terrasentia", "--topics", "image=/cam", "odom=/odom", "--stage", "late",
         "--terrain", "row_1", "--fps", "15", "--delay-ms", "100", "--skip", "3",
         "--odom-delay-ms", "20", "--depth", "net", "--depth-short-side", "28",
         "--inpaint", "none", "--gamma", "0.5", "--mu", "0.9", "--eta", "0.8", "--adapt"]


def _parser(module) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"jaxcomp {module.__name__.rsplit('.', 1)[1]}")
    module.configure(parser)
    return parser


def _replay(argv: list[str]) -> argparse.Namespace:
    return _parser(replay).parse_args(["src.bag", "--out", "o", *argv])


def _ros(argv: list[str]) -> argparse.Namespace:
    return _parser(ros).parse_args(argv)


@pytest.mark.parametrize("argv", [[], GIVEN], ids=["defaults", "given"])
def test_replay_and_ros_parse_the_graph_and_topic_options_alike(argv):
    a, b = _replay(argv), _ros(argv)
    for dest in TOPIC_OPTIONS + GRAPH_OPTIONS:
        assert getattr(a, dest) == getattr(b, dest), dest
    ka, kb = runtime_kwargs(a), runtime_kwargs(b)
    # The topic and link fields, and the graph's as one GraphSpec (the configs embed it).
    assert set(ka) == set(kb) == {*TOPIC_OPTIONS, *LINK_OPTIONS, "graph"}
    assert ka["graph"] == kb["graph"] == graph_spec(a) == graph_spec(b)
    if argv:  # given values are the same for the link too; the defaults differ (next test)
        assert ka == kb
        assert ka["topics"].image == "/cam" and ka["graph"].depth_short_side == 28
        assert ka["graph"] == GraphSpec(depth="net", depth_short_side=28, inpaint="none",
                                        gamma=0.5, mu=0.9, eta=0.8, adapt=True)
    else:
        assert ka["graph"] == GraphSpec()


def test_link_defaults_and_help_are_the_commands_own(monkeypatch):
    a, b = _replay([]), _ros([])
    assert (a.delay_ms, a.skip, a.odom_delay_ms, a.fps) == (250.0, 5, None, 30.0)
    assert (b.delay_ms, b.skip, b.odom_delay_ms, b.fps) == (0.0, 0, None, 30.0)
    monkeypatch.setenv("COLUMNS", "200")  # one help text per line: the checks are of content
    ros_help, replay_help = _parser(ros).format_help(), _parser(replay).format_help()
    assert "on top of the live link's (default 0: none)" in ros_help
    assert "by the emulated link (default 0)" in ros_help
    assert "topics and camera mount of a robot" in ros_help and "bag topics" not in ros_help
    assert "one-way delay of the video in ms (default 250)" in replay_help
    assert "frames skipped between sent frames (default 5)" in replay_help
    assert "a bag's crop stage" in replay_help


def test_demo_takes_the_link_and_graph_options_without_fps_or_depth_net():
    args = _parser(demo).parse_args(["--mu", "0.7", "--delay-ms", "100"])
    kwargs = runtime_kwargs(args)
    # Its own --stage is not the helpers' (no preset, topics or terrain either).
    assert set(kwargs) == {*LINK_OPTIONS, "graph"} - {"fps"}
    assert not hasattr(args, "depth_short_side")
    g = kwargs["graph"]
    assert (g.mu, g.eta, kwargs["delay_ms"], kwargs["skip"]) == (0.7, 1.0, 100.0, 5)


def test_ranges_are_the_configs():
    for module, argv in ((replay, ["src.bag", "--out", "o"]), (ros, [])):
        with pytest.raises(SystemExit):
            _parser(module).parse_args([*argv, "--delay-ms", "-1"])


@pytest.mark.parametrize("command", [["replay", "SRC", "--out", "OUT"], ["ros"],
                                     ["demo", "--out", "OUT"]], ids=lambda c: c[0])
@pytest.mark.parametrize("gain", ["--mu", "--eta"])
def test_dynamics_with_a_gain_is_one_line_usage_error(command, gain, tmp_path, capsys):
    # Refused before any work: the source, the topics and --out are never looked at.
    argv = [str(tmp_path / w.lower()) if w in ("SRC", "OUT") else w for w in command]
    assert main([*argv, "--dynamics", str(tmp_path / "d.json"), gain, "0.9"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith(f"jaxcomp {command[0]}: error: --dynamics excludes --mu and --eta")
    assert list(tmp_path.iterdir()) == []


def test_help_texts_for_an_option_not_in_the_group_are_refused():
    with pytest.raises(ValueError, match="delay"):
        runtime_options.add_graph_options(argparse.ArgumentParser(), object,
                                          help_texts={"delay": "x"})


def test_no_private_argparse_api():
    private = {"_add_action", "_actions", "_option_string_actions", "_registries"}
    for module in (replay, ros, demo, runtime_options):
        tree = ast.parse(inspect.getsource(module))
        used = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)} & private
        assert not used, f"{module.__name__} uses argparse's private {sorted(used)}"
