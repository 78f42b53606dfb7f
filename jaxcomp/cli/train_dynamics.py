"""``jaxcomp train dynamics --data SEQ... --learn mu,eta[,gamma] --out WORKDIR``.

Fits the slip gains mu, eta (and gamma, and the depth network with ``--learn ...,depth``) of
the compensation graph from future-frame losses, one (mu, eta) per group
(``--group-by sequence|stage|terrain``), and writes ``WORKDIR/dynamics.json`` for ``eval
offline --dynamics`` and ``demo --dynamics``. The loss, the data and the loop are
:mod:`jaxcomp.tasks.dynamics`; every option's domain is its
:class:`~jaxcomp.tasks.dynamics.DynamicsTrainConfig` field's. ``--config FILE.json`` reads the
settings from an experiment config; flags given beside it override the file's values. A killed
run resumes with the same command.
"""

from __future__ import annotations

import argparse
import dataclasses

from jaxcomp.errors import UsageError


def _defaults() -> dict:
    from jaxcomp.tasks.dynamics import DynamicsTrainConfig

    return {f.name: f.default for f in dataclasses.fields(DynamicsTrainConfig)}


def _names(field: str):
    """``a,b,c`` checked against the field's choices."""
    from jaxcomp.domains import domain_of
    from jaxcomp.tasks.dynamics import DynamicsTrainConfig

    choices = domain_of(DynamicsTrainConfig, field).choices if field == "learn" else ("gamma",)

    def parse(text: str) -> tuple[str, ...]:
        names = tuple(x.strip() for x in text.split(",") if x.strip())
        bad = [n for n in names if n not in choices]
        if bad or not names:
            raise argparse.ArgumentTypeError(
                f"unknown name(s) {', '.join(bad) or repr(text)}; from {','.join(choices)}")
        return names

    parse.__name__ = f"--{field.replace('_', '-')}"
    return parse


def configure(parser: argparse.ArgumentParser) -> None:
    from jaxcomp.cli.options import add_force_new, add_progress, parse_size
    from jaxcomp.domains import arg_type, domain_of
    from jaxcomp.tasks.dynamics import DynamicsTrainConfig

    d = _defaults()
    t = lambda name: arg_type(DynamicsTrainConfig, name)  # noqa: E731
    dom = lambda name: domain_of(DynamicsTrainConfig, name)  # noqa: E731

    parser.add_argument("--config", metavar="FILE.json",
                        help="experiment config (train/configs/*.json); flags override it")
    parser.add_argument("--data", nargs="+", metavar="SEQ",
                        help="sequence directories (or folders of them); required without "
                             "--config")  # fmt: skip
    parser.add_argument("--out", required=True, metavar="WORKDIR",
                        help="training workdir (resumed if it holds a run)")
    add_force_new(parser, "dynamics.json, dynamics.png, depth/")
    parser.add_argument("--learn", type=_names("learn"),
                        help=f"comma-separated, from {','.join(dom('learn').choices)} "
                             "(default mu,eta)")  # fmt: skip
    parser.add_argument("--group-by", dest="group_by", choices=dom("group_by").choices,
                        help="one (mu, eta) per sequence, stage or terrain (sequence.json's "
                             "terrain field; default terrain)")  # fmt: skip
    parser.add_argument("--per-group", dest="per_group", type=_names("per_group"),
                        help="also fit these per group (gamma); otherwise shared")
    parser.add_argument("--delays", nargs="+", type=t("delays"), metavar="K",
                        help="future-frame offsets of the loss, frames >= 1 (default 1 3 5)")
    parser.add_argument("--depth", metavar="sensor|CKPT",
                        help="'sensor' (default) or a depth checkpoint")
    parser.add_argument("--size", type=parse_size, metavar="WxH",
                        help="train at WxH (default: the sequences' size)")
    parser.add_argument("--steps", type=t("steps"), help=f"optimizer steps (default {d['steps']})")
    parser.add_argument("--batch", type=t("batch"),
                        help=f"source frames per step, >= 1 (default {d['batch']})")
    parser.add_argument("--lr", type=t("lr"), help=f"peak learning rate (default {d['lr']:g})")
    parser.add_argument("--optimizer", choices=dom("optimizer").choices,
                        help="adam (default) or lbfgs")
    parser.add_argument("--fit", choices=dom("fit").choices,
                        help="photometric (default) or poses: least squares on the recorded "
                             "odometry alone (the reference)")  # fmt: skip
    parser.add_argument("--pose-weight", dest="pose_weight", type=t("pose_weight"),
                        help="weight of an added pose term (default 0: none)")
    parser.add_argument("--attitude", choices=dom("attitude").choices,
                        metavar="|".join(dom("attitude").choices),
                        help="the rollout's z, roll, pitch during the fit, the runtime's "
                             "attitude models: recorded (default: the recorded target "
                             "frames', an IMU's, no slip in it), hold, rate, damped (see eval "
                             "offline --attitude), or ground (the base placed on the ground "
                             "memory of the frames up to the source frame: no target-frame "
                             "attitude; needs the robot's geometry)")  # fmt: skip
    parser.add_argument("--wheelbase", type=t("wheelbase"), metavar="M",
                        help="the robot's wheelbase [m] for --attitude ground (overrides "
                             "sequence.json's robot block; with --track)")  # fmt: skip
    parser.add_argument("--track", type=t("track"), metavar="M",
                        help="the robot's track [m] for --attitude ground (with "
                             "--wheelbase)")  # fmt: skip
    parser.add_argument("--levels", type=t("levels"),
                        help=f"coarse-to-fine pyramid levels, {dom('levels').describe()} "
                             f"(default {d['levels']})")  # fmt: skip
    parser.add_argument("--mu0", type=t("mu0"), help="starting mu (default 1)")
    parser.add_argument("--eta0", type=t("eta0"), help="starting eta (default 1)")
    parser.add_argument("--gamma0", type=t("gamma0"), help="starting gamma (default 1e-5)")
    parser.add_argument("--stride", type=t("stride"), metavar="S",
                        help="every S-th source frame (default 1)")
    parser.add_argument("--ckpt-every", dest="ckpt_every", type=t("ckpt_every"),
                        help=f"checkpoint period (default {d['ckpt_every']})")
    parser.add_argument("--log-every", dest="log_every", type=t("log_every"),
                        help=f"metrics period (default {d['log_every']})")
    parser.add_argument("--seed", type=t("seed"), metavar="N", help="batch seed (default 0)")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    from jaxcomp.tasks import load_config
    from jaxcomp.tasks.dynamics import DynamicsTrainConfig, fit_summary, train_dynamics

    given = {k: getattr(args, k) for k in _defaults() if getattr(args, k, None) is not None}
    if args.config:
        _, config = load_config(args.config, given, task="dynamics")
    else:
        if "data" not in given:
            raise UsageError("the following arguments are required: --data (or --config "
                             "FILE.json)")  # fmt: skip
        config = DynamicsTrainConfig(**given)
    state, _ = train_dynamics(config, args.out, progress=not args.no_progress,
                              force_new=args.force_new, argv=getattr(args, "_argv", None))
    print(f"{args.out}: at step {int(state.step)}; wrote dynamics.json")
    print(fit_summary(args.out))
    return 0
