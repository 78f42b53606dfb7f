"""The inpainter shipped in the package: it loads, runs in the graph, and still beats the
classical fillers on held-out synthetic drives (a retrain that regresses fails here)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxcomp.graph import SHIPPED_INPAINTER, resolve_inpainter, shipped_inpainter_path

# Held out: the training seeds are 0-5 of each stage (eval/inpaint_table.py), Table II's
# 100-105; these two are neither, one straight and one turning.
HELD_OUT = (("middle", 110, False), ("late", 111, True))


def test_the_package_ships_the_small_inpainter():
    assert shipped_inpainter_path() == SHIPPED_INPAINTER, "jaxcomp/weights/inpaint_small missing"
    cfg = json.loads((SHIPPED_INPAINTER / "config.json").read_text())
    assert cfg["kind"] == "inpaint" and cfg["source"]["trained_by"]["commit"]
    size = sum(f.stat().st_size for f in SHIPPED_INPAINTER.rglob("*") if f.is_file())
    assert size < 5e6  # a few MB in the package
    inp = resolve_inpainter(None)
    assert inp is not None and inp.image_size == (320, 180) and inp.gamma is not None


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    root = tmp_path_factory.mktemp("held_out")
    for stage, seed, turning in HELD_OUT:
        generate_sequence(SynthConfig(stage=stage, width=320, height=180, n_frames=16,
                                      rate_hz=16.0, seed=seed, turning=turning),
                          root / f"{stage}-s{seed}", progress=False)
    return root


@pytest.mark.slow
def test_shipped_weights_beat_push_pull_and_telea(held_out):
    from jaxcomp.evaluation.inpaint import InpaintEvalConfig, inpaint_table

    res = inpaint_table([held_out], [SHIPPED_INPAINTER], InpaintEvalConfig(delays=(5, 10),
                        stride=3), progress=False)
    alls = {(r["method"], r["delay"]): r for r in res["results"] if r["stage"] == "all"}
    net = res["config"]["methods"][2]["method"]
    for k in (5, 10):
        ours, pp, telea = alls[(net, k)], alls[("push-pull", k)], alls[("telea", k)]
        assert ours["psnr"] > max(pp["psnr"], telea["psnr"]), (k, ours, pp, telea)
        assert ours["psnr_holes"] > max(pp["psnr_holes"], telea["psnr_holes"]), k
        assert np.isfinite(ours["ms_ssim"])
