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

An image ``x.png`` gives ``OUT/x.*`` and the frames of a sequence ``S`` go to
``OUT/S/<rgb file stem>.*``; inputs from several folders keep their paths below the folder that
holds them all, so outputs never collide (:func:`plan_depth_jobs`). ``OUT`` is written whole or
not at all. A relative-head checkpoint writes ``<name>.npy`` as relative inverse depth and no
millimetre PNG: it is not metric.
"""

from __future__ import annotations

import dataclasses
import io
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any

import cv2
import numpy as np

from jaxcomp import interrupts
from jaxcomp._io import atomic_write_bytes, check_output, staged_dir
from jaxcomp._progress import tqdm
from jaxcomp.data.sampler import FrameSampler
from jaxcomp.data.sequence import load_sequence
from jaxcomp.domains import check_fields, domain_of, setting
from jaxcomp.errors import CheckpointError, ConfigError, JaxcompError
from jaxcomp.models.convert_depth import INPUT_SIZE

__all__ = [
    "silog_loss",
    "make_depth_optimizer",
    "make_depth_loss",
    "DepthTrainConfig",
    "train_depth",
    "IMAGE_SUFFIXES",
    "colourise",
    "write_depth_outputs",
    "DepthJob",
    "plan_depth_jobs",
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
    # local: start-up time (`jaxcomp train depth` parses with this module)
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
    # local: start-up time (`jaxcomp train depth` parses with this module)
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
    # local: start-up time (`jaxcomp train depth` parses with this module)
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


@dataclass(frozen=True)
class DepthTrainConfig:
    """Settings of a metric depth finetuning run (``jaxcomp train depth``, ``train/run.py``).

    Each numeric field declares its domain (:func:`jaxcomp.domains.setting`), which the
    dataclass checks on construction and ``jaxcomp train depth`` uses to type its options; a
    bad value raises ``ConfigError`` with one line naming the field.

    Attributes:
        data: sequence directories, or folders of them (a single string is one path).
        init: checkpoint or training workdir to start from (a depth model; its head is
            trained as metric).
        steps: total optimizer steps (also the poly-decay length), >= 1.
        batch: global batch size (must divide over the devices), >= 1.
        lr: encoder peak learning rate, > 0.
        head_lr_mult: head lr = lr x head_lr_mult, >= 0.
        weight_decay: AdamW decoupled weight decay, >= 0.
        bf16: bfloat16 compute (parameters stay float32).
        freeze_encoder: train the head only.
        input_size: network short side (a multiple of 14 after rounding up; the domain is
            :data:`jaxcomp.models.convert_depth.INPUT_SIZE`); None keeps the init's.
        min_depth: loss range start [m], > 0 (labels below are ignored).
        max_depth: loss range end [m], above ``min_depth`` (labels above are ignored).
        ckpt_every: checkpoint period in steps, >= 1.
        log_every: metrics period in steps, >= 1.
        seed: batch-sampling and PRNG seed, in [0, 2^32).
    """

    data: tuple[str, ...] = setting(kind="str", sequence=True)
    init: str = setting(kind="str")
    steps: int = setting(2000, ge=1)
    batch: int = setting(4, ge=1)
    lr: float = setting(5e-6, gt=0.0)
    head_lr_mult: float = setting(10.0, ge=0.0)
    weight_decay: float = setting(0.01, ge=0.0)
    bf16: bool = False
    freeze_encoder: bool = False
    input_size: int | None = setting(None, kind="int", **INPUT_SIZE)
    min_depth: float = setting(0.2, gt=0.0)
    max_depth: float = setting(20.0, gt=0.0)
    ckpt_every: int = setting(500, ge=1)
    log_every: int = setting(10, ge=1)
    seed: int = setting(0, ge=0, le=2**32 - 1)

    def __post_init__(self) -> None:
        data = self.data
        if isinstance(data, str | os.PathLike):
            data = (data,)
        if not isinstance(data, list | tuple):
            raise ConfigError(f"data must be a path or a list of paths, got {data!r}")
        data = tuple(os.fspath(p) if isinstance(p, os.PathLike) else p for p in data)
        object.__setattr__(self, "data", data)
        if isinstance(self.init, os.PathLike):
            object.__setattr__(self, "init", os.fspath(self.init))
        check_fields(self)
        if not all(self.data):
            raise ConfigError(f"data must be non-empty paths, got {list(self.data)}")
        if not self.init:
            raise ConfigError("init must be a checkpoint path, got ''")
        # A domain admits 2.0 for an integer and 1 for a number (JSON has one number type):
        # store each as its own type.
        for name, kind in _NUMBER_KINDS.items():
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, int(v) if kind == "int" else float(v))
        if self.min_depth >= self.max_depth:
            raise ConfigError(
                f"min_depth {self.min_depth:g} must be below max_depth {self.max_depth:g}"
            )
        for name in ("bf16", "freeze_encoder"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")

    def replace(self, **changes) -> DepthTrainConfig:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON values (``data`` as a list): what ``train/configs/*.json`` hold."""
        d = dataclasses.asdict(self)
        d["data"] = list(self.data)
        return d


def _number_kinds(cls) -> dict[str, str]:
    """Field name -> "int" or "float" for the numeric fields of ``cls``, from their domains."""
    kinds = {}
    for f in dataclasses.fields(cls):
        try:
            kind = domain_of(cls, f.name).kind
        except KeyError:  # no domain: a flag (bf16, freeze_encoder)
            continue
        if kind in ("int", "float"):
            kinds[f.name] = kind
    return kinds


_NUMBER_KINDS = _number_kinds(DepthTrainConfig)


def train_depth(config: DepthTrainConfig, out: str | os.PathLike, *, progress: bool = True,
                force_new: bool = False, argv=None):
    """Finetunes a depth checkpoint on sequences' depth; resumes ``out`` if it holds a run of
    the same settings (:func:`jaxcomp.training.check_resume`: the data compared by content).

    Loads ``config.init`` (its model config, with a metric head and float32 parameters;
    ``input_size`` replaced if set), draws batches with :class:`FrameSampler`, and trains with
    :func:`make_depth_optimizer` and :func:`make_depth_loss` through ``jaxcomp.training.fit``.
    Several hosts (``maybe_initialize_distributed``) each feed rows ``process_index::
    process_count`` of every global batch.

    Args:
        config: the run's settings.
        out: training workdir (``config.json``, ``checkpoints/<step>/``, ``metrics.jsonl``).
        progress: show a tqdm bar.
        force_new: remove the workdir's previous run (:func:`jaxcomp.training.start_afresh`)
            and start afresh instead of resuming it.
        argv: the command line recorded in config.json's history.

    Returns:
        (final TrainState, the metrics rows this call logged).

    Raises:
        JaxcompError: ``out`` is a file or cannot be written, ``init`` is missing, a sequence
            is missing or invalid (all before the checkpoint is loaded), the batch does not
            divide over the devices, ``init`` is not a depth checkpoint, a frame cannot be
            decoded, or the loss went non-finite.
    """

    out = Path(out)
    check_output(out, "dir", what="--out")
    if not Path(config.init).exists():
        raise CheckpointError(f"{config.init}: --init checkpoint not found")
    # Opening the sequences validates them all (metadata, frame tables, files) before anything
    # heavy is loaded; frames are decoded only when drawn.
    sampler = FrameSampler(config.data, config.batch, seed=config.seed)

    # local: start-up time (`jaxcomp train depth` parses with this module)
    import jax

    from jaxcomp.data import resolve_sequences
    from jaxcomp.models.depth import load_depth_checkpoint
    from jaxcomp.training import (
        check_resume,
        data_digests,
        fit,
        maybe_initialize_distributed,
        start_afresh,
    )

    digests = data_digests(resolve_sequences(config.data))
    train = {
        k: getattr(config, k)
        for k in ("steps", "batch", "lr", "head_lr_mult", "weight_decay", "bf16",
                  "freeze_encoder", "min_depth", "max_depth", "seed")  # fmt: skip
    }
    source_init = str(Path(config.init).resolve())
    if not force_new:  # refused before the checkpoint loads; fit compares the whole again
        check_resume(out, {"kind": "depth", "source": {"init": source_init},
                           "train": {"data": list(config.data), **train},
                           "data_sha256": digests})
    maybe_initialize_distributed()
    if config.batch % jax.device_count():
        raise JaxcompError(
            f"--batch {config.batch} does not divide over {jax.device_count()} devices"
        )
    params, model, init_cfg = load_depth_checkpoint(config.init)
    model = model.replace(head="metric", dtype="float32")
    if config.input_size:
        model = model.replace(input_size=config.input_size)
    compute = model.replace(dtype="bfloat16") if config.bf16 else model
    tx = make_depth_optimizer(config.steps, config.lr, config.head_lr_mult, config.weight_decay,
                              config.freeze_encoder)  # fmt: skip
    loss_fn = make_depth_loss(compute, config.min_depth, config.max_depth, config.freeze_encoder)
    run_config = {
        "kind": "depth",
        "model": model.to_dict(),
        "source": {"init": source_init, "init_source": init_cfg.get("source")},  # fmt: skip
        "train": {"data": list(config.data), **train}
        | {"image_size": list(sampler.size), "devices": jax.device_count()},
        "data_sha256": digests,
    }
    if force_new:
        start_afresh(out)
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
        argv=argv,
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
    # local: start-up time (`jaxcomp train depth` parses with this module)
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
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise JaxcompError(f"{path}: cannot decode image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# What write_depth_outputs may write per image (the millimetre PNG only for a metric model).
_OUTPUT_SUFFIXES = (".npy", ".png", "_preview.png")


@dataclass(frozen=True)
class DepthJob:
    """One image to predict: how to read it and where its outputs go.

    Attributes:
        load: reads the image, uint8 (H, W, 3) RGB.
        rel_dir: its output folder, relative to OUT.
        name: its output file stem.
        source: the image file (for messages).
    """

    load: Callable[[], np.ndarray]
    rel_dir: PurePath
    name: str
    source: Path


def _image_problem(p: Path) -> str | None:
    if p.suffix.lower() not in IMAGE_SUFFIXES:
        return f"not an image ({', '.join(sorted(IMAGE_SUFFIXES))})"
    if not cv2.haveImageReader(str(p)):  # reads the file's signature only
        return "not a readable image (unknown or damaged format)"
    return None


def plan_depth_jobs(inputs, out: str | os.PathLike = "OUT") -> list[DepthJob]:
    """Every frame to predict, with its output place, validating all inputs before any work.

    Outputs mirror the inputs' layout below the folder that holds them all: with every input in
    one folder (the usual case), an image ``x.png`` gives ``OUT/x.*`` and a sequence ``S`` gives
    ``OUT/S/<rgb file stem>.*``; inputs from several folders keep the path from their common
    folder (``a/S`` and ``b/S`` give ``OUT/a/S/`` and ``OUT/b/S/``), so outputs cannot collide
    by name.

    Args:
        inputs: image files and/or jaxcomp-sequence/1 directories.
        out: the output folder, for messages.

    Returns:
        The jobs, in input order.

    Raises:
        JaxcompError: an input is missing, not an image, undecodable by type, an invalid
            sequence, or two inputs would write the same output file (one line naming both).
    """

    paths = [Path(p) for p in inputs]
    if not paths:
        raise JaxcompError("no input images or sequences")
    for p in paths:
        if p.is_file():
            why = _image_problem(p)
            if why:
                raise JaxcompError(f"{p}: {why}")
        elif not p.is_dir():
            raise JaxcompError(f"{p}: no such image or sequence directory")
    base = Path(os.path.commonpath([str(p.resolve().parent) for p in paths]))
    jobs: list[DepthJob] = []
    for p in paths:
        rel = PurePath(p.resolve().relative_to(base))
        if p.is_dir():
            seq = load_sequence(p)
            for i in range(len(seq)):
                src = seq.rgb_path(i)
                jobs.append(DepthJob(lambda s=seq, i=i: s.rgb(i), rel, src.stem, src))
        else:
            jobs.append(DepthJob(lambda p=p: _read_image(p), rel.parent, p.stem, p))
    _refuse_collisions(jobs, Path(out))
    return jobs


def _refuse_collisions(jobs: list[DepthJob], out: Path) -> None:
    writes: dict[PurePath, Path] = {}
    for job in jobs:
        for suffix in _OUTPUT_SUFFIXES:
            key = job.rel_dir / f"{job.name}{suffix}"
            if key in writes:
                raise JaxcompError(
                    f"{writes[key]} and {job.source} would both write {out / key} "
                    "(rename one or predict them in separate runs)"
                )
            writes[key] = job.source
    folders = {d for key in writes for d in key.parents}
    for key, source in writes.items():
        if key in folders:
            raise JaxcompError(f"{source}: its output {out / key} is also a folder "
                               "of other outputs")  # fmt: skip


def _check_depth_output(out: Path, overwrite: bool, inputs, ckpt) -> None:
    check_output(out, "dir", what="--out")
    if not (out.is_dir() and any(out.iterdir())):
        return
    if not overwrite:
        raise JaxcompError(f"{out}: --out exists and is not empty (pass --overwrite to replace "
                           "it, or choose another folder)")  # fmt: skip
    target = out.resolve()
    for p in (*inputs, ckpt):
        if Path(p).resolve().is_relative_to(target):
            raise JaxcompError(f"{p}: lies inside --out {out}, which --overwrite replaces")


def predict_depth_files(ckpt, inputs, out, *, overwrite: bool = False,
                        progress: bool = True) -> tuple[int, bool]:  # fmt: skip
    """Predicts depth for images and sequence frames and writes the files of the module doc.

    All inputs and the output folder are checked before the model is loaded; the output folder
    is written all-or-nothing (:func:`jaxcomp._io.staged_dir`): a failure part way leaves
    ``out`` as it was.

    Args:
        ckpt: converted depth checkpoint or training workdir.
        inputs: image files and/or jaxcomp-sequence/1 directories (layout under ``out``: see
            :func:`plan_depth_jobs`).
        out: output folder; it must not exist, be empty, or (with ``overwrite``) it is replaced
            once the new one is complete.
        overwrite: replace a non-empty ``out``.
        progress: show a tqdm bar.

    Returns:
        (number of images written, whether the checkpoint is relative-depth).

    Raises:
        JaxcompError: ``out`` is unusable, an input is missing, not an image, undecodable or
            collides with another, or the checkpoint is not a usable depth model.
    """
    out = Path(out)
    _check_depth_output(out, overwrite, inputs, ckpt)
    jobs = plan_depth_jobs(inputs, out)
    if not Path(ckpt).exists():
        raise CheckpointError(f"{ckpt}: checkpoint not found")

    # local: start-up time (`jaxcomp train depth` parses with this module)
    import jax

    from jaxcomp.models.depth import load_depth_model, predict_depth

    params, config = load_depth_model(ckpt)
    predict = jax.jit(predict_depth, static_argnums=1)
    params = jax.device_put(params)
    relative = config.head == "relative"
    with staged_dir(out) as tmp:
        for j, job in enumerate(tqdm(jobs, desc="depth", unit="img", disable=not progress)):
            # A safe point per image: Ctrl-C stops here and the staged folder is removed.
            if j == 0:
                interrupts.point("compile")
            else:
                interrupts.checkpoint("work")
            rgb = job.load().astype(np.float32) / 255.0
            depth = np.asarray(predict(params, config, rgb))
            write_depth_outputs(tmp / job.rel_dir, job.name, depth, relative)
    return len(jobs), relative
