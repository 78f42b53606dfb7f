"""``jaxcomp train depth --data SEQ... --init CKPT --out WORKDIR``: metric depth finetuning.

Loss: the scale-invariant log loss of Depth Anything V2's metric finetuning (the paper's
L_depth, lambda = 0.5), over valid pixels (label in [min_depth, max_depth], default 0.2-20 m):

    d_i = log(label_i) - log(pred_i),   L = sqrt(mean(d^2) - lambda * mean(d)^2),

computed over all valid pixels of the batch. AdamW (weight decay 0.01), encoder lr ``--lr``
(5e-6) and head lr ``--lr x --head-lr-mult`` (10x) through ``optax.multi_transform``, each with
poly decay (power 0.9) to 0 at ``--steps``. Augmentation: random horizontal flip (p = 0.5).

Frames (RGB + depth) of the ``--data`` sequences are drawn uniformly at random per step (a pure
function of seed and step, so a resumed run sees the same batches). The network runs through
``predict_depth`` at the sequences' image size (the first sequence's; others are resized),
so training sees the same preprocessing as inference. The loop, checkpoints, resume and sharding
are ``jaxcomp.training.fit``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from jaxcomp.errors import JaxcompError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, metavar="SEQ",
                        help="sequence directories (or folders of them)")  # fmt: skip
    parser.add_argument("--init", required=True, help="checkpoint or workdir to start from")
    parser.add_argument("--out", required=True, help="training workdir (resumed if present)")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=4, help="global batch size")
    parser.add_argument("--lr", type=float, default=5e-6, help="encoder learning rate")
    parser.add_argument("--head-lr-mult", type=float, default=10.0)
    parser.add_argument("--weight-decay", type=float, default=0.01)
    parser.add_argument("--bf16", action="store_true", help="bfloat16 compute (fp32 params)")
    parser.add_argument("--freeze-encoder", action="store_true", help="train the head only")
    parser.add_argument("--input-size", type=int, default=None, help="network short side")
    parser.add_argument("--min-depth", type=float, default=0.2)
    parser.add_argument("--max-depth", type=float, default=20.0, help="loss range upper bound")
    parser.add_argument("--ckpt-every", type=int, default=500)
    parser.add_argument("--log-every", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")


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


def make_depth_loss(config, min_depth=0.2, max_depth=20.0, freeze_encoder=False):
    """``loss_fn(params, batch, rng)`` for ``jaxcomp.training.fit``.

    ``batch`` = {"rgb": float32 (B, H, W, 3) in [0, 1], "depth": float32 (B, H, W) metres}.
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


class FrameSampler:
    """Random (rgb, depth) training batches from sequences, a pure function of (seed, step).

    Decoded frames are cached in memory up to ``cache_bytes``.
    """

    def __init__(self, paths, batch: int, seed: int = 0, flip: bool = True,
                 cache_bytes: int = 2 << 30):  # fmt: skip
        from jaxcomp.data.sequence import load_sequence
        from jaxcomp.evaluation import resolve_sequences

        self.seqs = [load_sequence(p) for p in resolve_sequences(paths)]
        self.frames = []
        for s in self.seqs:
            if not s.has_depth:
                raise JaxcompError(f"{s.path}: training needs depth for every frame")
            self.frames += [(s, i) for i in range(len(s))]
        if not self.frames:
            raise JaxcompError("no frames in the --data sequences")
        self.size = (self.seqs[0].meta.height, self.seqs[0].meta.width)
        self.batch, self.seed, self.flip = batch, seed, flip
        self._cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._cache_left = cache_bytes

    def frame(self, k: int):
        """(rgb float32 (H, W, 3) in [0, 1], depth float32 (H, W) m) of frame k, at ``size``."""
        import cv2

        if k in self._cache:
            return self._cache[k]
        seq, i = self.frames[k]
        rgb, depth = seq.rgb(i), seq.depth(i)
        h, w = self.size
        if rgb.shape[:2] != (h, w):
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        item = (rgb.astype(np.float32) / 255.0, depth.astype(np.float32))
        nbytes = item[0].nbytes + item[1].nbytes
        if nbytes <= self._cache_left:
            self._cache[k] = item
            self._cache_left -= nbytes
        return item

    def __call__(self, step: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.seed, step])
        ks = rng.integers(0, len(self.frames), self.batch)
        flips = rng.random(self.batch) < 0.5
        rgbs, depths = [], []
        for k, f in zip(ks, flips, strict=True):
            rgb, depth = self.frame(int(k))
            if self.flip and f:
                rgb, depth = rgb[:, ::-1], depth[:, ::-1]
            rgbs.append(rgb)
            depths.append(depth)
        return {"rgb": np.stack(rgbs), "depth": np.stack(depths)}


def run(args: argparse.Namespace) -> int:
    import jax

    from jaxcomp.checkpoint import load_checkpoint
    from jaxcomp.models.depth import DepthConfig
    from jaxcomp.training import fit, maybe_initialize_distributed

    maybe_initialize_distributed()
    if args.batch % jax.device_count():
        raise JaxcompError(
            f"--batch {args.batch} does not divide over {jax.device_count()} devices"
        )
    params, init_cfg = load_checkpoint(args.init)
    if init_cfg.get("kind") != "depth":
        raise JaxcompError(f"{args.init}: a {init_cfg.get('kind')!r} checkpoint, not depth")
    config = DepthConfig.from_dict(init_cfg["model"]).replace(head="metric", dtype="float32")
    if args.input_size:
        config = config.replace(input_size=args.input_size)
    train_config = config.replace(dtype="bfloat16") if args.bf16 else config
    sampler = FrameSampler(args.data, args.batch, seed=args.seed)
    tx = make_depth_optimizer(args.steps, args.lr, args.head_lr_mult, args.weight_decay,
                              args.freeze_encoder)  # fmt: skip
    loss_fn = make_depth_loss(train_config, args.min_depth, args.max_depth, args.freeze_encoder)
    run_config = {
        "kind": "depth",
        "model": config.to_dict(),
        "source": {"init": str(Path(args.init).resolve()), "init_source": init_cfg.get("source")},
        "train": {
            k: getattr(args, k)
            for k in ("data", "steps", "batch", "lr", "head_lr_mult", "weight_decay", "bf16",
                      "freeze_encoder", "min_depth", "max_depth", "seed")  # fmt: skip
        }
        | {"image_size": list(sampler.size), "devices": jax.device_count()},
    }
    get_batch = sampler
    if jax.process_count() > 1:  # each host feeds its rows of the global batch
        pi, pc = jax.process_index(), jax.process_count()
        get_batch = lambda step: {k: v[pi::pc] for k, v in sampler(step).items()}  # noqa: E731
    state, rows = fit(
        args.out,
        init_params=params,
        tx=tx,
        loss_fn=loss_fn,
        get_batch=get_batch,
        steps=args.steps,
        config=run_config,
        ckpt_every=args.ckpt_every,
        log_every=args.log_every,
        seed=args.seed,
        progress=not args.no_progress,
        desc="train depth",
    )
    last = f", last loss {rows[-1]['loss']:.4f}" if rows else ""
    print(f"{args.out}: at step {int(state.step)}{last}")
    return 0
