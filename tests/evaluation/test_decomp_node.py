"""The reference node's hand-tuned kinematics as a baseline (issue 24): the static option
through the assembly layer, ``eval offline --kinematics``, and the eval script's smoke run."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp import camera, evaluation, graph, kinematics, pipeline
from jaxcomp.cli import main
from jaxcomp.data.synth import SynthConfig, generate_sequence
from jaxcomp.errors import ConfigError
from tests.helpers.scripts import load_script


def _plan():
    T_bc = camera.look_from_base(0.2, 0.0, 0.4, pitch_down=0.05)
    return pipeline.KinematicPlan(
        state0=jnp.asarray([1.0, 2.0, 0.5, 0.3, 0.02, -0.03]),
        command_times=jnp.asarray([-0.02, 0.1, 0.25]),
        commands=jnp.asarray([[0.5, 0.3], [0.6, -0.2], [0.4, 0.6]]),
        display_times=jnp.asarray([0.0625, 0.3125, 0.625]), T_base_camera=T_bc,
        rates0=jnp.asarray([0.1, 0.2, -0.1]))


def test_target_poses_runs_the_node_rollout_and_reads_no_slip_gains():
    plan = _plan()
    cfg = pipeline.PipelineConfig(height=8, width=8, kinematics="decomp-node")
    poses = jax.jit(pipeline.target_poses, static_argnums=1)
    a = poses(pipeline.default_params(mu=0.5, eta=2.0), cfg, plan)
    b = poses(pipeline.default_params(mu=1.7, eta=0.3), cfg, plan)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # mu, eta play no part
    st = camera.planar_from_pose(a @ camera.inverse(plan.T_base_camera))
    want = kinematics.rollout_decomp_node(plan.state0[:3], plan.command_times, plan.commands,
                                          plan.display_times)
    np.testing.assert_allclose(st[:, :3], want, atol=1e-5)
    np.testing.assert_allclose(st[:, 3:], np.broadcast_to(plan.state0[3:], (3, 3)),
                               atol=1e-5)  # z, roll, pitch held (the rates are not read)
    skid = poses(pipeline.default_params(), pipeline.PipelineConfig(height=8, width=8), plan)
    assert float(jnp.abs(skid[:, :3, 3] - a[:, :3, 3]).max()) > 0.05  # another rollout
    with pytest.raises(ValueError, match="attitude must be 'hold', got 'rate'"):
        pipeline.PipelineConfig(height=8, width=8, kinematics="decomp-node", attitude="rate")
    with pytest.raises(ValueError, match="unknown kinematics 'dubins'"):
        pipeline.PipelineConfig(height=8, width=8, kinematics="dubins")


def test_graph_spec_carries_the_kinematics_and_refuses_what_the_node_does_not_do():
    assert graph.KINEMATICS == kinematics.KINEMATICS
    g = graph.build(graph.GraphSpec(kinematics="decomp-node"), 16, 24)
    assert g.config.kinematics == "decomp-node" and g.provenance["kinematics"] == "decomp-node"
    assert graph.build(graph.GraphSpec(), 16, 24).config.kinematics == "skid-steer"
    for kw, msg in (({"attitude": "damped"}, "attitude=damped needs kinematics=skid-steer"),
                    ({"adapt": True}, "kinematics=decomp-node does not read"),
                    ({"kinematics": "node"}, "kinematics must be one of skid-steer, "
                     "decomp-node")):
        with pytest.raises(ConfigError, match=msg) as e:
            graph.GraphSpec(**{"kinematics": "decomp-node", **kw})
        assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="kinematics=decomp-node needs poses=kinematics"):
        evaluation.EvalConfig.of(kinematics="decomp-node")


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("decomp")
    generate_sequence(SynthConfig(stage="early", width=48, height=32, n_frames=10, seed=3,
                                  turning=True), root / "early", progress=False)
    return root / "early"


def test_eval_offline_kinematics_option(seq, tmp_path, capsys):
    out = tmp_path / "r.json"
    for argv, msg in ((["--kinematics", "decomp-node"],
                       "--kinematics needs --poses kinematics"),
                      (["--poses", "kinematics", "--kinematics", "decomp-node", "--attitude",
                        "rate"], "--attitude rate needs --kinematics skid-steer")):
        rc = main(["eval", "offline", "--data", str(seq), "--methods", "ours", "--out",
                   str(out), "--no-progress", *argv])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and msg in err and len(err.splitlines()) == 1, err
    with pytest.raises(SystemExit) as e:
        main(["eval", "offline", "--data", str(seq), "--poses", "kinematics", "--kinematics",
              "dubins", "--out", str(out)])
    assert e.value.code == 2 and "invalid choice: 'dubins'" in capsys.readouterr().err
    assert not out.exists()
    psnr = {}
    for kin in ("skid-steer", "decomp-node"):
        o, rep = tmp_path / f"{kin}.json", tmp_path / f"{kin}-report"
        rc = main(["eval", "offline", "--data", str(seq), "--methods", "homography,ours",
                   "--delays", "1", "5", "--poses", "kinematics", "--kinematics", kin,
                   "--no-lpips", "--grid-frames", "0", "--stride", "2", "--out", str(o),
                   "--report", str(rep), "--no-progress"])
        assert rc == 0
        res = json.loads(o.read_text())
        assert res["config"]["kinematics"] == kin
        assert f"Poses: kinematics ({kin})" in (rep / "table.md").read_text()
        psnr[kin] = [r["psnr"] for r in res["results"] if r["method"] == "ours"]
    assert psnr["skid-steer"] != psnr["decomp-node"]  # the option reaches the rollout


@pytest.mark.slow
def test_the_eval_script_quick_run(tmp_path):
    dn = load_script("decomp_node")
    out = tmp_path / "dn.json"
    assert dn.main(["--quick", "--work", str(tmp_path / "work"), "--out", str(out),
                    "--no-progress"]) == 0
    res = json.loads(out.read_text())
    assert set(res["rows"]) == set(dn.ROWS) and res["settings"]["quick"]
    assert res["rows"]["decomp-node"]["kinematics"] == "decomp-node"
    assert res["rows"]["true"]["kinematics"] == "skid-steer"
    for row in res["rows"].values():
        for part in ("all", "straight", "turning"):
            assert all(np.isfinite(row[part][k]) for k in ("1", "5", "10"))
    table = dn.markdown_table(res).splitlines()
    assert table[0].startswith("| rollout | μ | η | PSNR t+1 / t+5 / t+10, all drives |")
    assert len(table) == 2 + 4 + 1 + 2 and "decomp-node" in table[3]
    # The drives are reused: a second run generates nothing (same folders, same mtimes).
    meta = tmp_path / "work" / "flat-s100" / "sequence.json"
    before = meta.stat().st_mtime_ns
    dn.drive(dn._ground_attitude(), meta.parent, 100, "early", False, False, quick=True)
    assert meta.stat().st_mtime_ns == before
