"""``jaxcomp train depth --data SEQ... --init CKPT --out WORKDIR``: metric depth finetuning.

The loss, optimiser, settings and loop are :mod:`jaxcomp.tasks.depth`. ``--config FILE.json``
reads the settings from an experiment config (``train/configs/``); flags given beside it
override the file's values. Every numeric option's type and range is its
:class:`~jaxcomp.tasks.depth.DepthTrainConfig` field's domain, so a bad value is refused while
parsing, before anything is loaded.
"""

from __future__ import annotations

import argparse
import dataclasses

from jaxcomp.errors import UsageError


def _defaults() -> dict:
    """DepthTrainConfig's field defaults; every field has a flag of the same name."""
    from jaxcomp.tasks.depth import DepthTrainConfig

    return {f.name: f.default for f in dataclasses.fields(DepthTrainConfig)}


def configure(parser: argparse.ArgumentParser) -> None:
    from jaxcomp.cli.options import add_force_new, add_progress
    from jaxcomp.domains import arg_type, domain_of
    from jaxcomp.tasks.depth import DepthTrainConfig

    # Defaults live in DepthTrainConfig (the one source); a flag left out stays None here so
    # that --config values are only replaced by flags actually given.
    d = _defaults()
    t = lambda name: arg_type(DepthTrainConfig, name)  # noqa: E731
    dom = lambda name: domain_of(DepthTrainConfig, name).describe()  # noqa: E731
    parser.add_argument("--config", metavar="FILE.json",
                        help="experiment config (train/configs/*.json); flags override it")
    parser.add_argument("--data", nargs="+", metavar="SEQ",
                        help="sequence directories (or folders of them); required without "
                             "--config")  # fmt: skip
    parser.add_argument("--init", metavar="CKPT", help="checkpoint or workdir to start from; "
                                                       "required without --config")  # fmt: skip
    parser.add_argument("--out", required=True, metavar="WORKDIR",
                        help="training workdir, a folder (resumed if it holds a run)")
    add_force_new(parser, "")
    parser.add_argument("--steps", type=t("steps"),
                        help=f"optimizer steps, {dom('steps')} (default {d['steps']})")
    parser.add_argument("--batch", type=t("batch"),
                        help=f"global batch size, {dom('batch')} (default {d['batch']})")
    parser.add_argument("--lr", type=t("lr"),
                        help=f"encoder learning rate, {dom('lr')} (default {d['lr']:g})")
    parser.add_argument("--head-lr-mult", type=t("head_lr_mult"),
                        help=f"head lr = lr x this, {dom('head_lr_mult')} "
                             f"(default {d['head_lr_mult']:g})")  # fmt: skip
    parser.add_argument("--weight-decay", type=t("weight_decay"),
                        help=f"AdamW weight decay, {dom('weight_decay')} "
                             f"(default {d['weight_decay']:g})")  # fmt: skip
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction,
                        help="bfloat16 compute (fp32 params)")  # fmt: skip
    parser.add_argument("--freeze-encoder", action=argparse.BooleanOptionalAction,
                        help="train the head only")  # fmt: skip
    parser.add_argument("--input-size", type=t("input_size"),
                        help=f"network short side, {dom('input_size')} (default: the init "
                             "checkpoint's)")  # fmt: skip
    parser.add_argument("--min-depth", type=t("min_depth"),
                        help=f"loss range lower bound in m, {dom('min_depth')} "
                             f"(default {d['min_depth']:g})")  # fmt: skip
    parser.add_argument("--max-depth", type=t("max_depth"),
                        help=f"loss range upper bound in m, above --min-depth "
                             f"(default {d['max_depth']:g})")  # fmt: skip
    parser.add_argument("--ckpt-every", type=t("ckpt_every"),
                        help=f"checkpoint period, {dom('ckpt_every')} (default {d['ckpt_every']})")
    parser.add_argument("--log-every", type=t("log_every"),
                        help=f"metrics period, {dom('log_every')} (default {d['log_every']})")
    parser.add_argument("--seed", type=t("seed"), metavar="N",
                        help=f"batch and PRNG seed, {dom('seed')} (default {d['seed']})")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    from jaxcomp.tasks import load_config
    from jaxcomp.tasks.depth import DepthTrainConfig, train_depth

    given = {k: getattr(args, k) for k in _defaults() if getattr(args, k) is not None}
    if args.config:
        _, config = load_config(args.config, given, task="depth")
    else:
        missing = [f"--{k}" for k in ("data", "init") if k not in given]
        if missing:
            raise UsageError(f"the following arguments are required: {', '.join(missing)} "
                             "(or --config FILE.json)")  # fmt: skip
        config = DepthTrainConfig(**given)
    state, rows = train_depth(config, args.out, progress=not args.no_progress,
                              force_new=args.force_new, argv=getattr(args, "_argv", None))
    last = f", last loss {rows[-1]['loss']:.4f}" if rows else ""
    print(f"{args.out}: at step {int(state.step)}{last}")
    return 0
