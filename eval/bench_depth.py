"""Benchmark: flax Depth Anything V2 (jit) vs transformers' PyTorch eager forward.

Both run the same random ViT-S metric weights (built in transformers, converted with
``jaxcomp.models.convert_depth``) on already-sized inputs (the network only, no resize), batch 1.
The jit time is reported as compile (first call) and the median of ``--repeats`` timed calls;
torch as the median of ``--repeats`` calls after one warm-up, under ``torch.no_grad``.
The two are interleaved call by call so that both see the same background load.

    python eval/bench_depth.py                       # 518x924 and 518x518, float32, CPU
    python eval/bench_depth.py --dtype bfloat16      # flax in bf16 (GPU)
    python eval/bench_depth.py --sizes 518x924 --repeats 10 --out eval/results/bench_gpu.json
    python eval/bench_depth.py --markdown eval/results/bench_depth.json   # the README's table

Writes a JSON with one row per (framework, size) and the provenance (commit, command line); with
no arguments, eval/results/bench_depth.json, the file the README's table is from.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from jaxcomp._io import provenance, write_json


def _import_torch():
    import torch

    # PyPI's torchvision lacks its C++ ops beside the CPU torch; define the two schemas that
    # transformers' image utilities touch on import (see tests/torch_helpers.py).
    try:
        lib = torch.library.Library("torchvision", "DEF")
        lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        lib.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        _import_torch.lib = lib
    except RuntimeError:
        pass  # already defined (by a real torchvision or an earlier call)
    return torch


def _vits_model(torch):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    torch.manual_seed(0)
    bb = Dinov2Config(
        hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
        image_size=518, patch_size=14, out_indices=[3, 6, 9, 12], apply_layernorm=True,
        reshape_hidden_states=False,
    )  # fmt: skip
    cfg = DepthAnythingConfig(backbone_config=bb, depth_estimation_type="metric", max_depth=20)
    return DepthAnythingForDepthEstimation(cfg).eval()


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def markdown_table(result: dict) -> str:
    """The rows of a result as the README's markdown table: each framework (as the JSON names
    it, with torch's attention implementation), dtype, median ms and the ratio of its median to
    the flax row's of the same size."""
    flax = {r["size"]: r["median_s"] for r in result["rows"] if r["framework"] == "flax-jit"}
    lines = ["| size | framework | dtype | ms (median) | ratio to flax-jit |",
             "|---|---|---|---:|---:|"]
    for r in result["rows"]:
        name = r["framework"]
        if r.get("attn_implementation"):
            name += f" (attention: {r['attn_implementation']})"
        ratio = f"{r['median_s'] / flax[r['size']]:.2f}" if r["size"] in flax else "–"
        size = r["size"].replace("x", "×")
        lines.append(f"| {size} | {name} | {r['dtype']} | {r['median_s'] * 1000:.0f} | {ratio} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="518x924,518x518", help="HxW list, multiples of 14")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--no-torch", action="store_true", help="skip the PyTorch reference")
    p.add_argument("--out", default="eval/results/bench_depth.json")
    p.add_argument("--markdown", metavar="JSON",
                   help="print the table of an earlier run's JSON as markdown, and exit")
    args = p.parse_args(argv)
    if args.markdown:
        print(markdown_table(json.loads(Path(args.markdown).read_text())))
        return 0
    prov = provenance([__file__, *argv])  # at the start: the code that runs
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]

    import jax
    import jax.numpy as jnp

    from jaxcomp.models import convert_depth as cd
    from jaxcomp.models.depth import depth_forward, variant_config

    torch = _import_torch()
    model = _vits_model(torch)
    state = cd.hf_to_official({k: v.numpy() for k, v in model.state_dict().items()})
    config = variant_config("vits", interpolate_offset=0.0, max_depth=20.0, dtype=args.dtype)
    params = jax.device_put(cd.official_to_params(state, config))
    fwd = jax.jit(depth_forward, static_argnums=1)

    rows = []
    device = jax.devices()[0]
    for h, w in sizes:
        x = np.random.RandomState(0).randn(1, h, w, 3).astype(np.float32)
        xj = jax.device_put(jnp.asarray(x))
        t0 = time.perf_counter()
        out = fwd(params, config, xj).block_until_ready()
        compile_s = time.perf_counter() - t0
        xt = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))
        flax_fn = lambda xj=xj: fwd(params, config, xj).block_until_ready()  # noqa: E731
        torch_fn = lambda xt=xt: model(pixel_values=xt)  # noqa: E731
        ft, tt = [], []
        with torch.no_grad():
            ref = None if args.no_torch else model(pixel_values=xt).predicted_depth.numpy()
            # Interleaved so both frameworks see the same background load on a shared machine.
            for _ in range(args.repeats):
                ft.append(_timed(flax_fn))
                if not args.no_torch:
                    tt.append(_timed(torch_fn))
        fmed = statistics.median(ft)
        rows.append(dict(framework="flax-jit", device=str(device.device_kind), dtype=args.dtype,
                         size=f"{h}x{w}", compile_s=compile_s, median_s=fmed, min_s=min(ft),
                         times_s=ft, fps=1.0 / fmed))  # fmt: skip
        print(f"flax jit  {h}x{w} {args.dtype}: compile {compile_s:.2f} s, median "
              f"{fmed * 1000:.0f} ms (min {min(ft) * 1000:.0f}; {1 / fmed:.2f} FPS)",
              flush=True)  # fmt: skip
        if args.no_torch:
            continue
        tmed = statistics.median(tt)
        err = float(np.abs(np.asarray(out, np.float32) - ref).max())
        rows.append(dict(framework="torch-eager", device="cpu", dtype="float32", size=f"{h}x{w}",
                         median_s=tmed, min_s=min(tt), times_s=tt, fps=1.0 / tmed,
                         attn_implementation=model.config._attn_implementation,
                         torch_threads=torch.get_num_threads(),
                         torch_over_flax_time=tmed / fmed, max_abs_diff_m=err))  # fmt: skip
        print(f"torch     {h}x{w} float32: median {tmed * 1000:.0f} ms (min "
              f"{min(tt) * 1000:.0f}; {1 / tmed:.2f} FPS); torch/flax time {tmed / fmed:.2f} "
              f"(min/min {min(tt) / min(ft):.2f}); max |diff| {err:.1e} m", flush=True)  # fmt: skip

    result = dict(
        model="Depth Anything V2 ViT-S (random weights, converted)",
        batch=1,
        host=platform.node(),
        cpu_count=os.cpu_count(),
        jax=jax.__version__,
        torch=torch.__version__,
        rows=rows,
        provenance=prov,
    )
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
