"""One option vocabulary for every command: a test that walks every parser.

Each command and sub-command of :data:`jaxcomp.cli.COMMANDS` is configured through
:func:`jaxcomp.cli.build_parser` (parsing only: nothing is loaded or compiled), and its options
are checked against each other and against :data:`jaxcomp.cli.options.VOCABULARY`:

* every option has help text (hidden only where it is an old spelling of a shown option);
* an option of the same name shows the same metavar in every command that has it (``--size
  WxH``, ``--dynamics FILE``, ``--seed N``, ...), except the few in :data:`VARIES`, which are
  checked against the metavars their meanings allow;
* the usage and the help agree on how many values an option takes;
* ``--no-progress`` is the same flag, with the same help, wherever it is;
* docs/cli.md's "One vocabulary for options" table spells each option as the parsers do.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from jaxcomp.cli import COMMANDS, build_parser
from jaxcomp.cli.options import PATH_METAVARS, PROGRESS_HELP, VOCABULARY

ROOT = Path(__file__).resolve().parents[2]

# Options whose metavar may differ between commands, with the metavars their meanings allow.
VARIES = {
    # a file in some commands, a folder in others: the metavar names the kind of path
    "--out": set(PATH_METAVARS),
    # an experiment file (train depth, train dynamics) or a network's name (train inpaint,
    # convert resnet18)
    "--config": {"FILE.json", "NAME"},
    # net (random weights, for timing) only where the command can run the network
    "--depth": {"sensor|CKPT", "sensor|net|CKPT"},
    # the recorded oracle only offline (eval offline, train dynamics): a live feed has none
    "--attitude": {"hold|rate|damped|ground", "hold|rate|damped|recorded|ground"},
    # shipped only where the command can finetune the package's own inpainter
    "--init": {"CKPT", "shipped|CKPT"},
}

# (command, option): hidden on purpose, an old spelling of a shown option with the same dest.
HIDDEN = {("eval depth", "--delay")}

# Words of a help text that says its option takes one value, and of one that says several.
ONE = re.compile(r"\b(one|a single) (integer|number|value|delay|path)\b")


def _commands():
    for name, spec in COMMANDS.items():
        if isinstance(spec, dict):
            for sub in spec:
                yield [name, sub]
        else:
            yield [name]


def _subparser(argv: list[str]) -> argparse.ArgumentParser:
    parser = build_parser(argv)
    for word in argv:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[word]
    return parser


def _parsers() -> dict[str, argparse.ArgumentParser]:
    out = {}
    for argv in _commands():
        try:
            out[" ".join(argv)] = _subparser(argv)
        except (KeyError, StopIteration):  # an optional command whose module is not installed
            continue
    return out


PARSERS = _parsers()


def _options(parser):
    """(name, action) of each argument but --help; positionals by their dest in <>."""
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction | argparse._VersionAction):
            continue
        yield (action.option_strings[0] if action.option_strings else f"<{action.dest}>",
               action)


def _shown(parser, action) -> tuple[str, str]:
    """(metavar, args) as ``--help`` shows them: ``("K", "K [K ...]")``."""
    fmt = parser._get_formatter()
    default = action.dest.upper() if action.option_strings else action.dest
    return fmt._metavar_formatter(action, default)(1)[0], fmt._format_args(action, default)


def _by_option():
    """{option: [(command, metavar), ...]} of the shown options that take a value."""
    by = {}
    for cmd, parser in PARSERS.items():
        for name, action in _options(parser):
            if not action.option_strings or action.help == argparse.SUPPRESS or action.nargs == 0:
                continue
            by.setdefault(name, []).append((cmd, _shown(parser, action)[0]))
    return by


def test_the_walk_covers_every_command():
    assert {"demo", "replay", "bench", "eval offline", "eval depth", "train dynamics",
            "train inpaint", "synth", "extract"} <= set(PARSERS)


@pytest.mark.parametrize("cmd", sorted(PARSERS))
def test_every_option_has_help(cmd):
    parser = PARSERS[cmd]
    missing = [name for name, action in _options(parser)
               if action.help is None or not str(action.help).strip()
               or (action.help == argparse.SUPPRESS and (cmd, name) not in HIDDEN)]
    assert not missing, f"jaxcomp {cmd}: options without help text: {', '.join(missing)}"
    for c, name in HIDDEN:  # a hidden alias has a shown option of the same dest beside it
        if c == cmd:
            hidden = next(a for n, a in _options(parser) if n == name)
            assert any(a.dest == hidden.dest and a.help != argparse.SUPPRESS
                       for _, a in _options(parser)), (cmd, name)


def test_the_same_option_shows_the_same_metavar_everywhere():
    problems = []
    for name, rows in sorted(_by_option().items()):
        shown = {metavar for _, metavar in rows}
        if name in VARIES:
            bad = shown - VARIES[name]
            if bad:
                problems.append(f"{name}: {sorted(bad)} not among {sorted(VARIES[name])}")
        elif len(shown) > 1:
            problems.append(f"{name}: " + ", ".join(f"{cmd} {m}" for cmd, m in rows))
    assert not problems, "metavars that differ between commands:\n" + "\n".join(problems)


def test_the_same_flag_is_spelled_alike_everywhere():
    """A flag two commands share takes the same forms in both (``--bf16`` and ``--no-bf16`` in
    both train commands, not one of them alone)."""
    forms = {}
    for cmd, parser in PARSERS.items():
        for name, action in _options(parser):
            if action.option_strings and action.nargs == 0 and action.help != argparse.SUPPRESS:
                forms.setdefault(name, {})[cmd] = tuple(action.option_strings)
    problems = [f"{name}: {by}" for name, by in sorted(forms.items())
                if len(set(by.values())) > 1]
    assert not problems, "flags spelled differently between commands:\n" + "\n".join(problems)


def test_the_vocabulary_is_the_one_every_command_uses():
    by = _by_option()
    problems = [f"{name}: {cmd} shows {metavar}, the vocabulary says {VOCABULARY[name]}"
                for name in VOCABULARY for cmd, metavar in by.get(name, ())
                if metavar != VOCABULARY[name]]
    assert not problems, "\n".join(problems)
    # every entry is an option of at least one command (none goes stale)
    assert not [name for name in VOCABULARY if name not in by]


@pytest.mark.parametrize("cmd", sorted(PARSERS))
def test_every_option_with_a_default_names_it(cmd):
    """The same kind of help everywhere: an option that has a default says what it is."""
    silent = [name for name, action in _options(PARSERS[cmd])
              if action.option_strings and action.nargs != 0 and not action.required
              and action.default not in (None, False, argparse.SUPPRESS)
              and action.help not in (None, argparse.SUPPRESS) and "default" not in action.help]
    assert not silent, f"jaxcomp {cmd}: help without the default: {', '.join(silent)}"


@pytest.mark.parametrize("cmd", sorted(PARSERS))
def test_usage_and_help_agree_on_how_many_values(cmd):
    parser = PARSERS[cmd]
    for name, action in _options(parser):
        if action.help in (None, argparse.SUPPRESS) or action.nargs == 0:
            continue
        args = _shown(parser, action)[1]
        if "..." in args:
            assert not ONE.search(action.help), (
                f"jaxcomp {cmd} {name} shows {args} but its help says it takes one value: "
                f"{action.help!r}")


def test_no_progress_is_the_same_flag_everywhere():
    have = {cmd: next((a for n, a in _options(p) if n == "--no-progress"), None)
            for cmd, p in PARSERS.items()}
    with_bars = {cmd for cmd, a in have.items() if a is not None}
    # every long-running command has it
    assert {"demo", "replay", "bench", "synth", "extract", "depth", "eval offline",
            "eval depth", "eval inpaint", "train dynamics", "train inpaint"} <= with_bars
    for cmd in with_bars:
        a = have[cmd]
        assert (a.option_strings, a.dest, a.nargs, a.default, a.help) == (
            ["--no-progress"], "no_progress", 0, False, PROGRESS_HELP), cmd


def test_the_documented_vocabulary_is_the_parsers():
    """docs/cli.md's table spells each option as ``--help`` shows it."""
    text = (ROOT / "docs" / "cli.md").read_text()
    section = text.split("## One vocabulary for options", 1)[1]
    documented = {}
    for span in re.findall(r"`([^`]+)`", section):  # `--wheelbase M --track M`: two options
        for name, metavar in re.findall(r"(--[a-z][a-z0-9-]*) ([^- ][^ ]*)", span):
            documented[name] = metavar.replace("\\|", "|").removesuffix("...")
    assert documented, "the vocabulary table lists no option with a value"
    by = _by_option()
    for name, metavar in documented.items():
        shown = {m for _, m in by.get(name, ())}
        assert shown, f"docs/cli.md documents {name}, which no command has"
        if name in VARIES:
            assert metavar in VARIES[name] | {"PATH"}, (name, metavar)
        else:
            assert shown == {metavar}, f"docs/cli.md: {name} {metavar}; the parsers: {shown}"
    for name in VOCABULARY:
        if name in documented:
            assert documented[name] == VOCABULARY[name], name
