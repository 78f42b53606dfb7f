"""Depth Anything V2 weight converters: official / DeCompTeleop .pth and HF safetensors -> flax.

Accepted sources:

* official ``depth_anything_v2_metric_{hypersim,vkitti}_vits.pth`` and the relative
  ``depth_anything_v2_vits.pth`` (``pretrained.*`` + ``depth_head.*``; same tensors, the
  relative head ends in ReLU instead of sigmoid x max_depth);
* DeCompTeleop's ``{'model': state_dict}`` with DDP ``module.`` prefixes;
* transformers ``model.safetensors`` (read with ``safetensors.numpy``, no torch), with either
  the saved names (``attention.attention.{query,key,value}``, ``attention.output.dense``) or
  the transformers>=5 in-memory names (``attention.{q,k,v,o}_proj``).

Everything is first brought to the official names (HF's separate q/k/v are fused into the
official (3D, D) ``qkv``; HF fusion layer j is ``refinenet{4 - j}``), then mapped onto the flax
tree by one table (``official_table``). ``.pth`` reading needs torch (the ``convert`` extra),
imported only inside ``read_weights``.

The conversion's settings are :class:`ConvertDepthConfig`, whose field domains also type the
options of ``jaxcomp convert depth``; importing this module does not import jax (the model
and checkpoint code is imported where it is used), so a bad option is refused at once.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import CheckpointError, ConfigError

if TYPE_CHECKING:
    from jaxcomp.models.depth import DepthConfig

# Domain of a network's short side (DepthConfig.input_size, set by `convert depth --input-size`
# and `train depth --input-size`): at least one 14-pixel patch; beyond 4096 px the attention
# over ~85k tokens needs more memory than any accelerator has.
INPUT_SIZE = {"ge": 14, "le": 4096}


@dataclasses.dataclass(frozen=True)
class ConvertDepthConfig:
    """Settings of a weights conversion (``jaxcomp convert depth``), checked on construction.

    Attributes:
        max_depth: metric range in metres (> 0); None: the HF config's, else 80 for a
            ``vkitti`` file name and 20 otherwise.
        relative: build the relative (ReLU, inverse depth) head instead of the metric head.
        num_heads: attention heads (>= 1); None: from the HF config or width / 64.
        intermediate_layers: the four 0-based blocks fed to the head; None: per variant.
        interpolate_offset: position-embedding resize offset in [0, 1); None: 0.1 for official
            .pth files (DINOv2 code), 0.0 for transformers files.
        input_size: preprocessing short side (:data:`INPUT_SIZE`).
    """

    max_depth: float | None = setting(None, gt=0.0)
    relative: bool = False
    num_heads: int | None = setting(None, kind="int", ge=1)
    intermediate_layers: tuple[int, ...] | None = setting(None, kind="int", ge=0, sequence=True)
    interpolate_offset: float | None = setting(None, ge=0.0, lt=1.0)
    input_size: int = setting(518, **INPUT_SIZE)

    def __post_init__(self) -> None:
        if self.intermediate_layers is not None and not isinstance(self.intermediate_layers,
                                                                   str):  # fmt: skip
            object.__setattr__(self, "intermediate_layers", tuple(self.intermediate_layers))
        check_fields(self)
        if self.intermediate_layers is not None and len(self.intermediate_layers) != 4:
            raise ConfigError(
                "intermediate_layers must list 4 blocks (one per DPT stage), got "
                f"{len(self.intermediate_layers)}"
            )
        if not isinstance(self.relative, bool):
            raise ConfigError(f"relative must be true or false, got {self.relative!r}")

# Transforms between torch and flax layouts.
_SAME, _LINEAR, _CONV, _CONVT = "same", "linear", "conv", "convT"


def _to_flax(kind: str, a: np.ndarray) -> np.ndarray:
    if kind == _LINEAR:  # torch (out, in) -> flax (in, out)
        return a.T
    if kind == _CONV:  # torch OIHW -> flax HWIO
        return a.transpose(2, 3, 1, 0)
    if kind == _CONVT:  # torch ConvTranspose (in, out, kh, kw) -> (kh, kw, in, out)
        return a.transpose(2, 3, 0, 1)
    return a


def _to_torch(kind: str, a: np.ndarray) -> np.ndarray:
    if kind == _LINEAR:
        return a.T
    if kind == _CONV:  # HWIO -> OIHW
        return a.transpose(3, 2, 0, 1)
    if kind == _CONVT:  # (kh, kw, in, out) -> (in, out, kh, kw)
        return a.transpose(2, 3, 0, 1)
    return a


def official_table(config: DepthConfig) -> list[tuple[str, tuple[str, ...], str]]:
    """Every official tensor name with its flax path and layout transform.

    Args:
        config: the model config (block count).

    Returns:
        A list of (official_name, flax_path, kind).
    """
    t: list[tuple[str, tuple[str, ...], str]] = []
    e, h = "pretrained.", "depth_head."

    def dense(off, path, kind, bias=True):
        t.append((off + ".weight", (*path, "kernel"), kind))
        if bias:
            t.append((off + ".bias", (*path, "bias"), _SAME))

    def norm(off, path):
        t.append((off + ".weight", (*path, "scale"), _SAME))
        t.append((off + ".bias", (*path, "bias"), _SAME))

    t.append((e + "cls_token", ("encoder", "cls_token"), _SAME))
    t.append((e + "pos_embed", ("encoder", "pos_embed"), _SAME))
    t.append((e + "mask_token", ("encoder", "mask_token"), _SAME))
    dense(e + "patch_embed.proj", ("encoder", "patch_embed"), _CONV)
    for i in range(config.depth):
        b, p = f"{e}blocks.{i}.", ("encoder", f"blocks_{i}")
        norm(b + "norm1", (*p, "norm1"))
        dense(b + "attn.qkv", (*p, "attn", "qkv"), _LINEAR)
        dense(b + "attn.proj", (*p, "attn", "proj"), _LINEAR)
        t.append((b + "ls1.gamma", (*p, "ls1"), _SAME))
        norm(b + "norm2", (*p, "norm2"))
        dense(b + "mlp.fc1", (*p, "mlp", "fc1"), _LINEAR)
        dense(b + "mlp.fc2", (*p, "mlp", "fc2"), _LINEAR)
        t.append((b + "ls2.gamma", (*p, "ls2"), _SAME))
    norm(e + "norm", ("encoder", "norm"))
    for i in range(4):
        dense(f"{h}projects.{i}", ("head", f"projects_{i}"), _CONV)
    dense(h + "resize_layers.0", ("head", "resize_0"), _CONVT)
    dense(h + "resize_layers.1", ("head", "resize_1"), _CONVT)
    dense(h + "resize_layers.3", ("head", "resize_3"), _CONV)
    s = h + "scratch."
    for k in range(1, 5):
        dense(f"{s}layer{k}_rn", ("head", f"layer{k}_rn"), _CONV, bias=False)
    for k in range(1, 5):
        r, p = f"{s}refinenet{k}.", ("head", f"refinenet{k}")
        dense(r + "out_conv", (*p, "out_conv"), _CONV)
        for u in (1, 2):
            for c in (1, 2):
                dense(f"{r}resConfUnit{u}.conv{c}", (*p, f"res{u}", f"conv{c}"), _CONV)
    dense(s + "output_conv1", ("head", "output_conv1"), _CONV)
    dense(s + "output_conv2.0", ("head", "output_conv2_0"), _CONV)
    dense(s + "output_conv2.2", ("head", "output_conv2_2"), _CONV)
    return t


def official_to_params(state: dict[str, np.ndarray], config: DepthConfig, source: str = "weights"):
    """Official-name state dict -> flax parameter tree (numpy float32).

    Args:
        state: official tensor name -> array (torch layouts).
        config: the model config the tree must fit.
        source: file name for error messages.

    Returns:
        {"encoder": ..., "head": ...} nested dicts of float32 numpy arrays.

    Raises:
        CheckpointError: names missing or unexpected.
    """
    table = official_table(config)
    expected = {name for name, _, _ in table}
    missing = sorted(expected - set(state))
    extra = sorted(set(state) - expected)
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[:3]})")
        if extra:
            parts.append(f"{len(extra)} unexpected (e.g. {extra[:3]})")
        raise CheckpointError(f"{source}: tensors do not match the model: " + "; ".join(parts))
    params: dict[str, Any] = {}
    for name, path, kind in table:
        node = params
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = np.ascontiguousarray(_to_flax(kind, np.asarray(state[name], np.float32)))
    return params


def params_to_official(params, config: DepthConfig) -> dict[str, np.ndarray]:
    """Flax parameter tree -> official-name state dict (torch layouts, float32 numpy)."""
    out = {}
    for name, path, kind in official_table(config):
        node = params
        for key in path:
            node = node[key]
        out[name] = np.ascontiguousarray(_to_torch(kind, np.asarray(node, np.float32)))
    return out


# --------------------------------------------------------------------------------------------
# transformers <-> official names.

_HF_RULES: list[tuple[str, str]] = [
    (r"backbone\.embeddings\.cls_token", "pretrained.cls_token"),
    (r"backbone\.embeddings\.mask_token", "pretrained.mask_token"),
    (r"backbone\.embeddings\.position_embeddings", "pretrained.pos_embed"),
    (
        r"backbone\.embeddings\.patch_embeddings\.projection\.(weight|bias)",
        r"pretrained.patch_embed.proj.\1",
    ),
    (r"backbone\.encoder\.layer\.(\d+)\.norm([12])\.", r"pretrained.blocks.\1.norm\2."),
    (
        r"backbone\.encoder\.layer\.(\d+)\.attention\.(?:output\.dense|o_proj)\.",
        r"pretrained.blocks.\1.attn.proj.",
    ),
    (
        r"backbone\.encoder\.layer\.(\d+)\.layer_scale([12])\.lambda1",
        r"pretrained.blocks.\1.ls\2.gamma",
    ),
    (r"backbone\.encoder\.layer\.(\d+)\.mlp\.(fc[12])\.", r"pretrained.blocks.\1.mlp.\2."),
    (r"backbone\.layernorm\.", "pretrained.norm."),
    (r"neck\.reassemble_stage\.layers\.(\d)\.projection\.", r"depth_head.projects.\1."),
    (r"neck\.reassemble_stage\.layers\.(\d)\.resize\.", r"depth_head.resize_layers.\1."),
    (r"neck\.convs\.(\d)\.", None),  # layer{i+1}_rn, handled below
    (r"neck\.fusion_stage\.layers\.(\d)\.", None),  # refinenet{4-j}, handled below
    (r"head\.conv1\.", "depth_head.scratch.output_conv1."),
    (r"head\.conv2\.", "depth_head.scratch.output_conv2.0."),
    (r"head\.conv3\.", "depth_head.scratch.output_conv2.2."),
]
_QKV = re.compile(
    r"backbone\.encoder\.layer\.(\d+)\.attention\.(?:attention\.(query|key|value)|([qkv])_proj)\."
    r"(weight|bias)$"
)


def _hf_name(name: str) -> str:
    m = re.match(r"neck\.convs\.(\d)\.(.*)", name)
    if m:
        return f"depth_head.scratch.layer{int(m[1]) + 1}_rn.{m[2]}"
    m = re.match(r"neck\.fusion_stage\.layers\.(\d)\.(.*)", name)
    if m:
        rest = m[2].replace("projection.", "out_conv.")
        rest = re.sub(r"residual_layer([12])\.convolution([12])", r"resConfUnit\1.conv\2", rest)
        return f"depth_head.scratch.refinenet{4 - int(m[1])}.{rest}"
    for pat, rep in _HF_RULES:
        if rep is not None and re.match(pat, name):
            return re.sub(pat, rep, name, count=1)
    raise CheckpointError(f"unrecognised transformers tensor name {name!r}")


def hf_to_official(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """transformers Depth Anything state dict (old or >=5 names) -> official names.

    Args:
        state: HF name -> array.

    Returns:
        official name -> array, with q/k/v fused into ``attn.qkv`` ([q; k; v] rows).

    Raises:
        CheckpointError: an unknown name, or an incomplete q/k/v triple.
    """
    out: dict[str, np.ndarray] = {}
    qkv: dict[tuple[int, str], dict[str, np.ndarray]] = {}
    letter = {"query": "q", "key": "k", "value": "v"}
    for name, a in state.items():
        m = _QKV.match(name)
        if m:
            which = letter.get(m[2], m[3])
            qkv.setdefault((int(m[1]), m[4]), {})[which] = np.asarray(a)
            continue
        out[_hf_name(name)] = np.asarray(a)
    for (i, wb), parts in qkv.items():
        if set(parts) != {"q", "k", "v"}:
            raise CheckpointError(
                f"layer {i} attention {wb}: only {sorted(parts)} of q/k/v present"
            )
        out[f"pretrained.blocks.{i}.attn.qkv.{wb}"] = np.concatenate(
            [parts["q"], parts["k"], parts["v"]], axis=0
        )
    return out


def official_to_hf(state: dict[str, np.ndarray], new_names: bool = False) -> dict[str, np.ndarray]:
    """Official names -> transformers names (saved-file names, or >=5 names if ``new_names``)."""
    inv: dict[str, np.ndarray] = {}
    for name, a in state.items():
        m = re.match(r"pretrained\.blocks\.(\d+)\.attn\.qkv\.(weight|bias)", name)
        if m:
            q, k, v = np.split(np.asarray(a), 3, axis=0)
            base = f"backbone.encoder.layer.{m[1]}.attention."
            for letter, word, part in (("q", "query", q), ("k", "key", k), ("v", "value", v)):
                key = f"{letter}_proj" if new_names else f"attention.{word}"
                inv[f"{base}{key}.{m[2]}"] = part
            continue
        inv[_official_to_hf_name(name, new_names)] = np.asarray(a)
    return inv


def _official_to_hf_name(name: str, new_names: bool) -> str:
    rules = [
        (r"pretrained\.cls_token", "backbone.embeddings.cls_token"),
        (r"pretrained\.mask_token", "backbone.embeddings.mask_token"),
        (r"pretrained\.pos_embed", "backbone.embeddings.position_embeddings"),
        (r"pretrained\.patch_embed\.proj\.", "backbone.embeddings.patch_embeddings.projection."),
        (r"pretrained\.blocks\.(\d+)\.norm([12])\.", r"backbone.encoder.layer.\1.norm\2."),
        (
            r"pretrained\.blocks\.(\d+)\.attn\.proj\.",
            r"backbone.encoder.layer.\1.attention."
            + ("o_proj." if new_names else "output.dense."),
        ),
        (
            r"pretrained\.blocks\.(\d+)\.ls([12])\.gamma",
            r"backbone.encoder.layer.\1.layer_scale\2.lambda1",
        ),
        (r"pretrained\.blocks\.(\d+)\.mlp\.", r"backbone.encoder.layer.\1.mlp."),
        (r"pretrained\.norm\.", "backbone.layernorm."),
        (r"depth_head\.projects\.(\d)\.", r"neck.reassemble_stage.layers.\1.projection."),
        (r"depth_head\.resize_layers\.(\d)\.", r"neck.reassemble_stage.layers.\1.resize."),
        (r"depth_head\.scratch\.output_conv1\.", "head.conv1."),
        (r"depth_head\.scratch\.output_conv2\.0\.", "head.conv2."),
        (r"depth_head\.scratch\.output_conv2\.2\.", "head.conv3."),
    ]
    m = re.match(r"depth_head\.scratch\.layer(\d)_rn\.(.*)", name)
    if m:
        return f"neck.convs.{int(m[1]) - 1}.{m[2]}"
    m = re.match(r"depth_head\.scratch\.refinenet(\d)\.(.*)", name)
    if m:
        rest = m[2].replace("out_conv.", "projection.")
        rest = re.sub(r"resConfUnit([12])\.conv([12])", r"residual_layer\1.convolution\2", rest)
        return f"neck.fusion_stage.layers.{4 - int(m[1])}.{rest}"
    for pat, rep in rules:
        if re.match(pat, name):
            return re.sub(pat, rep, name, count=1)
    raise CheckpointError(f"unrecognised official tensor name {name!r}")


# --------------------------------------------------------------------------------------------
# Reading files.


def _strip_wrappers(obj: Any, path: Path) -> dict[str, Any]:
    for key in ("model", "state_dict", "model_state_dict"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not obj:
        raise CheckpointError(f"{path}: no state dict found")
    prefix = "module."
    if all(isinstance(k, str) and k.startswith(prefix) for k in obj):
        obj = {k[len(prefix) :]: v for k, v in obj.items()}
    return obj


def _tensors(obj: dict[str, Any]) -> dict[str, np.ndarray]:
    """The tensors of a state dict as float32 numpy arrays (other entries are skipped)."""
    out = {}
    for k, v in obj.items():
        if hasattr(v, "detach"):
            out[str(k)] = v.detach().float().numpy()
        elif isinstance(v, np.ndarray) and v.dtype.kind in "fiu":
            out[str(k)] = v
    return out


def _read_hf_config(path: Path) -> dict[str, Any] | None:
    """The transformers ``config.json`` beside a safetensors file, if there is one."""
    if not path.exists():
        return None
    try:
        cfg = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: cannot read the transformers config ({e})") from None
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{path}: expected a JSON object, got {type(cfg).__name__}")
    return cfg


def read_weights(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Reads any supported weights file into official names.

    Args:
        path: a ``.pth``/``.pt`` (torch pickle) or ``.safetensors`` file, or a directory
            holding ``model.safetensors`` (a transformers model directory).

    Returns:
        (state, meta): official name -> float32 numpy array, and
        meta = {"format": "official" | "transformers", "hf_config": dict | None,
        "wrapped": bool (DeCompTeleop {'model': ...} / module. form)}.

    Raises:
        CheckpointError: unreadable file or unknown layout (one line naming the file).
    """
    # local: start-up time (the convert/train depth parsers import this module)
    from jaxcomp.checkpoint import read_torch_file

    path = Path(path)
    if path.is_dir():
        path = path / "model.safetensors"
    if not path.is_file():
        raise CheckpointError(f"{path}: weights file not found")
    hf_config = None
    wrapped = False
    if path.suffix == ".safetensors":
        # local: optional dependency (safetensors)
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        try:
            raw = load_file(str(path))
        except (SafetensorError, OSError, ValueError, TypeError) as e:
            why = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
            raise CheckpointError(f"{path}: not a safetensors file ({why})") from None
        hf_config = _read_hf_config(path.parent / "config.json")
    else:
        obj = read_torch_file(path)
        top_keys = set(obj) if isinstance(obj, dict) else set()
        obj = _strip_wrappers(obj, path)
        wrapped = "model" in top_keys or any(str(k).startswith("module.") for k in top_keys)
        raw = _tensors(obj)
    raw = {k: np.asarray(v, np.float32) for k, v in raw.items()}
    keys = list(raw)
    if not keys:
        raise CheckpointError(f"{path}: holds no tensors")
    if any(k.startswith("pretrained.") for k in keys):
        return raw, {"format": "official", "hf_config": hf_config, "wrapped": wrapped}
    if any(k.startswith("backbone.") for k in keys):
        # A full HF checkpoint may prefix nothing else; drop non-model buffers if any.
        try:
            state = hf_to_official(raw)
        except CheckpointError as e:
            raise CheckpointError(f"{path}: {e}") from None
        return state, {"format": "transformers", "hf_config": hf_config, "wrapped": wrapped}
    raise CheckpointError(
        f"{path}: neither official (pretrained.*/depth_head.*) nor transformers (backbone.*) "
        f"Depth Anything V2 names (first key {keys[0]!r})"
    )


def infer_depth_config(
    state: dict[str, np.ndarray],
    hf_config: dict[str, Any] | None = None,
    **overrides,
) -> DepthConfig:
    """Derives the DepthConfig from tensor shapes (plus HF config.json where present).

    num_heads is not visible in the shapes: it comes from the HF config, an override, or
    DINOv2's head width 64. Intermediate layers come from the HF ``out_indices`` (minus one), an
    override, or the official variant table.

    Args:
        state: official-name tensors.
        hf_config: transformers config.json dict, if any.
        **overrides: any DepthConfig field.

    Returns:
        The config.

    Raises:
        CheckpointError: a field cannot be determined, or the HF config holds invalid values.
    """
    # local: start-up time (the convert/train depth parsers import this module)
    from jaxcomp.models.depth import VARIANTS, DepthConfig

    # None means "not given" (the converter passes every option through).
    overrides = {k: v for k, v in overrides.items() if v is not None}
    try:
        d = int(state["pretrained.cls_token"].shape[-1])
        depth = 1 + max(
            int(m[1]) for k in state if (m := re.match(r"pretrained\.blocks\.(\d+)\.", k))
        )
        n_pos = int(state["pretrained.pos_embed"].shape[1]) - 1
        fields: dict[str, Any] = dict(
            embed_dim=d,
            depth=depth,
            mlp_dim=int(state["pretrained.blocks.0.mlp.fc1.weight"].shape[0]),
            patch_size=int(state["pretrained.patch_embed.proj.weight"].shape[-1]),
            pos_grid=int(round(math.sqrt(max(n_pos, 0)))),
            features=int(state["depth_head.scratch.layer1_rn.weight"].shape[0]),
            out_channels=tuple(
                int(state[f"depth_head.projects.{i}.weight"].shape[0]) for i in range(4)
            ),
            head_hidden=int(state["depth_head.scratch.output_conv2.0.weight"].shape[0]),
        )
    except KeyError as e:
        raise CheckpointError(f"weights lack tensor {e}") from None
    except (IndexError, ValueError):  # a tensor of too few dimensions; no blocks at all
        raise CheckpointError("weights do not have Depth Anything V2's tensor shapes") from None
    if n_pos < 1 or fields["pos_grid"] ** 2 != n_pos:
        raise CheckpointError(f"pos_embed has {n_pos} patch positions, not a square grid")
    variant = next(
        (v for v in VARIANTS.values() if v["embed_dim"] == d and v["depth"] == depth), None
    )
    if hf_config:
        try:
            bb = hf_config.get("backbone_config") or {}
            if "num_attention_heads" in bb:
                fields["num_heads"] = int(bb["num_attention_heads"])
            if "out_indices" in bb:
                fields["intermediate_layers"] = tuple(int(i) - 1 for i in bb["out_indices"])
            if "layer_norm_eps" in bb:
                fields["layer_norm_eps"] = float(bb["layer_norm_eps"])
            if hf_config.get("depth_estimation_type") in ("metric", "relative"):
                fields["head"] = hf_config["depth_estimation_type"]
            if hf_config.get("max_depth") is not None and fields.get("head") == "metric":
                fields["max_depth"] = float(hf_config["max_depth"])
        except (AttributeError, TypeError, ValueError) as e:
            raise CheckpointError(f"transformers config.json: invalid backbone values ({e})") \
                from None
    if "num_heads" not in fields and "num_heads" not in overrides:
        if d % 64:
            raise CheckpointError(f"cannot infer the head count for width {d}; pass num_heads")
        fields["num_heads"] = d // 64
    if "intermediate_layers" not in fields and "intermediate_layers" not in overrides:
        if variant is None:
            raise CheckpointError(
                f"no official variant has width {d} and {depth} blocks; pass intermediate_layers"
            )
        fields["intermediate_layers"] = variant["intermediate_layers"]
    fields.update(overrides)
    heads = fields["num_heads"]
    if heads < 1 or d % heads:
        raise CheckpointError(f"num_heads {heads} does not divide the width {d}")
    try:
        return DepthConfig(**fields)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"invalid model config: {e}") from None


def convert_depth_weights(
    src: str | Path,
    out: str | Path,
    *,
    max_depth: float | None = None,
    relative: bool = False,
    num_heads: int | None = None,
    intermediate_layers: tuple[int, ...] | None = None,
    interpolate_offset: float | None = None,
    input_size: int = 518,
) -> DepthConfig:
    """Converts a weights file into a jaxcomp depth checkpoint directory.

    Every setting and both paths are checked before the weights are read; the checkpoint is
    written all-or-nothing (:func:`jaxcomp.checkpoint.save_checkpoint`).

    Args:
        src: weights file (see ``read_weights``).
        out: checkpoint directory to write; an existing checkpoint (or empty folder) there is
            replaced once the new one is complete, a folder of other files is refused.
        max_depth, relative, num_heads, intermediate_layers, interpolate_offset, input_size:
            see :class:`ConvertDepthConfig`.

    Returns:
        The DepthConfig written.

    Raises:
        ConfigError: a setting is outside its domain.
        JaxcompError: ``out`` cannot be written or replaced.
        CheckpointError: ``src`` is missing, unreadable, or does not fit the model.
    """
    # local: start-up time (the convert/train depth parsers import this module)
    from jaxcomp.checkpoint import check_checkpoint_output, save_checkpoint
    from jaxcomp.models.depth import depth_param_problems

    settings = ConvertDepthConfig(
        max_depth=max_depth, relative=relative, num_heads=num_heads,
        intermediate_layers=intermediate_layers, interpolate_offset=interpolate_offset,
        input_size=input_size)  # fmt: skip
    src = Path(src)
    check_checkpoint_output(out, what="--out")
    state, meta = read_weights(src)
    official = meta["format"] == "official"
    offset = settings.interpolate_offset
    if offset is None:
        offset = 0.1 if official else 0.0
    hf_head = (meta["hf_config"] or {}).get("depth_estimation_type")
    name = src.name.lower()
    if official:
        # The tensors do not say which head was trained: the official relative checkpoint is
        # depth_anything_v2_<enc>.pth, the metric ones (and DeCompTeleop's) have "metric".
        trained_head = "metric" if ("metric" in name or meta["wrapped"]) else "relative"
    else:
        trained_head = hf_head or "unknown"  # no config.json beside the safetensors
    overrides: dict[str, Any] = dict(
        num_heads=settings.num_heads,
        intermediate_layers=settings.intermediate_layers,
        interpolate_offset=float(offset),
        input_size=int(settings.input_size),
        head="relative" if settings.relative else "metric",
    )
    if settings.max_depth is not None:
        overrides["max_depth"] = float(settings.max_depth)
    elif not (meta["hf_config"] or {}).get("max_depth") or hf_head != "metric":
        overrides["max_depth"] = 80.0 if "vkitti" in name else 20.0
    try:
        config = infer_depth_config(state, meta["hf_config"], **overrides)
    except CheckpointError as e:
        raise CheckpointError(f"{src}: {e}") from None
    params = official_to_params(state, config, source=str(src))
    problems = depth_param_problems(params, config)
    if problems:
        raise CheckpointError(
            f"{src}: tensors do not fit the model ({len(problems)} difference(s), e.g. "
            f"{problems[0]})"
        )
    source = {
        "file": str(src.resolve()),
        "format": meta["format"] + (" (wrapped: {'model': ...}, module.)" * meta["wrapped"]),
        "trained_head": trained_head,
        "note": (
            "relative-depth weights loaded with an untrained metric interpretation: use as an "
            "initialisation for metric finetuning, not as metric depth"
            if trained_head == "relative" and config.head == "metric"
            else ""
        ),
    }
    save_checkpoint(out, params, {"kind": "depth", "model": config.to_dict(), "source": source})
    return config


def conversion_summary(ckpt: str | Path) -> tuple[str, str]:
    """What ``jaxcomp convert depth`` reports about a checkpoint it wrote.

    Args:
        ckpt: a converted checkpoint directory.

    Returns:
        (one line "ViT width W, B blocks, H heads, head metric, max depth D m" (or "relative
        inverse depth"), the conversion's warning note or "").

    Raises:
        CheckpointError: no readable depth ``config.json``.
    """
    # local: start-up time (the convert/train depth parsers import this module)
    from jaxcomp.checkpoint import CONFIG_NAME
    from jaxcomp.models.depth import DepthConfig

    path = Path(ckpt) / CONFIG_NAME
    try:
        cfg = json.loads(path.read_text())
        config = DepthConfig.from_dict(cfg["model"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: not a converted depth checkpoint config ({e})") from None
    kind = (
        f"metric, max depth {config.max_depth:g} m"
        if config.head == "metric"
        else "relative inverse depth"
    )
    line = (
        f"ViT width {config.embed_dim}, {config.depth} blocks, {config.num_heads} heads, "
        f"head {kind}"
    )
    return line, str((cfg.get("source") or {}).get("note") or "")
