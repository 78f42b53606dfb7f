"""Smoke tests of eval/footprint.py, eval/depth_fill.py and eval/bench_render.py on tiny
synthetic configs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from jaxcomp.evaluation.synthetic import Clip, EvalSpec, summarize
from tests.helpers.scripts import load_script

# One stage, one seed, one source frame, 48x28: the scripts' own defaults are the measurement.
TINY = ["--stages", "early", "--seeds", "0", "--size", "48x28", "--t-starts", "0",
        "--no-progress"]


def _finite(x) -> bool:
    return x is not None and math.isfinite(x)


@pytest.mark.slow
def test_footprint_main_writes_json(tmp_path):
    fp = load_script("footprint")
    out = tmp_path / "fp.json"
    rc = fp.main(TINY + ["--ks", "0,1,3", "--footprints", "0.5,1.5", "--no-paper-scaled",
                         "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    names = [s["name"] for s in res["settings"]]
    assert names[:3] == ["pixel s=0.5", "pixel s=1.5", "paper R=0.003"]
    assert len(names) == 5  # + the paper rule and the best s at gamma 0.1
    assert res["best_footprint"] in (0.5, 1.5)
    best = max(res["settings"][:2], key=lambda s: s["summary"]["mean"]["psnr"])
    assert best["footprint"] == res["best_footprint"]
    for s in res["settings"]:
        assert len(s["records"]) == 3  # 1 clip x 1 source frame x 3 offsets
        sm = s["summary"]
        assert all(_finite(sm["psnr"]["early"][k]) for k in ("1", "3"))
        assert _finite(sm["mean"]["psnr"]) and _finite(sm["mean"]["psnr_covered"])
        # k = 0 renders the source view itself: everything is covered.
        assert sm["coverage"]["early"]["0"] == pytest.approx(1.0)
    small = res["settings"][0]["summary"]
    big = res["settings"][1]["summary"]
    # A sub-pixel footprint at gamma 1e-5 reproduces the source view; 1.5 px fattens it.
    assert small["psnr"]["early"]["0"] > 35.0
    assert big["psnr"]["early"]["0"] < small["psnr"]["early"]["0"] - 5.0
    # Moving the camera uncovers pixels; bigger spheres cover at least as much.
    assert big["coverage"]["early"]["3"] >= small["coverage"]["early"]["3"]
    last = res["last"]["summary"]
    assert last["psnr"]["early"]["0"] is None and _finite(last["psnr"]["early"]["1"])
    assert "pixel s=0.5" in res["tables"][0] and "last" in res["tables"][0]
    assert res["provenance"]["command"][0] == "eval/footprint.py"
    assert "--footprints" in res["provenance"]["command"]
    table = fp.markdown_table(res).splitlines()
    assert table[0] == "| setting | re-render | t+1 | t+3 | mean t+1..3 |"
    assert len(table) == 2 + 5 + 1 and table[-1].startswith("| last frame")
    # The re-render column reads the per-k means over stages (one stage here).
    assert f"| {small['mean_k']['psnr']['0']:.1f} |" in table[2]


@pytest.mark.slow
def test_depth_fill_main_writes_json(tmp_path):
    df = load_script("depth_fill")
    out = tmp_path / "df.json"
    rc = df.main(TINY + ["--ks", "1,3", "--min-ranges", "0.5", "--sky", "far",
                         "--interior", "neighbors,drop", "--no-horizon-rows",
                         "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    names = [s["name"] for s in res["settings"]]
    assert names == ["exact", "min0.5 sky=far int=neighbors", "min0.5 sky=far int=drop"]
    v = res["variants"]["min0.5"]
    assert 0.0 < v["unknown"] <= 1.0
    assert v["unknown"] == pytest.approx(v["sky_top"] + v["sky_horizon"] + v["interior"])
    assert 0.0 <= v["near_as_sky"] <= v["sky_top"] + v["sky_horizon"] + 1e-9
    for s in res["settings"]:
        assert len(s["records"]) == 2
        assert _finite(s["summary"]["mean"]["psnr"])
    neigh, drop = (s["summary"]["coverage"]["early"] for s in res["settings"][1:])
    # Dropping pixels removes spheres from the same cloud: coverage cannot grow.
    assert all(drop[k] <= neigh[k] + 1e-9 for k in ("1", "3"))
    assert res["best_policy"] in res["policy_means"]
    assert res["best_policy"] == max(res["policy_means"], key=res["policy_means"].get)
    assert res["provenance"]["command"][0] == "eval/depth_fill.py"
    table = df.markdown_table(res).splitlines()
    assert table[0] == "| policy | t+1 | t+3 | mean (min range 0.5 m) |"
    assert table[2].startswith("| exact depth") and table[-1].startswith("| last frame")
    # exact, the 2 policies (horizon rule on: not the default), last; the best mean in bold.
    assert len(table) == 2 + 4 and not any("(default)" in line for line in table)
    assert [line.endswith("** |") for line in table[3:5]].count(True) == 1


def test_sensor_degradation():
    df = load_script("depth_fill")
    m = df.dropout_mask((90, 160), 0.05, (0, 1))
    assert 0.05 <= m.mean() < 0.05 + math.pi * 7.5**2 / m.size  # overshoot: one disc at most
    assert np.array_equal(m, df.dropout_mask((90, 160), 0.05, (0, 1)))  # deterministic
    depth = np.linspace(0.1, 30.0, 90 * 160, dtype=np.float32).reshape(90, 160)
    clip = Clip("early", 0, np.eye(3, dtype=np.float32), {}, {0: depth}, np.zeros((1, 4, 4)))
    d = df.sensor_depth(clip, 0, 0.5, 0.0)
    assert np.all(d[(depth < 0.5) | (depth > df.MAX_RANGE)] == 0)
    keep = (depth >= 0.5) & (depth <= df.MAX_RANGE)
    assert np.array_equal(d[keep], depth[keep])
    assert clip.depth[0] is depth and depth.min() < 0.5  # the clip is not modified


@pytest.mark.slow
def test_bench_render_main_writes_json(tmp_path):
    br = load_script("bench_render")
    out = tmp_path / "bench.json"
    res = br.main(["--sizes", "64x36", "--repeats", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    (size,) = res["sizes"]
    assert size["numpy_floor_ms"] > 0 and size["points"] > 1000
    rows = size["settings"]
    assert {(r["radius"], r["gamma"], r["pass"]) for r in rows} == {
        (r, g, p) for r in ("pixel", "paper") for g in (0.1, 1e-5) for p in ("fwd", "fwd+bwd")}
    for r in rows:
        assert r["compile_s"] > 0 and 0 < r["ms_min"] <= r["ms"]
        assert r["floor_ms"] > 0
        assert r["ratio_to_floor"] == pytest.approx(r["ms"] / r["floor_ms"])
        assert r["ratio_of_min"] == pytest.approx(r["ms_min"] / r["floor_ms_min"])
        assert r["temp_mib"] > 0
    assert [c["n_future"] for c in size["compensate"]] == [1, 3]
    assert "target" not in res  # only reported at 1280x720
    table = br.markdown_table(res).splitlines()
    assert len(table) == 2 + 8 and table[2].startswith("| 64×36")
    assert br.main(["--markdown", str(out)]) == res
    assert res["provenance"]["command"] == ["eval/bench_render.py", "--sizes", "64x36",
                                            "--repeats", "1", "--out", str(out)]


def test_bench_floor_is_a_zbuffer():
    """The benchmark's numpy floor against a per-point loop: nearest point per pixel wins."""
    br = load_script("bench_render")
    rng = np.random.default_rng(0)
    h, w, n = 12, 16, 600
    K = np.array([[10.0, 0, 7.5], [0, 10.0, 5.5], [0, 0, 1]], np.float32)
    pts = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(0.5, 3, n)],
                   -1).astype(np.float32)
    cols = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.2]
    img = br.numpy_splat(pts, cols, K, T, h, w)
    ref = np.zeros((h, w, 3), np.uint8)
    best = np.full((h, w), np.inf)
    for p, c in zip(pts.astype(np.float64), cols, strict=True):
        q = p + T[:3, 3]
        u, v = round(K[0, 0] * q[0] / q[2] + K[0, 2]), round(K[1, 1] * q[1] / q[2] + K[1, 2])
        if 0 <= u < w and 0 <= v < h and q[2] < best[v, u]:
            best[v, u], ref[v, u] = q[2], c
    assert (best < np.inf).sum() > 50
    np.testing.assert_array_equal(img, ref)


def test_summaries_average_clips_then_stages():
    """summarize: per (stage, k) the mean over clips of their frame means, then the mean over
    stages where every stage has a value, then over k >= 1."""
    spec = EvalSpec(stages=("early", "late"), seeds=(0, 1), t_starts=(0, 8), ks=(0, 1, 5))
    recs = []
    for stage, base in (("early", 20.0), ("late", 10.0)):
        for seed in (0, 1):
            for t in (0, 8):
                for k in (1, 5):
                    psnr = base + seed + t / 8 + k
                    recs.append({"stage": stage, "seed": seed, "t": t, "k": k, "psnr": psnr,
                                 "psnr_covered": None if stage == "late" else psnr + 1,
                                 "coverage": 0.5, "overflow": seed, "n_spheres": 4})
    s = summarize(recs, spec)
    assert s["psnr"]["early"]["1"] == pytest.approx(22.0)  # 20 + mean seed 0.5 + mean t/8 0.5 + 1
    assert s["psnr"]["late"]["5"] == pytest.approx(16.0)
    assert s["psnr"]["early"]["0"] is None and s["mean_k"]["psnr"]["0"] is None  # no records
    assert s["mean_k"]["psnr"]["1"] == pytest.approx((22.0 + 12.0) / 2)
    assert s["mean"]["psnr"] == pytest.approx(np.mean([(22 + 12) / 2, (26 + 16) / 2]))
    # A stage without a covered-pixel value voids the means over stages, not its neighbours.
    assert s["psnr_covered"]["early"]["1"] == pytest.approx(23.0)
    assert s["psnr_covered"]["late"]["1"] is None
    assert s["mean_k"]["psnr_covered"]["1"] is None and s["mean"]["psnr_covered"] is None
    assert s["overflow_max"] == 1 and s["overflow_frac_max"] == pytest.approx(0.25)


def test_a_tiny_synthetic_measurement_end_to_end():
    # The measurement library the footprint and depth-fill scripts share, on one small drive:
    # clips, one setting, the last-frame baseline, the summary and its tables.
    import argparse

    from jaxcomp import pipeline
    from jaxcomp.evaluation import synthetic as syn

    parser = argparse.ArgumentParser()
    syn.add_spec_arguments(parser, "0,1")
    spec = syn.spec_from_args(parser.parse_args(["--stages", "middle", "--seeds", "3",
                                                 "--size", "48x32", "--t-starts", "0"]))
    assert (spec.width, spec.height, spec.ks, spec.n_frames) == (48, 32, (0, 1), 2)
    clips = syn.make_clips(spec, progress=False)
    assert len(clips) == 1 and sorted(clips[0].rgb) == [0, 1]
    assert clips[0].rgb[1].shape == (32, 48, 3) and clips[0].depth[0].shape == (32, 48)
    setting = syn.Setting("pixel", pipeline.PipelineConfig(32, 48), 1e-5)
    records = syn.evaluate_setting(clips, spec, setting, {"exact": syn.exact_depth})
    last = syn.evaluate_last(clips, spec)
    assert len(records) == 2 and [r["k"] for r in last] == [1]  # last skips the source view
    k0 = next(r for r in records if r["k"] == 0)
    assert k0["psnr"] > 25.0  # the source view re-rendered from its own pose
    rows = [("pixel", syn.summarize(records, spec)), ("last", syn.summarize(last, spec))]
    tables = syn.summary_tables(rows, spec)
    assert len(tables) == 3 and all("pixel" in t and "last" in t for t in tables)


@pytest.mark.slow
def test_pinholes_main_writes_json(tmp_path):
    # Issue 23's measurement on one drive and one forward distance, without the demo, the
    # bench and the network: the planes and the drive, recorded and tabulated.
    ph = load_script("pinholes")
    out = tmp_path / "pinholes.json"
    rc = ph.main(["--stages", "middle", "--seeds", "100", "--t-starts", "0", "--ks", "5",
                  "--forward", "0.5", "--no-demo", "--no-bench", "--no-net", "--no-progress",
                  "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["provenance"]["command"][0] == "eval/pinholes.py"
    ground = res["planes"]["planes"]["ground 0.5 m"]["rows"]
    # The ground before a camera that drives forward: the source-view radius leaves the
    # stretched grid open, (F1) covers it.
    assert ground["none, unclipped"]["holes_pct"][0] > 5.0
    assert ground["neighbors, unclipped"]["holes_pct"][0] < 1.0
    rows = res["drives"]["rows"]
    assert rows["neighbors"]["mean"]["5"]["holes_pct"] < rows["none"]["mean"]["5"]["holes_pct"]
    assert _finite(rows["neighbors"]["mean"]["5"]["psnr_push_pull"])
    table = ph.markdown_table(res)
    assert "| ground 0.5 m | neighbors |" in table and "| neighbors |" in table
