"""Smoke test of eval/depth_learns.py at a tiny size (it checks the plumbing, not the learning)."""

from __future__ import annotations

import json
import math

import pytest

from tests.helpers.scripts import load_script

# 2 training drives of 8 frames, 1 held-out drive of 7 (2 evaluated frames at delay 5), 48x28,
# a 1-block width-32 model at input size 28, 30 steps.
TINY = ["--stages", "early", "--train-seeds", "0,1", "--test-seeds", "2", "--size", "48x28",
        "--train-frames", "8", "--test-frames", "7", "--embed-dim", "32", "--blocks", "1",
        "--input-size", "28", "--steps", "30", "--batch", "2", "--lr", "1e-3",
        "--no-progress"]  # fmt: skip


def _finite(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


@pytest.mark.slow
def test_depth_learns_main_writes_json(tmp_path, capsys):
    dl = load_script("depth_learns")
    out = tmp_path / "res" / "depth_learns.json"
    work = tmp_path / "work"
    assert dl.main(TINY + ["--workdir", str(work), "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["kind"] == "depth_learns"
    assert [r["predictor"] for r in res["rows"]] == ["step0", "trained", "constant"]
    for r in res["rows"]:
        assert _finite(r["absrel"]) and r["absrel"] >= 0
        assert _finite(r["delta1"]) and 0 <= r["delta1"] <= 1
        assert r["n"] == 2
        assert set(r["stages"]) == {"early"}
    assert _finite(res["rows"][0]["psnr_t5"]) and _finite(res["rows"][1]["psnr_t5"])
    assert res["trained_step"] == 30
    assert _finite(res["loss_final"])
    assert 0.2 <= res["median_train_depth"] <= 20.0
    assert res["train_sequences"] == ["early-0", "early-1"]
    assert res["provenance"]["command"][0] == "eval/depth_learns.py"
    assert res["provenance"]["command"][1:] == TINY + ["--workdir", str(work), "--out", str(out)]
    table = dl.markdown_table(res).splitlines()
    assert table[0] == "| predictor | AbsRel ↓ | δ1 ↑ | PSNR t+5 |"
    assert table[2].startswith("| trained (30 steps) |") and len(table) == 5
    # The workdir is kept when given, with the training run and its checkpoint in it.
    assert (work / "train" / "checkpoints" / "30").is_dir()
    printed = capsys.readouterr().out
    for name in ("step0", "trained", "constant"):
        assert name in printed
    # --reuse-data keeps sequences whose recorded synth config matches, regenerates the others.
    train = work / "data" / "train"
    stamp = (train / "early-0" / "frames.csv").stat().st_mtime_ns
    paths = dl.make_sequences(train, ("early",), (0,), 8, (48, 28), reuse=True, progress=False)
    assert paths == [train / "early-0"]
    assert (train / "early-0" / "frames.csv").stat().st_mtime_ns == stamp
    dl.make_sequences(train, ("early",), (0,), 7, (48, 28), reuse=True, progress=False)
    assert len((train / "early-0" / "frames.csv").read_text().splitlines()) == 1 + 7
