"""Metric depth: finetuning (SiLog loss, AdamW, :func:`train_depth`) and prediction over files.

Loss: the scale-invariant log loss of Depth Anything V2's metric finetuning (the paper's
L_depth, lambda = 0.5), over valid pixels (label in [min_depth, max_depth], default 0.2-20 m):

    d_i = log(label_i) - log(pred_i),   L = sqrt(mean(d^2) - lambda * mean(d)^2),

computed over all valid pixels of the batch. AdamW (weight decay 0.01), encoder lr ``lr``
(5e-6) and head lr ``lr x head_lr_mult`` (10x) through ``optax.multi_transform``, each with
poly decay (power 0.9) to 0 at ``steps``. Augmentation: random horizontal flip (p = 0.5).

Frames (RGB + depth) of the ``data`` sequences are drawn uniformly at random per step
(:class:`jaxcomp.data.sampler.FrameSampler`, a pure function of seed and step, so a resumed run
sees the same batches). The network runs through ``predict_depth`` at the sequences' image size
(the first sequence's; others are resized), so training sees the same preprocessing as
inference. The loop, checkpoints, resume and sharding are ``jaxcomp.training.fit``.

:func:`predict_depth_files` is ``jaxcomp depth``: for each image (or each rgb frame of a
jaxcomp-sequence/1 directory) it writes

* ``<name>.npy``: float32 (H, W) metres at the image size;
* ``<name>.png``: 16-bit depth in millimetres (0 = unknown, clipped at 65.535 m);
* ``<name>_preview.png``: turbo colour map, near = warm (red), far = cool (blue).

Frames of a sequence go to ``OUT/<sequence dir name>/<rgb file stem>.*``. A relative-head
checkpoint writes ``<name>.npy`` as relative inverse depth and no millimetre PNG: it is not
metric.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from jaxcomp._io import atomic_write_bytes
from jaxcomp.errors import JaxcompError

__all__ = [
    "silog_loss",
    "make_depth_optimizer",
    "make_depth_loss",
    "DepthTrainConfig",
    "train_depth",
    "IMAGE_SUFFIXES",
    "colourise",
    "write_depth_outputs",
    "predict_depth_files",
]

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}

# ------------------------------------------------------------------------------------ training


def silog_loss(pred, label, min_depth: float = 0.2, max_depth: float = 20.0, lam: float = 0.5):
    """Scale-invariant log loss over valid pixels.

    Args:
        pred: float (..., H, W) predicted metres (> 0).
        label: float (..., H, W) metres; 0 / out of [min_depth, max_depth] / non-finite = ignored.
        min_depth: valid range start [m].
        max_depth: valid range end [m].
        lam: lambda (0.5: half scale-invariant).

    Returns:
        (loss scalar float32, number of valid pixels).
    """
    import jax.numpy as jnp

    label = jnp.nan_to_num(label.astype(jnp.float32))
    valid = (label >= min_depth) & (label <= max_depth)
    n = valid.sum()
    log_pred = jnp.log(jnp.maximum(pred.astype(jnp.float32), 1e-6))
    d = jnp.where(valid, jnp.log(jnp.where(valid, label, 1.0)) - log_pred, 0.0)
    denom = jnp.maximum(n, 1)
    mean_d2 = (d * d).sum() / denom
    mean_d = d.sum() / denom
    # The clamp keeps the sqrt's gradient finite when the residual is (numerically) a pure scale.
    return jnp.sqrt(jnp.maximum(mean_d2 - lam * mean_d * mean_d, 1e-12)), n


def make_depth_optimizer(
    steps: int,
    lr: float = 5e-6,
    head_lr_mult: float = 10.0,
    weight_decay: float = 0.01,
    freeze_encoder: bool = False,
):
    """AdamW with per-group poly(0.9) decayed learning rates (encoder lr, head lr x mult).

    Args:
        steps: schedule length.
        lr: encoder peak learning rate.
        head_lr_mult: head lr = lr x head_lr_mult.
        weight_decay: AdamW decoupled weight decay.
        freeze_encoder: the encoder gets zero updates.

    Returns:
        An optax GradientTransformation for {"encoder": ..., "head": ...} trees.
    """
    import optax

    def group(peak):
        sched = optax.polynomial_schedule(peak, 0.0, power=0.9, transition_steps=max(steps, 1))
        return optax.adamw(sched, b1=0.9, b2=0.999, weight_decay=weight_decay)

    enc = optax.set_to_zero() if freeze_encoder else group(lr)
    return optax.multi_transform(
        {"encoder": enc, "head": group(lr * head_lr_mult)},
        {"encoder": "encoder", "head": "head"},
    )


def make_depth_loss(config, min_depth=0.2, max_depth=20.0, freeze_encoder=False) -> Callable:
    """``loss_fn(params, batch, rng)`` for ``jaxcomp.training.fit``.

    Args:
        config: the DepthConfig the network runs with (its dtype is the compute dtype).
        min_depth: valid label range start [m].
        max_depth: valid label range end [m].
        freeze_encoder: stop the encoder's gradient (pairs with a frozen-encoder optimizer).

    Returns:
        ``loss_fn(params, batch, rng) -> (loss, {"valid_px": float32})`` with ``batch`` =
        {"rgb": float32 (B, H, W, 3) in [0, 1], "depth": float32 (B, H, W) metres}.
    """
    import jax

    from jaxcomp.models.depth import predict_depth

    def loss_fn(params, batch, rng):
        del rng
        if freeze_encoder:
            params = {"encoder": jax.lax.stop_gradient(params["encoder"]), "head": params["head"]}
        pred = predict_depth(params, config, batch["rgb"])
        loss, n = silog_loss(pred, batch["depth"], min_depth, max_depth)
        return loss, {"valid_px": n.astype("float32")}

    return loss_fn


def _flag(name: str) -> str:
    return f"{name} (--{name.replace('_', '-')})"


def _check_int(name: str, v: Any, lo: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        what = "a positive integer" if lo == 1 else f"an integer >= {lo}"
        raise JaxcompError(f"{_flag(name)} must be {what}, got {v!r}")


def _check_float(name: str, v: Any, positive: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise JaxcompError(f"{_flag(name)} must be a finite number, got {v!r}")
    if (v <= 0) if positive else (v < 0):
        raise JaxcompError(f"{_flag(name)} must be {'> 0' if positive else '>= 0'}, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class DepthTrainConfig:
    """Settings of a metric depth finetuning run (``jaxcomp train depth``, ``train/run.py``).

    Validated on construction: a bad value raises ``JaxcompError`` with one line naming the
    field and its command-line flag.

    Attributes:
        data: sequence directories, or folders of them (a single string is one path).
        init: checkpoint or training workdir to start from (a depth model; its head is
            trained as metric).
        steps: total optimizer steps (also the poly-decay length).
        batch: global batch size (must divide over the devices).
        lr: encoder peak learning rate.
        head_lr_mult: head lr = lr x head_lr_mult.
        weight_decay: AdamW decoupled weight decay.
        bf16: bfloat16 compute (parameters stay float32).
        freeze_encoder: train the head only.
        input_size: network short side (multiple of 14 after rounding); None keeps the init's.
        min_depth: loss range start [m], > 0 (labels below are ignored).
        max_depth: loss range end [m] (labels above are ignored).
        ckpt_every: checkpoint period in steps.
        log_every: metrics period in steps.
        seed: batch-sampling and PRNG seed, >= 0.
    """

    data: tuple[str, ...]
    init: str
    steps: int = 2000
    batch: int = 4
    lr: float = 5e-6
    head_lr_mult: float = 10.0
    weight_decay: float = 0.01
    bf16: bool = False
    freeze_encoder: bool = False
    input_size: int | None = None
    min_depth: float = 0.2
    max_depth: float = 20.0
    ckpt_every: int = 500
    log_every: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        data = self.data
        if isinstance(data, str | os.PathLike):
            data = (data,)
        if not isinstance(data, list | tuple) or not data:
            raise JaxcompError(f"{_flag('data')} must name at least one sequence, got {data!r}")
        data = tuple(os.fspath(p) if isinstance(p, os.PathLike) else p for p in data)
        if not all(isinstance(p, str) and p for p in data):
            raise JaxcompError(f"{_flag('data')} must be non-empty path strings, got {data!r}")
        object.__setattr__(self, "data", data)
        init = os.fspath(self.init) if isinstance(self.init, os.PathLike) else self.init
        if not isinstance(init, str) or not init:
            raise JaxcompError(f"{_flag('init')} must be a checkpoint path, got {init!r}")
        object.__setattr__(self, "init", init)
        for name in ("steps", "batch", "ckpt_every", "log_every"):
            _check_int(name, getattr(self, name), 1)
        _check_int("seed", self.seed, 0)
        if self.input_size is not None:
            _check_int("input_size", self.input_size, 1)
        for name, positive in (("lr", True), ("head_lr_mult", False), ("weight_decay", False),
                               ("min_depth", True), ("max_depth", True)):  # fmt: skip
            object.__setattr__(self, name, _check_float(name, getattr(self, name), positive))
        if self.min_depth >= self.max_depth:
            raise JaxcompError(
                f"{_flag('min_depth')} {self.min_depth:g} must be below "
                f"{_flag('max_depth')} {self.max_depth:g}"
            )
        for name in ("bf16", "freeze_encoder"):
            if not isinstance(getattr(self, name), bool):
                raise JaxcompError(f"{_flag(name)} must be true or false, "
                                   f"got {getattr(self, name)!r}")  # fmt: skip

    def replace(self, **changes) -> DepthTrainConfig:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON values (``data`` as a list): what ``train/configs/*.json`` hold."""
        d = dataclasses.asdict(self)
        d["data"] = list(self.data)
        return d


def train_depth(config: DepthTrainConfig, out: str | os.PathLike, *, progress: bool = True):
    """Finetunes a depth checkpoint on sequences' depth; resumes ``out`` if it holds a run.

    Loads ``config.init`` (its model config, with a metric head and float32 parameters;
    ``input_size`` replaced if set), draws batches with :class:`FrameSampler`, and trains with
    :func:`make_depth_optimizer` and :func:`make_depth_loss` through ``jaxcomp.training.fit``.
    Several hosts (``maybe_initialize_distributed``) each feed rows ``process_index::
    process_count`` of every global batch.

    Args:
        config: the run's settings.
        out: training workdir (``config.json``, ``checkpoints/<step>/``, ``metrics.jsonl``).
        progress: show a tqdm bar.

    Returns:
        (final TrainState, the metrics rows this call logged).

    Raises:
        JaxcompError: the batch does not divide over the devices, ``init`` is not a depth
            checkpoint, a sequence is unusable, or the loss went non-finite.
    """
    import jax

    from jaxcomp.checkpoint import load_checkpoint
    from jaxcomp.data.sampler import FrameSampler
    from jaxcomp.models.depth import DepthConfig
    from jaxcomp.training import fit, maybe_initialize_distributed

    maybe_initialize_distributed()
    if config.batch % jax.device_count():
        raise JaxcompError(
            f"--batch {config.batch} does not divide over {jax.device_count()} devices"
        )
    params, init_cfg = load_checkpoint(config.init)
    if init_cfg.get("kind") != "depth":
        raise JaxcompError(f"{config.init}: a {init_cfg.get('kind')!r} checkpoint, not depth")
    model = DepthConfig.from_dict(init_cfg["model"]).replace(head="metric", dtype="float32")
    if config.input_size:
        model = model.replace(input_size=config.input_size)
    compute = model.replace(dtype="bfloat16") if config.bf16 else model
    sampler = FrameSampler(config.data, config.batch, seed=config.seed)
    tx = make_depth_optimizer(config.steps, config.lr, config.head_lr_mult, config.weight_decay,
                              config.freeze_encoder)  # fmt: skip
    loss_fn = make_depth_loss(compute, config.min_depth, config.max_depth, config.freeze_encoder)
    train = {
        k: getattr(config, k)
        for k in ("steps", "batch", "lr", "head_lr_mult", "weight_decay", "bf16",
                  "freeze_encoder", "min_depth", "max_depth", "seed")  # fmt: skip
    }
    run_config = {
        "kind": "depth",
        "model": model.to_dict(),
        "source": {"init": str(Path(config.init).resolve()),
                   "init_source": init_cfg.get("source")},  # fmt: skip
        "train": {"data": list(config.data), **train}
        | {"image_size": list(sampler.size), "devices": jax.device_count()},
    }
    get_batch = sampler
    if jax.process_count() > 1:  # each host feeds its rows of the global batch
        pi, pc = jax.process_index(), jax.process_count()
        get_batch = lambda step: {k: v[pi::pc] for k, v in sampler(step).items()}  # noqa: E731
    return fit(
        out,
        init_params=params,
        tx=tx,
        loss_fn=loss_fn,
        get_batch=get_batch,
        steps=config.steps,
        config=run_config,
        ckpt_every=config.ckpt_every,
        log_every=config.log_every,
        seed=config.seed,
        progress=progress,
        desc="train depth",
    )


# ---------------------------------------------------------------------------------- prediction


def colourise(depth: np.ndarray, near_is_high: bool = False) -> np.ndarray:
    """Turbo preview, near = warm.

    Args:
        depth: float (H, W) metres (or relative inverse depth if ``near_is_high``).
        near_is_high: True for inverse depth (large values are near).

    Returns:
        uint8 (H, W, 3) RGB.
    """
    from matplotlib import colormaps

    v = np.asarray(depth, np.float64)
    finite = np.isfinite(v) & (v > 0)
    lo, hi = (np.percentile(v[finite], [2, 98]) if finite.any() else (0.0, 1.0))
    t = np.clip((v - lo) / max(hi - lo, 1e-9), 0, 1)
    if not near_is_high:
        t = 1.0 - t  # turbo's top end is red: put small depths there
    rgb = colormaps["turbo"](t)[..., :3]
    rgb[~finite] = 0
    return (rgb * 255 + 0.5).astype(np.uint8)


def _png_bytes(path: Path, img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise JaxcompError(f"{path}: cannot encode image")
    return buf.tobytes()


def write_depth_outputs(out_dir: Path, name: str, depth: np.ndarray, relative: bool) -> None:
    """Writes ``name.npy``, ``name.png`` (mm, metric only) and ``name_preview.png`` atomically.

    Args:
        out_dir: destination folder (created).
        name: file stem.
        depth: float (H, W) metres, or relative inverse depth if ``relative``.
        relative: the depth is not metric (no millimetre PNG; preview near = high).
    """
    import cv2

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    depth = np.asarray(depth, np.float32)
    buf = io.BytesIO()
    np.save(buf, depth)
    atomic_write_bytes(out_dir / f"{name}.npy", buf.getvalue())
    if not relative:
        mm = np.clip(np.round(np.nan_to_num(depth) * 1000.0), 0, 65535).astype(np.uint16)
        atomic_write_bytes(out_dir / f"{name}.png", _png_bytes(out_dir / f"{name}.png", mm))
    preview = cv2.cvtColor(colourise(depth, near_is_high=relative), cv2.COLOR_RGB2BGR)
    path = out_dir / f"{name}_preview.png"
    atomic_write_bytes(path, _png_bytes(path, preview))


def _read_image(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise JaxcompError(f"{path}: cannot decode image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _jobs(inputs, out: Path) -> list[tuple[Callable[[], np.ndarray], Path, str]]:
    """(loader, out_dir, name) for every frame, validating all inputs before any work."""
    jobs = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            from jaxcomp.data.sequence import load_sequence

            seq = load_sequence(p)
            sub = out / p.resolve().name
            for i in range(len(seq)):
                jobs.append((lambda s=seq, i=i: s.rgb(i), sub, seq.rgb_path(i).stem))
        elif p.is_file():
            if p.suffix.lower() not in IMAGE_SUFFIXES:
                raise JaxcompError(f"{p}: not an image ({', '.join(sorted(IMAGE_SUFFIXES))})")
            jobs.append((lambda p=p: _read_image(p), out, p.stem))
        else:
            raise JaxcompError(f"{p}: no such image or sequence directory")
    return jobs


def predict_depth_files(ckpt, inputs, out, *, progress: bool = True) -> tuple[int, bool]:
    """Predicts depth for images and sequence frames and writes the files of the module doc.

    Args:
        ckpt: converted depth checkpoint or training workdir.
        inputs: image files and/or jaxcomp-sequence/1 directories.
        out: output folder.
        progress: show a tqdm bar.

    Returns:
        (number of images written, whether the checkpoint is relative-depth).

    Raises:
        JaxcompError: the checkpoint is not a usable depth model, or an input is missing, not
            an image, or undecodable.
    """
    import jax
    from tqdm import tqdm

    from jaxcomp.checkpoint import load_depth_model
    from jaxcomp.models.depth import predict_depth

    params, config = load_depth_model(ckpt)
    out = Path(out)
    jobs = _jobs(inputs, out)
    predict = jax.jit(predict_depth, static_argnums=1)
    params = jax.device_put(params)
    relative = config.head == "relative"
    for load, out_dir, name in tqdm(jobs, desc="depth", unit="img", disable=not progress):
        rgb = load().astype(np.float32) / 255.0
        depth = np.asarray(predict(params, config, rgb))
        write_depth_outputs(out_dir, name, depth, relative)
    return len(jobs), relative
