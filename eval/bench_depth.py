"""Benchmark: flax Depth Anything V2 (jit) vs transformers' PyTorch forward (sdpa and eager).

Both run the same random ViT-S metric weights (built in transformers, converted with
``jaxcomp.models.convert_depth``) on already-sized inputs (the network only, no resize), batch 1.
The jit time is reported as compile (first call) and the median of ``--repeats`` timed calls;
torch as the median of ``--repeats`` calls after one warm-up, under ``torch.no_grad``, once with
transformers' default attention (``sdpa``) and once with ``eager``. All are interleaved call by
call so that every row sees the same background load.

``--split`` also times the two parts on their own, in both frameworks: the encoder (patch
embedding, position embeddings and the ViT blocks, up to the four normed intermediates) and
the head (transformers' neck + head; the flax DPT head), each on the other part's output.
``--attention einsum,dpa`` (the default) times flax with each attention implementation
(``ViTConfig.attention``: XLA's materialised einsums, ``jax.nn.dot_product_attention``; also
``auto``, the model's default), all in one process and interleaved call by call; each flax
row records ``ratio_to_first_flax``, its median (and its minimum) over the first flax row's of
the same part and size, and the run prints them. The CPU default of ``auto``
(``jaxcomp.models.vit.CPU_ATTENTION``) is set from such a run.
``--dtype float32,bfloat16`` also times both frameworks in bfloat16 (flax: bf16 compute with
float32 parameters, attention ``auto``; torch: the model and input cast to bf16, sdpa). Each
whole-model row records its largest and mean absolute difference from torch's float32 output
[m], and each flax row the relative L2 error of its encoder's intermediates against the first
flax row's (random weights saturate the metric depth head, so the features say more about what
bf16 costs).
``--xla-flags NAME[=FLAGS] ...`` runs the whole benchmark once per variant in a subprocess with
``XLA_FLAGS`` set (XLA reads it once per process), torch included, so that each variant's
ratios come from one run; a bare NAME is one of the presets in ``XLA_PRESETS``.

    python eval/bench_depth.py                       # 518x924 and 518x518, float32, CPU
    python eval/bench_depth.py --split --attention einsum,dpa --xla-flags default onednn
    python eval/bench_depth.py --sizes 518x518,518x924 --attention einsum,dpa --no-torch --split
    python eval/bench_depth.py --dtype float32,bfloat16   # also both frameworks in bf16
    python eval/bench_depth.py --sizes 518x924 --repeats 10 --out eval/results/bench_gpu.json
    python eval/bench_depth.py --markdown eval/results/bench_depth.json   # the docs' table

Writes a JSON with one row per (variant, framework, attention, part, size) and the provenance
(commit, command line); with no arguments, eval/results/bench_depth.json, the file the README's
table is from.
"""

from __future__ import annotations

import argparse
import functools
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
    # transformers' image utilities touch on import (see tests/helpers/torch_helpers.py).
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


# Named XLA_FLAGS variants for --xla-flags (XLA CPU options of jaxlib 0.10; an unknown flag or
# value makes XLA abort, so the set is tied to the installed jaxlib). jaxlib 0.10's CPU default
# hands dots, convolutions and reductions to YNNPACK (``__ynn_fusion`` in the optimised HLO);
# oneDNN only gets the dots once YNNPACK's dot types are off. ``xla_cpu_use_xnnpack`` and
# ``xla_cpu_experimental_onednn_custom_call`` change nothing in this wheel's HLO, so they are not
# offered.
_NO_YNN = "--xla_cpu_experimental_ynn_fusion_type="
_ONEDNN_DOT = "--xla_cpu_use_onednn=true --xla_cpu_experimental_onednn_fusion_type=dot"
XLA_PRESETS = {
    "default": "",
    # Every dot, convolution and reduction in XLA's own (Eigen / LLVM) kernels.
    "eigen": _NO_YNN,
    # Dots in oneDNN (the library of torch's CPU matmuls, AMX for bf16), convolutions in YNNPACK.
    "onednn": "--xla_cpu_experimental_ynn_fusion_type=individual_convolution " + _ONEDNN_DOT,
    # Dots in oneDNN, convolutions in Eigen.
    "onednn-eigen-conv": f"{_NO_YNN} {_ONEDNN_DOT}",
    # YNNPACK for each dot and convolution alone, without fusing reductions (softmax) into them.
    "ynn-individual": "--xla_cpu_experimental_ynn_fusion_type="
    "individual_convolution,individual_dot",
    "fast-math": "--xla_cpu_enable_fast_math=true",
}


def _variant(spec: str) -> tuple[str, str]:
    name, sep, flags = spec.partition("=")
    if sep:
        return name, flags
    if name not in XLA_PRESETS:
        raise SystemExit(f"unknown --xla-flags preset {name!r} (one of {sorted(XLA_PRESETS)}, "
                         f"or NAME=FLAGS)")
    return name, XLA_PRESETS[name]


def _label(r: dict) -> str:
    bf = ", bf16" if r.get("dtype") == "bfloat16" else ""
    if r["framework"] == "flax-jit":
        return f"flax-jit ({r['attention']}{bf})"
    return f"torch ({r['attn_implementation']}{bf})"


def markdown_table(result: dict) -> str:
    """The rows of a result as the README's markdown table: variant (XLA flags), framework
    (flax with its attention implementation, torch with transformers'), part, dtype, median ms
    and the ratio of its median to the first flax row's of the same variant, part and size."""
    base = {}
    for r in result["rows"]:
        if r["framework"] == "flax-jit":
            base.setdefault((r.get("variant", ""), r.get("part", "all"), r["size"]), r["median_s"])
    lines = ["| size | XLA flags | part | framework | dtype | ms (median) | ratio to flax-jit |",
             "|---|---|---|---|---|---:|---:|"]
    for r in result["rows"]:
        name = r["framework"]
        if r.get("attn_implementation"):
            name += f" (attention: {r['attn_implementation']})"
        if r.get("attention"):
            name += f" (attention: {r['attention']})"
        key = (r.get("variant", ""), r.get("part", "all"), r["size"])
        ratio = f"{r['median_s'] / base[key]:.2f}" if key in base else "–"
        size = r["size"].replace("x", "×")
        lines.append(f"| {size} | {r.get('variant') or 'default'} | {r.get('part', 'all')} | "
                     f"{name} | {r['dtype']} | {r['median_s'] * 1000:.0f} | {ratio} |")
    return "\n".join(lines)


def _torch_peers(torch, model, dtypes: list[str]) -> dict:
    """The same weights with transformers' two attention implementations, sdpa and eager, in
    float32, and with sdpa in bfloat16 when ``dtypes`` has it: {(impl, dtype): model}.

    DepthAnythingForDepthEstimation itself refuses sdpa (so a model built from its config runs
    eager); its Dinov2 backbone, where all the attention is, supports it and is set directly.
    """
    import copy

    peers = {}
    wanted = [("sdpa", "float32"), ("eager", "float32")]
    wanted += [("sdpa", "bfloat16")] if "bfloat16" in dtypes else []
    for impl, dtype in wanted:
        m = copy.deepcopy(model)
        m.backbone.set_attn_implementation(impl)
        got = m.backbone.encoder.layer[0].attention.config._attn_implementation
        if got != impl:
            raise RuntimeError(f"transformers kept attention {got!r}, asked for {impl!r}")
        peers[(impl, dtype)] = m.to(getattr(torch, dtype)).eval()
    return peers


def _flax_rows(attentions: list[str], dtypes: list[str]) -> list[tuple[str, str]]:
    """(dtype, attention) of each flax row: every attention in float32; in bfloat16 "auto"
    once (the model's default)."""
    rows = [("float32", a) for a in attentions] if "float32" in dtypes else []
    return rows + ([("bfloat16", "auto")] if "bfloat16" in dtypes else [])


def _run(args, variant: str) -> dict:
    """One benchmark in this process (XLA_FLAGS already fixed): every size, every row."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from jaxcomp.models import convert_depth as cd
    from jaxcomp.models.depth import variant_config
    from jaxcomp.models.dpt import DPTHead
    from jaxcomp.models.vit import ViT

    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    attentions = args.attention.split(",")
    dtypes = args.dtype.split(",")
    torch = _import_torch()
    model = _vits_model(torch)
    peers = {} if args.no_torch else _torch_peers(torch, model, dtypes)
    state = cd.hf_to_official({k: v.numpy() for k, v in model.state_dict().items()})
    config = variant_config("vits", interpolate_offset=0.0, max_depth=20.0)
    params = jax.device_put(cd.official_to_params(state, config))  # float32 in every dtype

    def encoder_fn(vit_cfg):
        def enc(p, x):
            return ViT(vit_cfg).apply({"params": p["encoder"]}, x)[1]["intermediates"]
        return enc

    def head_fn(p, inter, grid, dpt=config.dpt):
        return DPTHead(dpt).apply({"params": p["head"]}, inter, grid)

    jhead = {dt: jax.jit(functools.partial(head_fn, dpt=config.replace(dtype=dt).dpt),
                         static_argnums=2) for dt in dtypes}
    flax_fwd = {}
    for dt, att in _flax_rows(attentions, dtypes):
        cfg = config.replace(dtype=dt)
        vit_cfg = dataclasses.replace(cfg.vit, attention=att)
        enc = encoder_fn(vit_cfg)

        def full(p, x, enc=enc, dpt=cfg.dpt):
            grid = (x.shape[1] // config.patch_size, x.shape[2] // config.patch_size)
            return head_fn(p, enc(p, x), grid, dpt)

        flax_fwd[(dt, att)] = (jax.jit(full), jax.jit(enc))

    rows = []
    device = str(jax.devices()[0].device_kind)
    for h, w in sizes:
        grid = (h // config.patch_size, w // config.patch_size)
        x = np.random.RandomState(0).randn(1, h, w, 3).astype(np.float32)
        xj = jax.device_put(jnp.asarray(x))
        xt = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))
        fns, meta, outs, feats = [], [], {}, {}
        for (dt, att), (full, enc) in flax_fwd.items():
            base = dict(framework="flax-jit", device=device, dtype=dt, attention=att)
            t0 = time.perf_counter()
            outs[(dt, att)] = np.asarray(full(params, xj).block_until_ready(), np.float32)
            fns.append(lambda full=full, xj=xj: full(params, xj).block_until_ready())
            meta.append(dict(base, part="all", compile_s=time.perf_counter() - t0))
            # The encoder's four intermediates against the first row's (float32): random
            # weights saturate the depth output, its features are a fairer measure of bf16.
            f = np.concatenate([np.asarray(a, np.float32).ravel()
                                for a in jax.tree.leaves(enc(params, xj))])
            feats.setdefault("ref", f)
            meta[-1]["encoder_rel_err"] = float(np.linalg.norm(f - feats["ref"])
                                                / np.linalg.norm(feats["ref"]))
            if args.split:
                t0 = time.perf_counter()
                inter = jax.block_until_ready(enc(params, xj))
                fns.append(lambda enc=enc, xj=xj: jax.block_until_ready(enc(params, xj)))
                meta.append(dict(base, part="encoder", compile_s=time.perf_counter() - t0))
                # The head does not depend on the attention: once per dtype.
                if (dt, att) == next(k for k in flax_fwd if k[0] == dt):
                    hd = jhead[dt]
                    t0 = time.perf_counter()
                    hd(params, inter, grid).block_until_ready()
                    fns.append(lambda i=inter, g=grid, hd=hd:
                               hd(params, i, g).block_until_ready())
                    meta.append(dict(base, part="head", attention="",
                                     compile_s=time.perf_counter() - t0))
        ref, touts = None, {}
        with torch.no_grad():
            for (impl, dt), m in peers.items():
                base = dict(framework="torch-eager", device="cpu", dtype=dt,
                            attn_implementation=impl, torch_threads=torch.get_num_threads())
                xin = xt.to(getattr(torch, dt))
                out = m(pixel_values=xin).predicted_depth.float().numpy()  # warm-up
                ref = out if ref is None else ref  # the first peer: sdpa in float32
                touts[(impl, dt)] = out
                fns.append(lambda m=m, xin=xin: m(pixel_values=xin))
                meta.append(dict(base, part="all"))
                if args.split:
                    fm = m.backbone.forward_with_filtered_kwargs(xin).feature_maps
                    fns.append(lambda m=m, xin=xin: m.backbone.forward_with_filtered_kwargs(xin))
                    meta.append(dict(base, part="encoder"))
                    if impl == "sdpa":  # the neck and head have no attention
                        fns.append(lambda m=m, fm=fm, g=grid: m.head(m.neck(list(fm), *g), *g))
                        meta.append(dict(base, part="head", attn_implementation=""))
            times = [[] for _ in fns]
            # Interleaved so that all rows see the same background load on a shared machine.
            for _ in range(args.repeats):
                for i, fn in enumerate(fns):
                    times[i].append(_timed(fn))
        for md, tt in zip(meta, times, strict=True):
            med = statistics.median(tt)
            row = dict(md, variant=variant, xla_flags=os.environ.get("XLA_FLAGS", ""),
                       size=f"{h}x{w}", median_s=med, min_s=min(tt), times_s=tt, fps=1.0 / med)
            if md["part"] == "all" and ref is not None:
                # Against torch's float32 sdpa output: what bf16 (or the other code) costs.
                got = (outs[(md["dtype"], md["attention"])] if md["framework"] == "flax-jit"
                       else touts[(md["attn_implementation"], md["dtype"])])
                row["max_abs_diff_m"] = float(np.abs(got - ref).max())
                row["mean_abs_diff_m"] = float(np.abs(got - ref).mean())
                row["ref_mean_depth_m"] = float(np.abs(ref).mean())
            rows.append(row)
        for r in rows[-len(meta):]:
            print(f"[{variant or 'default'}] {h}x{w} {r['part']:7s} {_label(r):22s} "
                  f"median {r['median_s'] * 1000:6.0f} ms (min {r['min_s'] * 1000:6.0f})"
                  + (f"  compile {r['compile_s']:.1f} s" if "compile_s" in r else ""),
                  flush=True)  # fmt: skip
        for part in ("all", "encoder", "head"):
            mine = [r for r in rows[-len(meta):] if r["part"] == part]
            fl = [r for r in mine if r["framework"] == "flax-jit"]
            for f in fl[1:]:  # each flax attention against the first, same part and size
                f["ratio_to_first_flax"] = {"of": _label(fl[0]),
                                            "median": f["median_s"] / fl[0]["median_s"],
                                            "min": f["min_s"] / fl[0]["min_s"]}
                print(f"    {part:7s} {_label(f)} / {_label(fl[0])}: median "
                      f"{f['ratio_to_first_flax']['median']:.3f}, min "
                      f"{f['ratio_to_first_flax']['min']:.3f}", flush=True)
            for t in (r for r in mine if r["framework"] != "flax-jit"):
                t["torch_over_flax_time"] = {_label(f): t["median_s"] / f["median_s"] for f in fl}
                print(f"    {part:7s} {_label(t)} / " + ", ".join(
                    f"{k}: {v:.2f}" for k, v in t["torch_over_flax_time"].items()), flush=True)
    return dict(jax=jax.__version__, torch=torch.__version__, rows=rows)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="518x924,518x518", help="HxW list, multiples of 14")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dtype", default="float32",
                   help="comma-separated: float32, bfloat16 (both frameworks; default float32)")
    p.add_argument("--attention", default="einsum,dpa",
                   help="flax attention implementations to time, comma-separated: einsum, dpa "
                        "(jax.nn.dot_product_attention), auto (the model's default) (default "
                        "einsum,dpa)")
    p.add_argument("--split", action="store_true",
                   help="also time the encoder and the head on their own, in both frameworks")
    p.add_argument("--xla-flags", nargs="+", metavar="NAME[=FLAGS]",
                   help=f"run once per XLA_FLAGS variant, each in a subprocess; presets: "
                        f"{', '.join(XLA_PRESETS)}")  # fmt: skip
    p.add_argument("--no-torch", action="store_true", help="skip the PyTorch reference")
    p.add_argument("--out", default="eval/results/bench_depth.json")
    p.add_argument("--markdown", metavar="JSON",
                   help="print the table of an earlier run's JSON as markdown, and exit")
    p.add_argument("--_variant", default=None, help=argparse.SUPPRESS)  # subprocess worker
    args = p.parse_args(argv)
    if args.markdown:
        print(markdown_table(json.loads(Path(args.markdown).read_text())))
        return 0
    from jaxcomp.models.vit import ATTENTIONS

    for a in args.attention.split(","):
        if a not in ATTENTIONS:
            raise SystemExit(f"unknown --attention {a!r} ({', '.join(ATTENTIONS)})")
    for d in args.dtype.split(","):
        if d not in ("float32", "bfloat16"):
            raise SystemExit(f"unknown --dtype {d!r} (float32, bfloat16)")
    from jaxcomp import _malloc

    _malloc.tune()  # as the console script does, before jax starts (JAXCOMP_MALLOC=system)
    if args._variant is not None:  # a worker: run here, the parent merges
        write_json(args.out, _run(args, args._variant))
        return 0
    prov = provenance([__file__, *argv])  # at the start: the code that runs
    load_start = os.getloadavg()  # a shared machine: what else ran (1, 5, 15 min averages)
    if args.xla_flags:
        import subprocess
        import tempfile

        variants = [_variant(v) for v in args.xla_flags]
        rows, versions = [], {}
        rest = [a for a in argv]
        i = rest.index("--xla-flags")
        j = i + 1
        while j < len(rest) and not rest[j].startswith("--"):
            j += 1
        rest = rest[:i] + rest[j:]
        with tempfile.TemporaryDirectory() as tmp:
            for name, flags in variants:
                out = os.path.join(tmp, f"{len(rows)}_{name}.json")
                env = dict(os.environ, XLA_FLAGS=flags)
                print(f"== variant {name}: XLA_FLAGS={flags!r}", flush=True)
                cmd = [sys.executable, __file__, *rest, "--out", out, "--_variant", name]
                rc = subprocess.run(cmd, env=env).returncode
                if rc:
                    print(f"variant {name} failed (exit {rc}); skipped", flush=True)
                    continue
                got = json.loads(Path(out).read_text())
                rows += got["rows"]
                versions = {k: got[k] for k in ("jax", "torch")}
    else:
        got = _run(args, "")
        rows, versions = got["rows"], {k: got[k] for k in ("jax", "torch")}
    result = dict(
        model="Depth Anything V2 ViT-S (random weights, converted)",
        batch=1,
        host=platform.node(),
        cpu_count=os.cpu_count(),
        load_avg={"start": list(load_start), "end": list(os.getloadavg())},
        **versions,
        rows=rows,
        provenance=prov,
    )
    write_json(args.out, result)
    print(markdown_table(result))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
