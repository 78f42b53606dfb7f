"""``jaxcomp train depth --data SEQ... --init CKPT --out WORKDIR``: metric depth finetuning.

The loss, optimiser, settings and loop are :mod:`jaxcomp.tasks.depth`. ``--config FILE.json``
reads the settings from an experiment config (``train/configs/``); flags given beside it
override the file's values.
"""

from __future__ import annotations

import argparse
import dataclasses

from jaxcomp.errors import JaxcompError


def _defaults() -> dict:
    """DepthTrainConfig's field defaults; every field has a flag of the same name."""
    from jaxcomp.tasks.depth import DepthTrainConfig

    return {f.name: f.default for f in dataclasses.fields(DepthTrainConfig)}


def configure(parser: argparse.ArgumentParser) -> None:
    # Defaults live in DepthTrainConfig (the one source); a flag left out stays None here so
    # that --config values are only replaced by flags actually given.
    d = _defaults()
    parser.add_argument("--config", metavar="FILE.json",
                        help="experiment config (train/configs/*.json); flags override it")
    parser.add_argument("--data", nargs="+", metavar="SEQ",
                        help="sequence directories (or folders of them); required without "
                             "--config")  # fmt: skip
    parser.add_argument("--init", help="checkpoint or workdir to start from; required without "
                                       "--config")  # fmt: skip
    parser.add_argument("--out", required=True, help="training workdir (resumed if present)")
    parser.add_argument("--steps", type=int, help=f"optimizer steps (default {d['steps']})")
    parser.add_argument("--batch", type=int, help=f"global batch size (default {d['batch']})")
    parser.add_argument("--lr", type=float, help=f"encoder learning rate (default {d['lr']:g})")
    parser.add_argument("--head-lr-mult", type=float,
                        help=f"head lr = lr x this (default {d['head_lr_mult']:g})")
    parser.add_argument("--weight-decay", type=float,
                        help=f"AdamW weight decay (default {d['weight_decay']:g})")
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction,
                        help="bfloat16 compute (fp32 params)")  # fmt: skip
    parser.add_argument("--freeze-encoder", action=argparse.BooleanOptionalAction,
                        help="train the head only")  # fmt: skip
    parser.add_argument("--input-size", type=int,
                        help="network short side (default: the init checkpoint's)")
    parser.add_argument("--min-depth", type=float,
                        help=f"loss range lower bound (default {d['min_depth']:g} m)")
    parser.add_argument("--max-depth", type=float,
                        help=f"loss range upper bound (default {d['max_depth']:g} m)")
    parser.add_argument("--ckpt-every", type=int,
                        help=f"checkpoint period (default {d['ckpt_every']})")
    parser.add_argument("--log-every", type=int, help=f"metrics period (default {d['log_every']})")
    parser.add_argument("--seed", type=int, help=f"batch and PRNG seed (default {d['seed']})")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from jaxcomp.tasks import load_config
    from jaxcomp.tasks.depth import DepthTrainConfig, train_depth

    given = {k: getattr(args, k) for k in _defaults() if getattr(args, k) is not None}
    if args.config:
        _, config = load_config(args.config, given, task="depth")
    else:
        missing = [f"--{k}" for k in ("data", "init") if k not in given]
        if missing:
            raise JaxcompError(f"{' and '.join(missing)} required (or --config FILE.json)")
        config = DepthTrainConfig(**given)
    state, rows = train_depth(config, args.out, progress=not args.no_progress)
    last = f", last loss {rows[-1]['loss']:.4f}" if rows else ""
    print(f"{args.out}: at step {int(state.step)}{last}")
    return 0
