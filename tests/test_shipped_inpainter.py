"""The hole fillers the package offers: the default does no harm on real images, and the shipped
network still beats the classical fillers on held-out synthetic drives (a retrain that
regresses fails here).

The real frames are the six vendored TUM RGB-D freiburg3_teddy frames of ``tests/fixtures/teddy``
(CC BY 4.0; Computer Vision Group, TUM; J. Sturm, N. Engelhard, F. Endres, W. Burgard,
D. Cremers, "A Benchmark for the Evaluation of RGB-D SLAM Systems", IROS 2012).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from jaxcomp.graph import (
    SHIPPED_INPAINTER,
    GraphSpec,
    resolve_inpainter,
    shipped_inpainter_path,
)

# Held out: the training seeds are 0-5 of each stage (eval/inpaint_table.py), Table II's
# 100-105; these two are neither, one straight and one turning. 22 frames each at delays 5 and
# 10: 12 source frames per drive, 24 per delay.
HELD_OUT = (("middle", 110, False), ("late", 111, True))
FRAMES = 22
TEDDY = Path(__file__).parent / "fixtures" / "teddy"
TEDDY_K = "133.85,134.8,79.65,61.525"  # fr3 at 160x120 (tests/fixtures/teddy/README.md)
REAL_SLACK_DB = 0.1  # the default filler's allowance behind the better classical fill


def test_the_package_ships_the_small_inpainter_and_defaults_to_push_pull():
    assert shipped_inpainter_path() == SHIPPED_INPAINTER, "jaxcomp/weights/inpaint_small missing"
    cfg = json.loads((SHIPPED_INPAINTER / "config.json").read_text())
    assert cfg["kind"] == "inpaint" and cfg["source"]["trained_by"]["commit"]
    size = sum(f.stat().st_size for f in SHIPPED_INPAINTER.rglob("*") if f.is_file())
    assert size < 5e6  # a few MB in the package
    inp = resolve_inpainter("shipped")
    assert inp is not None and inp.image_size == (320, 180) and inp.gamma is not None
    # Issue 23: no learned filler measured yet does no harm on real images.
    assert resolve_inpainter(GraphSpec().inpaint) is None


def _rows(res):
    return {(r["method"], r["delay"]): r for r in res["results"] if r["stage"] == "all"}


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    root = tmp_path_factory.mktemp("held_out")
    for stage, seed, turning in HELD_OUT:
        generate_sequence(SynthConfig(stage=stage, width=320, height=180, n_frames=FRAMES,
                                      rate_hz=16.0, seed=seed, turning=turning),
                          root / f"{stage}-s{seed}", progress=False)
    return root


@pytest.mark.slow
def test_shipped_weights_beat_push_pull_and_telea_on_held_out_drives(held_out):
    from jaxcomp.evaluation.inpaint import InpaintEvalConfig, inpaint_table

    res = inpaint_table([held_out], [SHIPPED_INPAINTER], InpaintEvalConfig(delays=(5, 10)),
                        progress=False)
    rows = _rows(res)
    net = res["config"]["methods"][2]["method"]
    for k in (5, 10):
        ours, pp, telea = rows[(net, k)], rows[("push-pull", k)], rows[("telea", k)]
        assert ours["n"] >= 24
        assert ours["psnr"] > max(pp["psnr"], telea["psnr"]), (k, ours, pp, telea)
        # Table II has it 1.4 / 2.2 dB ahead of Telea in the holes: a margin, not a tie.
        assert ours["psnr_holes"] > max(pp["psnr_holes"], telea["psnr_holes"]) + 0.5, k
        assert np.isfinite(ours["ms_ssim"])


@pytest.mark.slow
def test_the_default_filler_does_no_harm_on_real_frames(tmp_path, capsys):
    from jaxcomp.cli import main
    from jaxcomp.evaluation.inpaint import InpaintEvalConfig, inpaint_table

    assert main(["extract", "--format", "tum", str(TEDDY), "--K", TEDDY_K, "--out",
                 str(tmp_path)]) == 0
    capsys.readouterr()
    seq = tmp_path / "teddy"
    res = inpaint_table([seq], [SHIPPED_INPAINTER],
                        InpaintEvalConfig(delays=(1, 2), size=(160, 120)), progress=False)
    rows = _rows(res)
    net = res["config"]["methods"][2]["method"]
    default = resolve_inpainter(GraphSpec().inpaint)
    behind = {}
    for k in (1, 2):
        best = max(rows[("push-pull", k)]["psnr"], rows[("telea", k)]["psnr"])
        assert rows[(net, k)]["n"] >= 4
        behind[k] = best - rows[(net, k)]["psnr"]
    if default is not None:  # a learned default: never behind the classical fill on real frames
        assert max(behind.values()) <= REAL_SLACK_DB, behind
    else:  # push-pull is the default because the shipped network does harm on real frames
        assert max(behind.values()) > REAL_SLACK_DB, (
            f"the shipped network is now within {REAL_SLACK_DB} dB of the classical fill on the "
            f"real frames ({behind}): run eval/filler_select.py and reconsider the default")
