"""``jaxcomp train inpaint --data SEQ... --delays 1 3 5 7 --out WORKDIR``.

Trains the learned hole filler (:mod:`jaxcomp.models.inpaint`) on the graph's own renders:
frame t rendered at the recorded pose of t + k with the sensor depth, its holes, and the
recorded frame t + k as the target. The data, losses and loop are :mod:`jaxcomp.tasks.inpaint`;
every option's domain is its :class:`~jaxcomp.tasks.inpaint.InpaintTrainConfig` field's. The
workdir is an inpaint checkpoint (``--inpaint WORKDIR``, ``eval inpaint --ckpt WORKDIR``); a
killed run resumes with the same command.
"""

from __future__ import annotations

import argparse
import dataclasses

from jaxcomp.errors import ConfigError, UsageError


def _defaults() -> dict:
    from jaxcomp.tasks.inpaint import InpaintTrainConfig

    return {f.name: f.default for f in dataclasses.fields(InpaintTrainConfig)}


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``train inpaint`` arguments."""
    from jaxcomp.cli.options import add_force_new, add_progress, parse_size
    from jaxcomp.domains import arg_type, domain_of
    from jaxcomp.tasks.inpaint import InpaintTrainConfig

    d = _defaults()
    t = lambda name: arg_type(InpaintTrainConfig, name)  # noqa: E731
    dom = lambda name: domain_of(InpaintTrainConfig, name)  # noqa: E731

    parser.add_argument("--data", nargs="+", required=True, metavar="SEQ",
                        help="sequence directories (or folders of them), with depth")
    parser.add_argument("--out", required=True, metavar="WORKDIR",
                        help="training workdir (resumed if it holds a run)")
    add_force_new(parser, "curve.png")
    parser.add_argument("--delays", nargs="+", type=t("delays"), metavar="K",
                        help="frame offsets of the training pairs, >= 1 (default 1 3 5 7)")
    parser.add_argument("--config", choices=dom("config").choices, metavar="NAME",
                        help=f"the network, {', '.join(dom('config').choices)} (default small, "
                             "or --init's)")
    parser.add_argument("--depth-input", dest="depth_input", action="store_true",
                        default=None, help="the network also takes the render's depth")
    parser.add_argument("--refine", action="store_true", default=None,
                        help="refine push-pull's fill, blended back by a learned confidence")
    parser.add_argument("--augment", action="store_true", default=None,
                        help="randomise each pair's appearance (colour, blur, sensor noise)")
    parser.add_argument("--loss", choices=dom("loss").choices,
                        help=f"training loss (default {d['loss']})")
    parser.add_argument("--loss-region", dest="loss_region", choices=dom("loss_region").choices,
                        help="whole: the network's output on every pixel (default); holes: "
                             "the composite, on the pixels the network fills")  # fmt: skip
    parser.add_argument("--gamma", type=t("gamma"),
                        help="the renders' blending temperature (default: the graph's, 1e-5)")
    parser.add_argument("--learn-gamma", dest="learn_gamma", action="store_true", default=None,
                        help="train the renderer's gamma with the network (renders made in "
                             "each step)")  # fmt: skip
    parser.add_argument("--gamma-lr", dest="gamma_lr", type=t("gamma_lr"),
                        help=f"learning rate of log gamma (default {d['gamma_lr']:g})")
    parser.add_argument("--init", metavar="shipped|CKPT",
                        help="inpaint checkpoint to start from (jaxcomp convert resnet18), "
                             "or 'shipped': finetune the package's own weights")
    parser.add_argument("--freeze-encoder", dest="freeze_encoder",
                        action=argparse.BooleanOptionalAction,
                        help="no updates to the encoder (needs --init; default: not frozen)")
    parser.add_argument("--refine-band", dest="refine_band", type=t("refine_band"), metavar="PX",
                        help="blend a ring of PX pixels around the holes too (default 0)")
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction,
                        help="bfloat16 compute (parameters stay float32; default: float32)")
    parser.add_argument("--size", type=parse_size, metavar="WxH",
                        help="train at WxH (default: the sequences' size)")
    parser.add_argument("--steps", type=t("steps"), help=f"optimizer steps (default {d['steps']})")
    parser.add_argument("--batch", type=t("batch"),
                        help=f"pairs per step (default {d['batch']})")
    parser.add_argument("--lr", type=t("lr"), help=f"learning rate (default {d['lr']:g})")
    parser.add_argument("--weight-decay", dest="weight_decay", type=t("weight_decay"),
                        help=f"L2 weight decay (default {d['weight_decay']:g})")
    parser.add_argument("--stride", type=t("stride"), metavar="S",
                        help="every S-th source frame (default 1)")
    parser.add_argument("--ckpt-every", dest="ckpt_every", type=t("ckpt_every"),
                        help=f"checkpoint period (default {d['ckpt_every']})")
    parser.add_argument("--log-every", dest="log_every", type=t("log_every"),
                        help=f"metrics period (default {d['log_every']})")
    parser.add_argument("--seed", type=t("seed"), metavar="N",
                        help="batch and initialisation seed (default 0)")
    add_progress(parser)


def run(args: argparse.Namespace) -> int:
    """Trains; prints the workdir's final step and gamma."""
    import json
    from pathlib import Path

    from jaxcomp.checkpoint import CONFIG_NAME
    from jaxcomp.tasks.inpaint import CURVE_NAME, InpaintTrainConfig, train_inpaint

    given = {k: getattr(args, k) for k in _defaults() if getattr(args, k, None) is not None}
    try:
        config = InpaintTrainConfig(**given)
    except ConfigError as e:
        # The domains were checked while parsing: what is left is a combination of flags.
        raise UsageError(str(e).removeprefix("train inpaint: ")) from None
    state, _ = train_inpaint(config, args.out, progress=not args.no_progress,
                             force_new=args.force_new, argv=getattr(args, "_argv", None))
    pipe = json.loads((Path(args.out) / CONFIG_NAME).read_text())["pipeline"]
    w, h = pipe["image_size"]
    learned = " (learned)" if pipe["learn_gamma"] else ""
    print(f"{args.out}: at step {int(state.step)}, {w}x{h}, gamma {pipe['gamma']:.4g}{learned}; "
          f"wrote {CURVE_NAME}")
    return 0
