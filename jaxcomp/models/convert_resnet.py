"""torchvision ResNet-18 weights -> the inpainter's encoder (``jaxcomp convert resnet18``).

A torchvision ``resnet18`` state dict (``resnet18-f37072fd.pth``, or any ``state_dict()`` of
``torchvision.models.resnet18``, possibly wrapped as ``{"state_dict": ...}`` /
``{"model": ...}``, with DDP ``module.`` or another common prefix such as ``backbone.``) maps
one to one onto ``params["encoder"]`` and ``batch_stats["encoder"]`` of
:mod:`jaxcomp.models.inpaint` (:func:`resnet_table`); ``fc.*`` is not used. The rest of the
network (the render stream's ``mask_stem``, zero; bottleneck, decoder, head) is initialised
by :func:`jaxcomp.models.inpaint.init_inpaint_params`.

Only configs whose encoder is ResNet-18's take the weights (``resnet18``, with or without the
depth channel); ``.pth`` reading needs torch (the ``convert`` extra), imported only by
:func:`jaxcomp.checkpoint.read_torch_file`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from jaxcomp.checkpoint import check_checkpoint_output, read_torch_file, save_checkpoint
from jaxcomp.errors import CheckpointError, ConfigError
from jaxcomp.models.inpaint import (
    InpaintConfig,
    init_inpaint_params,
    variable_problems,
    variable_shapes,
    variant_config,
)

# The encoder a torchvision resnet18 state dict fits (InpaintConfig fields).
RESNET18_ENCODER = {"stem_width": 64, "stem_kernel": 7, "widths": (64, 128, 256, 512),
                    "blocks": (2, 2, 2, 2)}  # fmt: skip
# The tensor whose presence marks a ResNet state dict (after the prefix).
_MARKER = "layer1.0.conv1.weight"


def check_resnet18_encoder(config: InpaintConfig, name: str = "the config") -> None:
    """Refuses a config whose encoder is not ResNet-18's (torchvision weights would not fit).

    Raises:
        ConfigError: one line naming ``name`` and the differing fields.
    """
    diff = [f"{k} {getattr(config, k)}" for k, v in RESNET18_ENCODER.items()
            if tuple(np.atleast_1d(getattr(config, k))) != tuple(np.atleast_1d(v))]  # fmt: skip
    if diff:
        raise ConfigError(f"{name}: its encoder is not ResNet-18's ({', '.join(diff)}); "
                          "torchvision ResNet-18 weights fit only the resnet18 config")


def resnet_table(config: InpaintConfig) -> list[tuple[str, str, tuple[str, ...], str]]:
    """Every torchvision tensor the encoder takes, with its flax collection, path and layout.

    Args:
        config: an InpaintConfig (its stem width, layer widths and block counts).

    Returns:
        (torch name, "params" | "batch_stats", flax path under ``encoder``, "conv" | "same").
    """
    t: list[tuple[str, str, tuple[str, ...], str]] = []

    def bn(torch_name: str, path: tuple[str, ...]) -> None:
        t.append((f"{torch_name}.weight", "params", (*path, "scale"), "same"))
        t.append((f"{torch_name}.bias", "params", (*path, "bias"), "same"))
        t.append((f"{torch_name}.running_mean", "batch_stats", (*path, "mean"), "same"))
        t.append((f"{torch_name}.running_var", "batch_stats", (*path, "var"), "same"))

    t.append(("conv1.weight", "params", ("conv1", "kernel"), "conv"))
    bn("bn1", ("bn1",))
    inplanes = config.stem_width
    for i, (width, n) in enumerate(zip(config.widths, config.blocks, strict=True)):
        for j in range(n):
            tn, fp = f"layer{i + 1}.{j}", f"layer{i + 1}_{j}"
            for k in (1, 2):
                t.append((f"{tn}.conv{k}.weight", "params", (fp, f"conv{k}", "kernel"), "conv"))
                bn(f"{tn}.bn{k}", (fp, f"bn{k}"))
            if j == 0 and (i > 0 or inplanes != width):
                t.append((f"{tn}.downsample.0.weight", "params", (fp, "downsample_conv",
                                                                  "kernel"), "conv"))
                bn(f"{tn}.downsample.1", (fp, "downsample_bn"))
            inplanes = width
    return t


def _strip(state: dict[str, Any], path: Path) -> dict[str, Any]:
    """The state dict under its wrappers and its common name prefix."""
    for key in ("state_dict", "model", "model_state_dict"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
            break
    if not isinstance(state, dict) or not state:
        raise CheckpointError(f"{path}: no state dict found")
    keys = [str(k) for k in state]
    prefixes = sorted({k[: -len(_MARKER)] for k in keys if k.endswith(_MARKER)})
    if not prefixes:
        raise CheckpointError(f"{path}: not a torchvision ResNet state dict (no {_MARKER}; "
                              f"first key {keys[0]!r})")
    if len(prefixes) > 1:
        raise CheckpointError(f"{path}: holds several ResNets (prefixes "
                              f"{', '.join(repr(p) for p in prefixes)})")
    p = prefixes[0]
    return {k[len(p):]: v for k, v in state.items() if str(k).startswith(p)}


def read_resnet_weights(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A torchvision ResNet state dict file as float32 numpy arrays, under torchvision names.

    Raises:
        CheckpointError: the file is missing, not a torch file of tensors, or holds no ResNet.
    """

    path = Path(path)
    state = _strip(read_torch_file(path), path)
    return {str(k): v.detach().cpu().float().numpy() for k, v in state.items()
            if hasattr(v, "detach")}  # fmt: skip


def state_to_encoder(state: dict[str, np.ndarray], config: InpaintConfig,
                     source: str = "weights") -> tuple[dict, dict]:
    """Maps torchvision tensors onto the encoder's trees.

    Args:
        state: torchvision name -> array (torch layouts).
        config: an InpaintConfig with ResNet-18's encoder.
        source: how errors name the weights.

    Returns:
        (params["encoder"], batch_stats["encoder"]) as nested dicts of float32 numpy arrays.

    Raises:
        CheckpointError: a tensor is missing or has another shape (one line, the first one).
    """

    shapes = variable_shapes(config)
    table = resnet_table(config)
    known = {name for name, *_ in table}
    # A deeper BasicBlock ResNet (34) has the same names and shapes for its first blocks: its
    # extra blocks say it is not a ResNet-18. The classifier and BN step counters are unused.
    extra = sorted(k for k in state if k not in known and not k.startswith("fc.")
                   and not k.endswith("num_batches_tracked"))  # fmt: skip
    if extra:
        raise CheckpointError(f"{source}: holds {len(extra)} tensor(s) a ResNet-18 encoder "
                              f"lacks (e.g. {extra[0]}): another network?")
    trees: dict[str, dict] = {"params": {}, "batch_stats": {}}
    for name, coll, fpath, kind in table:
        if name not in state:
            raise CheckpointError(f"{source}: tensor {name} missing (not a ResNet-18?)")
        a = np.asarray(state[name], np.float32)
        if kind == "conv":  # torch OIHW -> flax HWIO
            a = a.transpose(2, 3, 1, 0)
        want = shapes[coll]["encoder"]
        for k in fpath:
            want = want[k]
        if a.shape != tuple(want.shape):
            raise CheckpointError(f"{source}: tensor {name} has shape {state[name].shape}, "
                                  f"the encoder expects {tuple(want.shape)} (not a ResNet-18?)")
        node = trees[coll]
        for k in fpath[:-1]:
            node = node.setdefault(k, {})
        node[fpath[-1]] = np.ascontiguousarray(a)
    return trees["params"], trees["batch_stats"]


def convert_resnet18(src: str | os.PathLike, out: str | os.PathLike, config: str = "resnet18",
                     depth_input: bool = False, seed: int = 0) -> tuple[InpaintConfig, int]:
    """Writes an inpaint checkpoint whose encoder is a torchvision ResNet-18's.

    Both paths and the config are checked before the weights are read; the checkpoint is
    written all-or-nothing (:func:`jaxcomp.checkpoint.save_checkpoint`), with
    ``config.json`` ``{"kind": "inpaint", "model": InpaintConfig fields, "source": {...}}``.

    Args:
        src: torchvision ``resnet18`` state dict ``.pth``.
        out: checkpoint directory (an existing checkpoint there is replaced).
        config: a named config (:data:`jaxcomp.models.inpaint.VARIANTS`) with ResNet-18's
            encoder.
        depth_input: the render stream also takes its depth (a 5th channel).
        seed: seed of the random initialisation of everything but the encoder.

    Returns:
        (the InpaintConfig written, number of tensors taken from ``src``).

    Raises:
        ConfigError: ``config`` is unknown or its encoder is not ResNet-18's.
        CheckpointError: ``src`` is missing, unreadable or not a ResNet-18 state dict.
        JaxcompError: ``out`` cannot be written.
    """

    try:
        cfg = variant_config(config, depth_input=bool(depth_input))
    except ValueError as e:
        raise ConfigError(str(e)) from None
    check_resnet18_encoder(cfg, f"--config {config}")
    check_checkpoint_output(out, what="--out")
    src = Path(src)
    state = read_resnet_weights(src)
    enc_params, enc_stats = state_to_encoder(state, cfg, source=str(src))
    variables = init_inpaint_params(cfg, seed)
    variables = {"params": {**variables["params"], "encoder": enc_params},
                 "batch_stats": {**variables["batch_stats"], "encoder": enc_stats}}
    problems = variable_problems(variables, cfg)
    if problems:  # the table and the model disagree: a bug, not a user error
        raise AssertionError(f"converted tree does not fit the model: {problems[:3]}")
    n = len(resnet_table(cfg))
    source = {"file": str(src.resolve()), "format": "torchvision resnet18",
              "encoder": f"{n} tensors from the file", "seed": int(seed),
              "note": "mask_stem zero; bottleneck, decoder and head random"}  # fmt: skip
    save_checkpoint(out, variables, {"kind": "inpaint", "model": cfg.to_dict(),
                                     "source": source})  # fmt: skip
    return cfg, n
