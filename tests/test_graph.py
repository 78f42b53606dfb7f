"""jaxcomp.graph: the one assembly layer (spec -> PipelineConfig, params, provenance)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxcomp import graph, pipeline
from jaxcomp.errors import CheckpointError, ConfigError
from jaxcomp.graph import GraphSpec, build, load

ROOT = Path(__file__).resolve().parents[1]


class _Meta:
    name, stage, terrain = "drive-a", "middle", "soy"


def _dynamics(tmp_path, gamma=2e-5):
    path = tmp_path / "dynamics.json"
    path.write_text(json.dumps({
        "format": "jaxcomp-dynamics/1", "config": {"group_by": "terrain"},
        "groups": {"default": {"mu": 1.1, "eta": 1.2},
                   "soy": {"mu": 0.8, "eta": 0.7, "gamma": gamma}}}))
    return path


def test_the_default_gamma_is_the_pipelines():
    assert graph.DEFAULT_GAMMA == pipeline.DEFAULT_GAMMA  # graph's copy imports without jax
    assert float(pipeline.gamma_of(pipeline.default_params(None))) == pytest.approx(1e-5)


def test_precedence_of_gamma_mu_and_eta(tmp_path):
    dyn = str(_dynamics(tmp_path))
    # No file, no filler: the spec's gains and the default gamma.
    g = build(GraphSpec(inpaint="none", mu=0.9, eta=1.3), 24, 32)
    assert g.gains == (0.9, 1.3) and g.provenance["gamma_from"] == "default"
    assert float(pipeline.gamma_of(g.params)) == pytest.approx(graph.DEFAULT_GAMMA)
    np.testing.assert_allclose(pipeline.slip_gains(g.params), (0.9, 1.3), rtol=1e-6)
    # The file's group for the stream, and its gamma.
    g = build(GraphSpec(inpaint="none", dynamics=dyn), 24, 32, _Meta())
    assert g.gains == (0.8, 0.7) and g.provenance["dynamics"]["group"] == "soy"
    assert g.provenance["gamma_from"] == "dynamics"
    assert float(pipeline.gamma_of(g.params)) == pytest.approx(2e-5)
    # A stream in no group takes the file's default group (and no gamma from it).
    g = build(GraphSpec(inpaint="none", dynamics=dyn), 24, 32, None)
    assert g.gains == (1.1, 1.2) and g.provenance["gamma_from"] == "default"
    # An explicit gamma wins over the file's.
    g = build(GraphSpec(inpaint="none", dynamics=dyn, gamma=3e-3), 24, 32, _Meta())
    assert g.provenance["gamma_from"] == "given"
    assert float(pipeline.gamma_of(g.params)) == pytest.approx(3e-3)


def test_the_shipped_filler_gamma_wins_over_the_file(tmp_path):
    # The default filler is push-pull (issue 23); "shipped" names the package's network.
    assert graph.resolve_inpainter(None) is None
    shipped = graph.resolve_inpainter("shipped")
    if shipped is None:
        pytest.fail("the package ships no inpainter (jaxcomp/weights/inpaint_small)")
    dyn = str(_dynamics(tmp_path))
    assert build(GraphSpec(dynamics=dyn), 36, 64, _Meta()).config.hole_fill == "push_pull"
    g = build(GraphSpec(dynamics=dyn, inpaint="shipped"), 36, 64, _Meta(), warn=lambda m: None)
    assert g.config.hole_fill == "net" and g.config.inpaint_model == shipped.model
    assert g.provenance["hole_fill"]["source"] == "shipped"
    assert g.gains == (0.8, 0.7)  # the file still gives mu and eta
    if shipped.gamma is not None:
        assert g.provenance["gamma_from"] == "inpainter"
        assert float(pipeline.gamma_of(g.params)) == pytest.approx(shipped.gamma, rel=1e-6)
    assert g.with_hole_fill("push_pull").inpaint_model is None
    raw = g.with_hole_fill("none", bg_color=(0.0, 1.0, 0.0))
    assert raw.hole_fill == "none" and raw.bg_color == (0.0, 1.0, 0.0)


def test_spec_settings_reach_the_pipeline_config():
    from jaxcomp.fill import DepthFill

    fill = DepthFill(sky="drop")
    g = build(GraphSpec(inpaint="none", attitude="damped", attitude_tau=0.2, radius="paper",
                        footprint=2.5, depth_fill=fill), 24, 32, lowering="scatter")
    c = g.config
    assert (c.height, c.width, c.attitude, c.attitude_tau, c.radius_rule) == (
        24, 32, "damped", 0.2, "paper")
    assert (c.footprint_px, c.depth_fill, c.lowering, c.hole_fill) == (
        2.5, fill, "scatter", "push_pull")
    # The offline oracle is a mode of the one rollout: the plan carries the recorded attitude.
    assert build(GraphSpec(inpaint="none", attitude="recorded"), 24, 32).config.attitude == \
        "recorded"


def test_ground_attitude_needs_the_robot_and_takes_its_settings():
    from types import SimpleNamespace

    from jaxcomp.data.sequence import RobotGeometry
    from jaxcomp.errors import ConfigError

    with pytest.raises(ConfigError, match="--attitude ground needs the robot's wheel geometry"):
        build(GraphSpec(attitude="ground"), 24, 32)
    meta = SimpleNamespace(name="s", robot=RobotGeometry(0.29, 0.26), terrain=None)
    g = build(GraphSpec(attitude="ground", ground_cell=0.05, ground_extent=5.0), 24, 32, meta)
    assert (g.robot.wheelbase, g.robot.track) == (0.29, 0.26)
    assert (g.config.ground.cell_m, g.config.ground.extent_m) == (0.05, 5.0)
    assert g.provenance["robot"]["from"] == "sequence.json"
    g = build(GraphSpec(attitude="ground", wheelbase=0.5, track=0.4), 24, 32, meta)
    assert (g.robot.wheelbase, g.robot.track, g.provenance["robot"]["from"]) == (
        0.5, 0.4, "options")


@pytest.mark.parametrize("kw, msg", [
    ({"dynamics": "d.json", "mu": 0.9}, "dynamics excludes mu and eta"),
    ({"depth_short_side": 28}, "depth_short_side is the depth network's"),
    ({"depth": "net", "depth_short_side": 30}, "must be a multiple of 14"),
    ({"attitude_tau": 0.1}, "attitude_tau is the time constant of attitude=damped"),
    ({"ground_cell": 0.05}, "ground_cell set the ground memory of attitude=ground"),
    ({"wheelbase": 0.3}, "give the robot's wheelbase and track together"),
    ({"attitude": "ground", "ground_cell": 0.03}, "whole number of cells"),
    ({"attitude": "ground", "ground_tau": -1.0}, "ground_tau"),
    ({"attitude": "spin"}, "attitude must be one of hold, rate, damped, recorded"),
    ({"mu": 1e30}, r"mu must be a finite number in \(0, 10\]"),
    ({"gamma": -1.0}, r"gamma must be a finite number in \(0, 100\]"),
])
def test_bad_specs_are_refused_in_one_line(kw, msg):
    with pytest.raises(ConfigError, match=msg) as e:
        GraphSpec(**kw)
    assert "\n" not in str(e.value)


def test_missing_files_are_refused_before_any_work(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint directory"):
        load(GraphSpec(inpaint=str(tmp_path / "nope")))
    with pytest.raises(CheckpointError, match="--depth checkpoint not found"):
        load(GraphSpec(depth=str(tmp_path / "nope"), inpaint="none"), depth=False)
    with pytest.raises(Exception, match="dynamics"):
        load(GraphSpec(dynamics=str(tmp_path / "nope.json"), inpaint="none"))


def test_old_import_paths_warn_and_agree():
    code = ("import warnings; warnings.simplefilter('error', DeprecationWarning)\n"
            "try:\n    import jaxcomp.fillers\nexcept DeprecationWarning as e:\n"
            "    print('warned:', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert "warned: jaxcomp.fillers is deprecated" in out
    with pytest.warns(DeprecationWarning):
        import importlib

        from jaxcomp import fillers  # noqa: F401

        importlib.reload(fillers)
    assert fillers.filler_gamma(None, None) == (None, None)
    assert fillers.filler_gamma(0.5, None) == (0.5, "given")
    # dynamics.json's format moved to jaxcomp.data.gains; the old names warn and agree.
    from jaxcomp import dynamics
    from jaxcomp.data import gains

    with pytest.warns(DeprecationWarning, match="jaxcomp.data.gains.load_dynamics"):
        assert dynamics.load_dynamics is gains.load_dynamics
    with pytest.raises(AttributeError):
        dynamics.no_such_name  # noqa: B018


@pytest.mark.parametrize("name, new", [("load_depth_model", "jaxcomp.models.depth"),
                                       ("load_depth_checkpoint", "jaxcomp.models.depth"),
                                       ("depth_param_problems", "jaxcomp.models.depth"),
                                       ("load_inpaint_model", "jaxcomp.models.inpaint")])
def test_the_model_loaders_old_names_in_checkpoint_warn(name, new):
    import importlib

    from jaxcomp import checkpoint

    with pytest.warns(DeprecationWarning, match=f"use {new}.{name}"):
        old = getattr(checkpoint, name)
    assert old is getattr(importlib.import_module(new), name)


@pytest.mark.slow
@pytest.mark.parametrize("old, new", [("jaxcomp.demo", "jaxcomp.apps.demo"),
                                      ("jaxcomp.bench", "jaxcomp.apps.bench"),
                                      ("jaxcomp.runtime.replay", "jaxcomp.apps.replay"),
                                      ("jaxcomp.runtime.ros", "jaxcomp.apps.ros")])
def test_moved_applications_keep_their_old_paths_for_a_release(old, new):
    # A fresh interpreter: the old module warns once, on import, and is the new one.
    code = ("import importlib, warnings\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            f"    a = importlib.import_module({old!r})\n"
            f"b = importlib.import_module({new!r})\n"
            "print(a is b, [str(x.message) for x in w if x.category is DeprecationWarning])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert out.startswith("True") and f"{old} is deprecated: use {new}" in out, out


def test_the_runtime_package_no_longer_imports_the_applications():
    code = ("import sys, jaxcomp.runtime\n"
            "print(sorted(m for m in sys.modules if m.startswith('jaxcomp.apps')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert out.strip() == "[]", out
    import jaxcomp.runtime as rt
    from jaxcomp.apps import replay

    with pytest.warns(DeprecationWarning, match="jaxcomp.apps.replay.ReplayConfig"):
        assert rt.ReplayConfig is replay.ReplayConfig


# The front ends assemble (config, params) only through jaxcomp.graph: no other module of the
# library builds params from a gamma (or falls back to the default gamma) by itself. The
# training tasks' initial values are their own settings (a fit's start), not a precedence.
_ALLOWED_DEFAULT_PARAMS = {
    "jaxcomp/pipeline.py",  # defines it; reproject's one-call convenience
    "jaxcomp/graph.py",  # the assembly layer
    "jaxcomp/dynamics.py",  # the deprecated params_for shim
    "jaxcomp/tasks/dynamics.py",  # the fit's start (mu0, eta0, gamma0)
    "jaxcomp/tasks/inpaint.py",  # the training renders' gamma (resolved by graph.resolve_gamma)
    "jaxcomp/evaluation/inpaint.py",  # Table II renders one graph per gamma it compares
    "jaxcomp/evaluation/synthetic.py",  # the ray-cast check renders at each setting's gamma
    "jaxcomp/adapt.py",  # docstring only
}


def test_only_the_assembly_layer_applies_the_precedence_rules():
    offenders = []
    # pipeline.default_params(None) is the one place that falls back to the default gamma.
    assert (ROOT / "jaxcomp/pipeline.py").read_text().count("DEFAULT_GAMMA if") == 1
    for path in sorted((ROOT / "jaxcomp").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        text = path.read_text()
        if re.search(r"DEFAULT_GAMMA if .* is None else", text) and rel != "jaxcomp/pipeline.py":
            offenders.append(f"{rel}: DEFAULT_GAMMA fallback")
        if re.search(r"\b(filler_gamma|with_filler|params_for|load_graph)\(", text) and rel not in (
                "jaxcomp/graph.py", "jaxcomp/fillers.py", "jaxcomp/dynamics.py",
                "jaxcomp/apps/replay.py"):  # the deprecated load_graph shim
            offenders.append(f"{rel}: an old assembly helper")
        if "default_params(" in text and rel not in _ALLOWED_DEFAULT_PARAMS:
            offenders.append(f"{rel}: default_params outside the assembly layer")
    assert not offenders, offenders


@pytest.mark.parametrize("shim, new", [("jaxcomp/demo.py", "jaxcomp.apps.demo"),
                                       ("jaxcomp/bench.py", "jaxcomp.apps.bench"),
                                       ("jaxcomp/runtime/replay.py", "jaxcomp.apps.replay"),
                                       ("jaxcomp/runtime/ros.py", "jaxcomp.apps.ros")])
def test_each_shim_warns_and_installs_the_new_module_in_process(shim, new):
    # The shim's own code, run in this process under a scratch module name (the subprocess
    # test above imports it for real).
    import importlib
    import runpy

    with pytest.warns(DeprecationWarning, match=f"use {new}"):
        g = runpy.run_path(str(ROOT / shim), run_name="_jaxcomp_shim_probe")
    assert g["_moved"] is importlib.import_module(new)
    assert "_jaxcomp_shim_probe" not in sys.modules  # runpy put back what was there
