"""``jaxcomp bench``: the whole-graph benchmark's JSON, its stage split and its bad input."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxcomp import camera
from jaxcomp.apps.bench import BenchConfig, ahead_poses, format_table, run_bench
from jaxcomp.checkpoint import save_checkpoint
from jaxcomp.cli import main
from jaxcomp.graph import GraphSpec
from jaxcomp.models.depth import DepthConfig, init_depth_params

# A one-layer depth network: the depth_net stage without DAv2-S's compile time.
TINY = DepthConfig(
    embed_dim=32, depth=1, num_heads=2, mlp_dim=64, pos_grid=2, intermediate_layers=(0, 0, 0, 0),
    features=8, out_channels=(4, 8, 8, 8), head_hidden=4, input_size=28, max_depth=20.0,
)  # fmt: skip


@pytest.fixture(scope="module")
def depth_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("bench") / "depth"
    save_checkpoint(path, init_depth_params(TINY, 0), {"kind": "depth", "model": TINY.to_dict(),
                                                       "source": {}})
    return path


def _check_row(row: dict, stages: list[str], frames: int) -> None:
    assert [s["name"] for s in row["stages"]] == stages
    comp = row["compensate"]
    for key in ("median_ms", "p95_ms", "min_ms", "fps", "calls_per_s", "ms_per_frame"):
        assert comp[key] > 0, key
    assert comp["min_ms"] <= comp["median_ms"] <= comp["p95_ms"]
    np.testing.assert_allclose(comp["fps"], frames * 1e3 / comp["median_ms"])
    assert set(row["compile_s"]) == {"compensate", *stages, "receiver", "display"}
    # The runtime's two jits, timed in the same interleaved rounds.
    assert [s["name"] for s in row["runtime_stages"]] == ["receiver", "display"]
    for s in row["runtime_stages"]:
        assert s["min_ms"] <= s["median_ms"] <= s["p95_ms"] and s["what"]
        np.testing.assert_allclose(s["share_of_compensate"], s["median_ms"] / comp["median_ms"])
    assert all(v > 0 for v in row["compile_s"].values())
    by_name = {s["name"]: s for s in row["stages"]}
    for s in row["stages"]:
        assert s["median_ms"] > 0 and s["p95_ms"] >= s["median_ms"]
        np.testing.assert_allclose(s["share_of_compensate"], s["median_ms"] / comp["median_ms"])
    np.testing.assert_allclose(row["compensate_over_render"],
                               comp["median_ms"] / by_name["render"]["median_ms"])
    top = sum(s["median_ms"] for s in row["stages"] if s["part_of"] is None)
    np.testing.assert_allclose(row["stages_sum_ms"], top)
    np.testing.assert_allclose(row["other_ms"], comp["median_ms"] - top)
    assert 0 < row["hole_fraction"] < 1 and row["points"] > 0
    assert len(row["overflow"]) == frames


@pytest.mark.slow
def test_cli_sensor_depth_json_and_table(tmp_path, capsys):
    out = tmp_path / "bench.json"
    # --no-ground: the ground rows have their own test (test_the_ground_memory_rows); here
    # they would only add three compilations to the fast subset.
    argv = ["bench", "--size", "64x36", "--repeats", "2", "--no-ground", "--out", str(out),
            "--no-progress"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    res = json.loads(out.read_text())
    (row,) = res["sizes"]
    assert (row["width"], row["height"], row["frames"]) == (64, 36, 1)
    _check_row(row, ["depth_fill", "sky_fill", "render", "inpaint"], 1)
    assert row["stages"][1]["part_of"] == "depth_fill"
    assert row["ground"] is None
    assert len(row["compensate"]["times_ms"]) == 2
    assert 0 < row["unknown_depth_fraction"] < 1
    assert res["depth"]["source"] == "sensor"
    # The default filler: push-pull (issue 23: no learned filler yet does no harm on real
    # images; "shipped" names the package's network).
    assert res["filler"]["filler"] == res["filler"]["source"] == "push-pull"
    assert res["lowering"] == "scatter" and res["target"] is None  # not the 1280x720 case
    assert res["device"]["platform"] == "cpu" and res["device"]["jax_devices"]
    prov = res["provenance"]
    assert prov["command"] == ["jaxcomp", *argv]
    assert prov["machine"]["cpu"] and isinstance(prov["machine"]["vector_extensions"], list)
    for word in ("compensate", "depth_fill", "sky_fill", "render", "inpaint", "FPS",
                 "compensate / render", "rt receiver", "rt display"):
        assert word in printed
    assert printed.rstrip().endswith(f"wrote {out}")


@pytest.mark.slow
def test_depth_checkpoint_stage_split_and_frames(depth_ckpt):
    res = run_bench(BenchConfig(sizes=((48, 32),), graph=GraphSpec(depth=str(depth_ckpt),
                                                                   inpaint="none"),
                                frames=2, repeats=1), progress=False)
    (row,) = res["sizes"]
    _check_row(row, ["depth_net", "render", "inpaint"], 2)
    assert res["filler"]["filler"] == "push-pull"  # --inpaint none
    assert row["unknown_depth_fraction"] is None
    assert res["depth"]["source"] == "network" and res["depth"]["input_short_side"] == 28
    assert res["depth"]["network_input_hw"]["48x32"] == [28, 42]
    np.testing.assert_allclose(row["compensate"]["ms_per_frame"],
                               row["compensate"]["median_ms"] / 2)
    assert "depth_net" in format_table(res)


def test_ahead_poses_move_forward_and_turn_left():
    T_src = np.eye(4)
    T_src[:3, 3] = [5.0, -2.0, 1.0]
    (one,) = ahead_poses(T_src, 1, 0.3, 5.0)
    two = ahead_poses(T_src, 2, 0.3, 5.0)
    np.testing.assert_allclose(two[1], one)  # the last of F poses is the full motion
    rel = np.linalg.inv(T_src) @ two[0]  # the first of two: half of it
    np.testing.assert_allclose(rel[:3, 3], [0.0, 0.0, 0.15], atol=1e-12)
    np.testing.assert_allclose(rel[:3, :3], np.asarray(camera.rot_y(np.deg2rad(-2.5))),
                               atol=1e-6)
    # Yawing left, a point straight ahead moves to the right of the image (x > 0 in the camera).
    p = np.linalg.inv(one) @ T_src @ np.array([0.0, 0.0, 10.0, 1.0])
    assert p[0] > 0


@pytest.mark.parametrize("argv, words", [
    (["--size", "0x0"], "--size: size must be positive, got '0x0'"),
    (["--size", "4x36"], "--size: width must be an integer in [8, 8192], got 4"),
    (["--size", "100000x100000"], "--size: width must be an integer in [8, 8192], got 100000"),
    (["--size", "320x9000"], "--size: height must be an integer in [8, 8192], got 9000"),
    (["--repeats", "0"], "--repeats: must be an integer in [1, 100000], got 0"),
    (["--frames", "0"], "--frames: must be an integer in [1, 64], got 0"),
    (["--frames", "1000"], "--frames: must be an integer in [1, 64], got 1000"),
    (["--depth-short-side", "7"], "--depth-short-side: must be an integer in [14, 4096], got 7"),
    (["--device", "tpu"], "--device: invalid choice: 'tpu'"),
])
def test_bad_arguments_are_one_line(argv, words, capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench", *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err


def test_bad_inputs_are_refused_in_one_line_before_work(tmp_path, depth_ckpt, capsys,
                                                       monkeypatch):
    import jaxcomp.apps.bench as bench

    def no_work(*a, **k):
        raise AssertionError("started benchmarking")

    monkeypatch.setattr(bench, "_bench_size", no_work)
    cases = [(["--inpaint", str(depth_ckpt)], "a 'depth' checkpoint, not an inpaint model"),
             (["--depth", str(tmp_path / "nothing")], "neither sensor, net nor a checkpoint"),
             (["--depth", str(depth_ckpt), "--inpaint", str(tmp_path / "nothing")],
              "no such checkpoint directory"),
             (["--out", str(tmp_path / "b.txt")], "--out must end in .json")]
    if not any(d.platform == "gpu" for d in jax.devices()):
        cases.append((["--device", "gpu"], "--device gpu: jax sees no GPU (only cpu)"))
    for argv, words in cases:
        assert main(["bench", "--size", "64x36", "--no-progress", *argv]) == 1, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err, (argv, err)
        assert err.startswith("jaxcomp: error: ")


@pytest.mark.parametrize("shape, seed", [((23, 150), 0), ((70, 1), 1), ((1, 70), 2),
                                         ((64, 97), 3)])
def test_sky_fill_stays_exact_across_words(shape, seed):
    """The bit-packed sky fill that the benchmark sped up (32 columns a word) against scipy's
    labelling, on widths that end inside a word and corridors that cross words both ways."""
    from scipy import ndimage

    from jaxcomp import fill

    rng = np.random.default_rng(seed)
    mask = rng.uniform(size=shape) < 0.6
    if min(shape) > 2:
        mask = ndimage.binary_opening(mask)
        h, w = shape
        mask[:, 3] = False  # a wall, and a corridor that goes round it across several words
        mask[0:h - 2, 1] = True
        mask[h - 2, 1:w - 2] = True
        mask[1:h - 2, w - 3] = True
        mask[1, 5:w - 3] = True
    lab, _ = ndimage.label(mask)  # 4-connectivity
    want = np.isin(lab, [v for v in np.unique(lab[0]) if v > 0]) & mask
    got = np.asarray(jax.jit(fill.connected_to_top)(jax.numpy.asarray(mask)))
    np.testing.assert_array_equal(got, want)


def test_a_tiny_push_pull_bench_in_process():
    # The fast subset's check of the benchmark: one small size, push-pull, one repeat (the
    # ground memory's rows: test_the_ground_memory_rows).
    res = run_bench(BenchConfig(sizes=((32, 24),), graph=GraphSpec(inpaint="none"), repeats=1,
                                ground=False), progress=False)
    (row,) = res["sizes"]
    _check_row(row, ["depth_fill", "sky_fill", "render", "inpaint"], 1)
    assert row["ground"] is None and res["ground_target"] is None
    assert res["filler"]["filler"] == "push-pull"
    assert res["filler"]["render_gamma"] == {"value": 1e-5, "from": "default"}
    assert res["config"]["graph"]["inpaint"] == "none"
    assert "32x24" in format_table(res)


def _check_ground(row: dict) -> None:
    g = row["ground"]
    names = ["ground_update", "display_hold", "display_ground"]
    assert [s["name"] for s in g["stages"]] == names and set(g["compile_s"]) == set(names)
    by = {s["name"]: s for s in g["stages"]}
    for s in g["stages"]:
        assert 0 < s["min_ms"] <= s["median_ms"] <= s["p95_ms"] and s["what"]
    assert g["update_ms"] == by["ground_update"]["median_ms"]
    np.testing.assert_allclose(g["display_ground_over_hold"],
                               by["display_ground"]["median_ms"]
                               / by["display_hold"]["median_ms"])
    assert g["display_ratio_limit"] == 1.10
    assert g["display_ratio_met"] == (g["display_ground_over_hold"] <= 1.10)
    assert g["memory"]["cells"] == 100 and g["memory"]["robot"]["wheelbase_m"] == 0.29
    # issue 22's update limit is judged at 320x180 only
    at_target = (row["width"], row["height"]) == (320, 180)
    assert (g["update_limit_ms"] is not None) == at_target


@pytest.mark.slow
def test_the_ground_memory_rows():
    # Its update per received frame, and the display with attitude ground against hold from
    # the same plan, timed in the same interleaved rounds as the rest (three compilations).
    res = run_bench(BenchConfig(sizes=((32, 24),), graph=GraphSpec(inpaint="none"), repeats=2,
                                frames=2), progress=False)
    (row,) = res["sizes"]
    _check_row(row, ["depth_fill", "sky_fill", "render", "inpaint"], 2)
    _check_ground(row)
    assert res["ground_target"] is None  # not the 320x180 case
    table = format_table(res)
    for word in ("ground_update", "display_hold", "display_ground", "display ground / hold"):
        assert word in table
