"""The options of the commands that run the runtime: ``jaxcomp replay``, ``jaxcomp ros`` and
``jaxcomp demo``, defined once.

Three groups, each added by one function, with types and ranges from the command's config
dataclass ``cls`` (:func:`jaxcomp.domains.arg_type`, so a bad value is refused in the words of
that config):

* :func:`add_topic_options`: ``--preset``, ``--topics``, ``--stage``, ``--terrain``;
* :func:`add_link_options`: ``--fps``, ``--delay-ms``, ``--skip``, ``--odom-delay-ms``;
* :func:`add_graph_options`: ``--depth``, ``--depth-short-side``, ``--inpaint``, ``--gamma``,
  ``--mu``, ``--eta``, ``--dynamics``, ``--adapt``, and the rollout's attitude model:
  ``--attitude`` (hold, rate, damped or ground; the offline oracle ``recorded`` is refused:
  a live feed has no recorded future), ``--attitude-tau``, ``--wheelbase`` and ``--track``
  (the robot's wheel geometry, over the stream's sequence.json ``robot`` block) and the
  ground memory's ``--ground-fallback``, ``--ground-extent``, ``--ground-cell`` and
  ``--ground-tau``;

and :func:`runtime_kwargs`, which turns the parsed namespace into the keyword arguments of the
config (:class:`~jaxcomp.apps.replay.ReplayConfig`, :class:`~jaxcomp.apps.ros.NodeConfig`,
:class:`~jaxcomp.apps.demo.DemoConfig`) that those options give: the topic and link fields, and
``graph``, the :class:`jaxcomp.graph.GraphSpec` of the graph options (:func:`graph_spec`),
which every such config embeds. A command adds its own options around them with
``parser.add_argument``.

Example::

    def configure(parser):
        add_topic_options(parser, ReplayConfig)
        add_link_options(parser, ReplayConfig)
        add_graph_options(parser, ReplayConfig)

    def run(args):
        config = ReplayConfig(**runtime_kwargs(args), realtime=args.realtime)

This is not a command (it is not in :data:`jaxcomp.cli.COMMANDS`).
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Iterable, Mapping
from typing import Any

# The dests (config field names) of each group, in the order the options are added.
TOPIC_OPTIONS = ("preset", "topics", "stage", "terrain")
LINK_OPTIONS = ("fps", "delay_ms", "skip", "odom_delay_ms")
GRAPH_OPTIONS = ("depth", "depth_short_side", "inpaint", "gamma", "mu", "eta", "dynamics",
                 "adapt", "attitude", "attitude_tau", "wheelbase", "track", "ground_fallback",
                 "ground_extent", "ground_cell", "ground_tau")
# The attitude models a live feed can run (jaxcomp.graph.ATTITUDES less the offline oracle).
LIVE_ATTITUDES = ("hold", "rate", "damped", "ground")
# The options of attitude=ground alone, by GraphSpec field.
_GROUND_OPTIONS = {"wheelbase": "--wheelbase", "track": "--track",
                   "ground_fallback": "--ground-fallback", "ground_extent": "--ground-extent",
                   "ground_cell": "--ground-cell", "ground_tau": "--ground-tau"}
# GroundConfig's field names in its domain errors, as the options that set them.
_GROUND_FIELDS = {"extent_m": "--ground-extent", "cell_m": "--ground-cell",
                  "tau_s": "--ground-tau"}

# A hidden namespace entry (like the CLI's own ``_module``): the dests the helpers added to
# this parser, so that runtime_kwargs takes exactly those and not a command's own options.
_ADDED = "_runtime_options"


def add_topic_options(parser: argparse.ArgumentParser, cls, *, live: bool = False) -> None:
    """Adds ``--preset``, ``--topics``, ``--stage`` and ``--terrain`` (all default None).

    Args:
      parser: the command's parser.
      cls: the config dataclass whose ``preset``, ``stage`` and ``terrain`` fields give the
        types and ranges (:class:`~jaxcomp.apps.replay.ReplayConfig`).
      live: the topics of a live drive (``jaxcomp ros``) rather than of a bag: the help speaks
        of "topics" and "the drive's" instead of "bag topics" and "a bag's".
    """
    from jaxcomp.cli.extract import _ROLES, _Checked, parse_topics
    from jaxcomp.domains import arg_type, domain_of

    bag, source = ("", "the drive's") if live else ("bag ", "a bag's")
    parser.add_argument("--preset", type=arg_type(cls, "preset"), default=None, metavar="NAME",
                        help=f"{bag}topics and camera mount of a robot "
                        f"({', '.join(domain_of(cls, 'preset').choices)})")
    parser.add_argument("--topics", nargs="+", default=None, metavar="ROLE=TOPIC",
                        action=_Checked, parse=parse_topics,
                        help=f"{bag}topics overriding the preset's; roles: {', '.join(_ROLES)}")
    parser.add_argument("--stage", type=arg_type(cls, "stage"), default=None, metavar="STAGE",
                        help=f"{source} crop stage, "
                        f"{', '.join(domain_of(cls, 'stage').choices)} (its --dynamics group; "
                        f"default unknown)")
    parser.add_argument("--terrain", type=arg_type(cls, "terrain"), default=None,
                        metavar="NAME", help=f"{source} terrain name (its --dynamics group)")
    _record(parser, TOPIC_OPTIONS)


def add_link_options(parser: argparse.ArgumentParser, cls, *, fps: float | None = 30.0,
                     delay_ms: float = 250.0, skip: int = 5,
                     help_texts: Mapping[str, str] | None = None) -> None:
    """Adds ``--fps``, ``--delay-ms``, ``--skip`` and ``--odom-delay-ms`` (default None: the
    video's delay), the display rate and the emulated link.

    Args:
      parser: the command's parser.
      cls: the config dataclass whose fields of those names give the types and ranges.
      fps: the default display rate [Hz]; None: no ``--fps`` (the command's rate is fixed).
      delay_ms: the default one-way delay of the video [ms].
      skip: the default number of frames skipped between sent frames.
      help_texts: help texts replacing the default ones, by dest (``"delay_ms"``, ...); a
        text that names a default should name the one given here.

    Raises:
      ValueError: ``help_texts`` names a dest that is not one of the group's (a typo).
    """
    from jaxcomp.domains import arg_type

    text = _help_texts(help_texts, LINK_OPTIONS)
    if fps is not None:
        parser.add_argument("--fps", type=arg_type(cls, "fps"), default=fps,
                            help=text("fps", f"display rate in Hz (default {fps:g})"))
    parser.add_argument("--delay-ms", type=arg_type(cls, "delay_ms"), default=delay_ms,
                        metavar="MS", help=text("delay_ms",
                                  f"one-way delay of the video in ms (default {delay_ms:g})"))
    parser.add_argument("--skip", type=arg_type(cls, "skip"), default=skip, metavar="N",
                        help=text("skip", f"frames skipped between sent frames (default {skip})"))
    parser.add_argument("--odom-delay-ms", type=arg_type(cls, "odom_delay_ms"), default=None,
                        metavar="MS",
                        help=text("odom_delay_ms", "delay of the odometry channel in ms "
                                  "(default: --delay-ms; odometry is never skipped or lost: the "
                                  "rollout starts from the newest message that arrived)"))
    _record(parser, LINK_OPTIONS if fps is not None else LINK_OPTIONS[1:])


def add_graph_options(parser: argparse.ArgumentParser, cls, *, depth_net: bool = True,
                      help_texts: Mapping[str, str] | None = None) -> None:
    """Adds the options of the compensation graph: ``--depth``, ``--depth-short-side``,
    ``--inpaint``, ``--gamma``, ``--mu``, ``--eta``, ``--dynamics``, ``--adapt``,
    ``--attitude``, ``--attitude-tau``, ``--wheelbase``, ``--track``, ``--ground-fallback``,
    ``--ground-extent``, ``--ground-cell`` and ``--ground-tau`` (types and ranges from
    :class:`jaxcomp.graph.GraphSpec`).

    ``--mu`` and ``--eta`` default to None, so that :func:`runtime_kwargs` can tell them from
    their default 1 next to ``--dynamics``.

    Args:
      parser: the command's parser.
      cls: the command's config dataclass (it embeds a GraphSpec as ``graph``).
      depth_net: the command runs the depth network with random weights (``--depth net``, for
        timing) and takes ``--depth-short-side``; False: ``--depth`` is sensor or a checkpoint
        only, and there is no ``--depth-short-side``.
      help_texts: help texts replacing the default ones, by dest (``"adapt"``, ...).

    Raises:
      ValueError: ``help_texts`` names a dest that is not one of the group's (a typo).
    """
    from jaxcomp.domains import arg_type
    from jaxcomp.graph import DEFAULT_GAMMA, DEPTH_NET_SHORT_SIDE, GraphSpec

    del cls  # the graph's options are GraphSpec's, whichever command embeds it
    cls = GraphSpec
    text = _help_texts(help_texts, GRAPH_OPTIONS)
    net = ", net (Depth Anything V2 Small with random weights, for timing)" if depth_net else ""
    parser.add_argument("--depth", default="sensor",
                        metavar="sensor|net|CKPT" if depth_net else "sensor|CKPT",
                        help=text("depth", f"depth of the received frames: the source's sensor "
                                  f"depth (default){net} or a depth checkpoint (jaxcomp train "
                                  f"depth)"))
    if depth_net:
        parser.add_argument("--depth-short-side", type=arg_type(cls, "depth_short_side"),
                            default=None, metavar="PX",
                            help=text("depth_short_side", f"the depth network's input short "
                                      f"side, a multiple of 14 (default {DEPTH_NET_SHORT_SIDE} "
                                      f"for net, the checkpoint's own)"))
    parser.add_argument("--inpaint", metavar="none|shipped|CKPT", default=None,
                        help=text("inpaint", "hole filler: none for push-pull (the default), "
                                  "shipped for the package's network, or an inpaint "
                                  "checkpoint (jaxcomp train inpaint)"))
    parser.add_argument("--gamma", type=arg_type(cls, "gamma"), default=None,
                        help=text("gamma", f"renderer blending temperature (default: the "
                                  f"inpainter's, else the --dynamics file's, else "
                                  f"{DEFAULT_GAMMA:g})"))
    for gain in ("mu", "eta"):
        parser.add_argument(f"--{gain}", type=arg_type(cls, gain), default=None,
                            help=text(gain, f"slip gain {gain} of the rollout's kinematic model "
                                      f"(default 1)"))
    parser.add_argument("--dynamics", metavar="FILE", default=None,
                        help=text("dynamics", "dynamics.json (or a `jaxcomp train dynamics` "
                                  "workdir): mu, eta (and gamma) of the source's group, else "
                                  "of the file's default group; excludes --mu/--eta"))
    parser.add_argument("--adapt", action="store_true",
                        help=text("adapt", "adapt mu and eta online from the arriving frames "
                                  "(jaxcomp.adapt)"))
    parser.add_argument("--attitude", type=_live_attitude, default="hold",
                        metavar="|".join(LIVE_ATTITUDES),
                        help=text("attitude", "how the rollout predicts z, roll and pitch: "
                                  "hold the newest odometry's (default), extrapolate their "
                                  "rates, a damped rate, or place the robot on a ground memory "
                                  "of the received frames (ground: needs the robot's wheelbase "
                                  "and track)"))
    parser.add_argument("--attitude-tau", type=arg_type(cls, "attitude_tau"), default=None,
                        metavar="S", help=text("attitude_tau", "time constant [s] of "
                                               "--attitude damped (or --ground-fallback "
                                               "damped), > 0 (default: the pipeline's)"))
    parser.add_argument("--wheelbase", type=arg_type(cls, "wheelbase"), default=None,
                        metavar="M", help=text("wheelbase", "--attitude ground: the robot's "
                                               "wheelbase [m] (default: the sequence.json "
                                               "robot block); with --track"))
    parser.add_argument("--track", type=arg_type(cls, "track"), default=None, metavar="M",
                        help=text("track", "--attitude ground: the robot's track [m]; with "
                                  "--wheelbase"))
    parser.add_argument("--ground-fallback", type=arg_type(cls, "ground_fallback"),
                        default="hold", metavar="hold|damped",
                        help=text("ground_fallback", "--attitude ground: what it blends "
                                  "towards where the memory has not seen the ground under the "
                                  "wheels (default hold)"))
    parser.add_argument("--ground-extent", type=arg_type(cls, "ground_extent"), default=None,
                        metavar="M", help=text("ground_extent", "--attitude ground: the ground "
                                               "memory's side [m] (default 4)"))
    parser.add_argument("--ground-cell", type=arg_type(cls, "ground_cell"), default=None,
                        metavar="M", help=text("ground_cell", "--attitude ground: the ground "
                                               "memory's cell [m] (default 0.04; the extent "
                                               "must be a whole number of cells)"))
    parser.add_argument("--ground-tau", type=arg_type(cls, "ground_tau"), default=None,
                        metavar="S", help=text("ground_tau", "--attitude ground: the time "
                                               "constant [s] of the memory's evidence decay "
                                               "(default 10)"))
    _record(parser, GRAPH_OPTIONS if depth_net
            else tuple(d for d in GRAPH_OPTIONS if d != "depth_short_side"))


def runtime_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The config keyword arguments of the options the ``add_*_options`` helpers added.

    One entry per topic or link option the helpers added to the parser that parsed ``args``
    (by dest, which is the config field's name), as parsed, and ``graph``: the
    :class:`~jaxcomp.graph.GraphSpec` of the graph options (:func:`graph_spec`) when they were
    added. A namespace that did not come from such a parser gives ``{}``.

    Args:
      args: the parsed command line.

    Returns:
      ``{field: value}``, e.g. ``{"preset": None, ..., "graph": GraphSpec(...)}``.

    Raises:
      UsageError: ``--dynamics`` with ``--mu`` or ``--eta`` (the file gives them).
    """
    added = getattr(args, _ADDED, ())
    kwargs = {dest: getattr(args, dest) for dest in added if dest not in GRAPH_OPTIONS}
    if any(dest in GRAPH_OPTIONS for dest in added):
        kwargs["graph"] = graph_spec(args)
    return kwargs


def graph_spec(args: argparse.Namespace, **extra) -> Any:
    """The :class:`~jaxcomp.graph.GraphSpec` of the graph options in ``args`` (those that
    :func:`add_graph_options` added), with ``extra`` fields (a command's own graph options,
    e.g. ``attitude``) over them; ``mu`` and ``eta`` not given are 1.

    Raises:
      UsageError: ``--dynamics`` with ``--mu`` or ``--eta`` (the file gives them), or options
        that do not fit together (e.g. ``--depth-short-side`` with sensor depth).
    """
    from jaxcomp.errors import ConfigError, UsageError
    from jaxcomp.graph import GraphSpec

    added = getattr(args, _ADDED, ())
    kwargs = {dest: getattr(args, dest) for dest in added if dest in GRAPH_OPTIONS}
    if kwargs.get("dynamics") is not None and (kwargs.get("mu") is not None
                                               or kwargs.get("eta") is not None):
        raise UsageError("--dynamics excludes --mu and --eta (the file gives them)")
    for gain in ("mu", "eta"):
        if gain in kwargs and kwargs[gain] is None:
            kwargs[gain] = 1.0
    _check_attitude_options({**kwargs, **extra})
    _check_depth_options({**kwargs, **extra})
    try:
        return GraphSpec(**kwargs, **extra)
    except ConfigError as e:  # options that do not fit together: a usage error (exit 2)
        raise UsageError(_option_words(str(e).removeprefix("graph: "))) from None


def _live_attitude(text: str) -> str:
    """``--attitude``: one of :data:`LIVE_ATTITUDES`; ``recorded`` is refused in words."""
    if text == "recorded":
        raise argparse.ArgumentTypeError(
            "recorded is the offline evaluation's oracle (jaxcomp eval offline): a live feed "
            f"has no recorded future; choose from {', '.join(LIVE_ATTITUDES)}")
    if text not in LIVE_ATTITUDES:
        raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from "
                                         f"{', '.join(LIVE_ATTITUDES)})")
    return text


def _check_attitude_options(kwargs: Mapping[str, Any]) -> None:
    """The attitude options that do not fit together, refused in the options' words (GraphSpec
    would name its fields)."""
    from jaxcomp.errors import UsageError

    attitude = kwargs.get("attitude", "hold")
    fallback = kwargs.get("ground_fallback", "hold")
    if kwargs.get("attitude_tau") is not None and attitude != "damped" and not (
            attitude == "ground" and fallback == "damped"):
        raise UsageError("--attitude-tau is the time constant of --attitude damped (or of "
                         "--ground-fallback damped)")
    given = [opt for key, opt in _GROUND_OPTIONS.items()
             if kwargs.get(key) is not None and (key != "ground_fallback" or fallback != "hold")]
    if given and attitude != "ground":
        raise UsageError(f"{', '.join(given)}: the robot's placement on the ground, for "
                         "--attitude ground")
    if (kwargs.get("wheelbase") is None) != (kwargs.get("track") is None):
        raise UsageError("give --wheelbase and --track together")


def _check_depth_options(kwargs: Mapping[str, Any]) -> None:
    """``--depth-short-side`` with what it does not fit, refused in the options' words."""
    from jaxcomp.errors import UsageError

    side = kwargs.get("depth_short_side")
    if side is None:
        return
    if kwargs.get("depth", "sensor") == "sensor":
        raise UsageError("--depth-short-side is the depth network's input size (give --depth "
                         "net or a depth checkpoint)")
    if side % 14:
        raise UsageError(f"--depth-short-side must be a multiple of 14 (the patch size), got "
                         f"{side}")


def _option_words(message: str) -> str:
    """A GroundConfig domain error in the words of the options that set its fields."""
    if not message.startswith("ground: "):
        return message
    for field, opt in _GROUND_FIELDS.items():
        message = re.sub(rf"\b{field}\b", opt, message)
    return message


def _record(parser: argparse.ArgumentParser, dests: Iterable[str]) -> None:
    """Adds ``dests`` to the parser's list of options the helpers added (see _ADDED)."""
    parser.set_defaults(**{_ADDED: (*(parser.get_default(_ADDED) or ()), *dests)})


def _help_texts(overrides: Mapping[str, str] | None, group: tuple[str, ...]):
    """``text(dest, default_text)``: the override of ``dest``'s help, else its default text."""
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(group))
    if unknown:
        raise ValueError(f"help for options not in the group {group}: {', '.join(unknown)}")
    return lambda dest, default: overrides.get(dest, default)
