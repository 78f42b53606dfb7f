"""eval/bench_depth.py's row plan and table, without timing anything."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[2] / "eval" / "bench_depth.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_depth", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_flax_rows_per_dtype(bench):
    assert bench._flax_rows(["einsum", "dpa"], ["float32"]) == [
        ("float32", "einsum"), ("float32", "dpa")]
    # bf16 takes the model's default ("auto"), once.
    assert bench._flax_rows(["einsum", "dpa"], ["float32", "bfloat16"]) == [
        ("float32", "einsum"), ("float32", "dpa"), ("bfloat16", "auto")]
    assert bench._flax_rows(["dpa"], ["bfloat16"]) == [("bfloat16", "auto")]


def test_table_ratios_and_labels(bench):
    rows = [dict(framework="flax-jit", attention="einsum", dtype="float32", part="all",
                 size="518x518", median_s=1.0),
            dict(framework="flax-jit", attention="auto", dtype="bfloat16", part="all",
                 size="518x518", median_s=0.5),
            dict(framework="torch-eager", attn_implementation="sdpa", dtype="bfloat16",
                 part="all", size="518x518", median_s=0.8)]
    table = bench.markdown_table({"rows": rows}).splitlines()
    assert table[2].endswith("| float32 | 1000 | 1.00 |")
    assert "flax-jit (attention: auto) | bfloat16 | 500 | 0.50 |" in table[3]
    assert "torch-eager (attention: sdpa) | bfloat16 | 800 | 0.80 |" in table[4]
    assert bench._label(rows[1]) == "flax-jit (auto, bf16)"
    assert bench._label(rows[2]) == "torch (sdpa, bf16)"


def test_unknown_dtype_is_refused(bench):
    with pytest.raises(SystemExit, match="unknown --dtype 'float16'"):
        bench.main(["--dtype", "float32,float16", "--out", "/dev/null"])


def test_unknown_attention_is_refused(bench):
    # The C++ kernel ("fused", later "fused-cpu") is gone: its names are refused.
    for name in ("fused", "fused-cpu"):
        with pytest.raises(SystemExit, match=f"unknown --attention '{name}'"):
            bench.main(["--attention", f"einsum,{name}", "--out", "/dev/null"])
