"""The CLI: registry, help of every command, exit codes and the one-line error contract."""

from __future__ import annotations

import argparse
import importlib
import importlib.machinery
import sys
import types

import pytest

import jaxcomp
from jaxcomp.cli import COMMANDS, main
from jaxcomp.errors import JaxcompError


def _leaves():
    """(argv words, module, one-line help) of every runnable command."""
    for name, spec in COMMANDS.items():
        if isinstance(spec, dict):
            for sub, (module, help_text) in spec.items():
                yield [name, sub], module, help_text
        else:
            yield [name], spec[0], spec[1]


LEAVES = list(_leaves())
IDS = [" ".join(words) for words, _, _ in LEAVES]


@pytest.fixture(autouse=True)
def _wide_terminal(monkeypatch):
    # argparse wraps help at the terminal width; one help string per line keeps the checks
    # about content, not layout.
    monkeypatch.setenv("COLUMNS", "200")


def _exit(argv, capsys) -> tuple[int, str, str]:
    """Runs main(argv) where argparse exits (help, usage errors): (code, stdout, stderr)."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    out, err = capsys.readouterr()
    return e.value.code, out, err


def _required(module: str) -> tuple[list[str], list[str]]:
    """(required options, positional metavars) that the module's configure() declares."""
    parser = argparse.ArgumentParser()
    importlib.import_module(module).configure(parser)
    options, positionals = [], []
    for action in parser._actions:
        if action.option_strings and action.required:
            options.append(max(action.option_strings, key=len))
        elif not action.option_strings:
            positionals.append(action.metavar or action.dest)
    return options, positionals


@pytest.mark.parametrize("words,module,help_text", LEAVES, ids=IDS)
def test_every_command_resolves_to_configure_and_run(words, module, help_text):
    mod = importlib.import_module(module)
    assert callable(mod.configure) and callable(mod.run), module
    assert help_text and "\n" not in help_text


def test_top_level_help_lists_every_command(capsys):
    code, out, _ = _exit(["--help"], capsys)
    assert code == 0
    for name, spec in COMMANDS.items():
        if isinstance(spec, dict):
            assert f"{name}: {', '.join(spec)}" in out, name
        else:
            assert spec[1] in out, name


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    assert out.startswith("usage: jaxcomp")
    for name in COMMANDS:
        assert f"    {name} " in out, name


@pytest.mark.parametrize("group", [n for n, s in COMMANDS.items() if isinstance(s, dict)])
def test_group_help_lists_each_subcommand(group, capsys):
    code, out, _ = _exit([group, "--help"], capsys)
    assert code == 0
    assert out.startswith(f"usage: jaxcomp {group}")
    for sub, (_, help_text) in COMMANDS[group].items():
        assert f"{sub}" in out and help_text in out, sub
    # Without a subcommand the group prints the same help and exits 2.
    assert main([group]) == 2
    assert capsys.readouterr().out == out


@pytest.mark.parametrize("words,module,help_text", LEAVES, ids=IDS)
def test_subcommand_help_shows_its_required_arguments(words, module, help_text, capsys):
    code, out, _ = _exit([*words, "--help"], capsys)
    assert code == 0
    usage = " ".join(out.split("\n\n")[0].split()) + " "  # argparse wraps long usage lines
    assert usage.startswith(f"usage: jaxcomp {' '.join(words)} ")
    assert help_text in out
    options, positionals = _required(module)
    for opt in options:
        # Required options appear in the usage line without the [ ] of optional ones.
        assert f" {opt} " in usage and f"[{opt}" not in usage, opt
    for metavar in positionals:
        assert metavar in usage, metavar


@pytest.mark.parametrize(
    "words,module",
    [(w, m) for w, m, _ in LEAVES if _required(m)[0]],
    ids=[" ".join(w) for w, m, _ in LEAVES if _required(m)[0]],
)
def test_missing_required_option_is_a_usage_error(words, module, capsys, tmp_path):
    options, positionals = _required(module)
    code, out, err = _exit([*words, *[str(tmp_path)] * bool(positionals)], capsys)
    assert code == 2 and out == ""
    assert "the following arguments are required: " in err
    assert options[0] in err.splitlines()[-1]


def test_unknown_command_exits_2_with_one_line(capsys):
    code, out, err = _exit(["no-such-command"], capsys)
    assert code == 2 and out == ""
    assert err.count("\n") == 1  # one line, no usage block
    assert err.startswith("jaxcomp: error: argument COMMAND: invalid choice: 'no-such-command'")
    assert err.rstrip().endswith("(see 'jaxcomp --help')")


def test_version(capsys):
    code, out, _ = _exit(["--version"], capsys)
    assert code == 0 and out == f"jaxcomp {jaxcomp.__version__}\n"


# ------------------------------------------------------------------ run() and its exit status
FAKE = "jaxcomp_test_fake_command"


@pytest.fixture
def fake_command(monkeypatch):
    """Registers ``jaxcomp fake --do X`` whose run() does what ``X`` names."""
    mod = types.ModuleType(FAKE)
    mod.__spec__ = importlib.machinery.ModuleSpec(FAKE, None)

    def configure(parser):
        parser.add_argument("--do", required=True)

    def run(args):
        if args.do == "fail":
            raise JaxcompError("cannot read /some/file: it is broken")
        if args.do == "bug":
            raise ValueError("a bug")
        if args.do == "interrupt":
            raise KeyboardInterrupt
        print("ran")
        return None if args.do == "none" else int(args.do)

    mod.configure, mod.run = configure, run
    monkeypatch.setitem(sys.modules, FAKE, mod)
    monkeypatch.setitem(COMMANDS, "fake", (FAKE, "a command for the tests"))


def test_jaxcomp_error_is_one_line_and_exit_1(fake_command, capsys):
    assert main(["fake", "--do", "fail"]) == 1
    out, err = capsys.readouterr()
    assert out == ""
    assert err == "jaxcomp: error: cannot read /some/file: it is broken\n"


def test_other_exceptions_are_not_swallowed(fake_command):
    with pytest.raises(ValueError, match="a bug"):
        main(["fake", "--do", "bug"])


def test_interrupt_exits_130(fake_command, capsys):
    assert main(["fake", "--do", "interrupt"]) == 130
    assert capsys.readouterr().err == "jaxcomp: interrupted\n"


@pytest.mark.parametrize("do,status", [("none", 0), ("0", 0), ("3", 3)])
def test_run_return_value_is_the_exit_status(fake_command, capsys, do, status):
    assert main(["fake", "--do", do]) == status
    assert capsys.readouterr().out == "ran\n"


def test_command_whose_module_is_missing_is_hidden(monkeypatch, capsys):
    monkeypatch.setitem(COMMANDS, "ghost", ("jaxcomp.cli.no_such_module", "not installed"))
    monkeypatch.setitem(COMMANDS, "ghosts", {"one": ("jaxcomp.cli.no_such_module", "nor this")})
    code, out, _ = _exit(["--help"], capsys)
    assert code == 0 and "ghost" not in out
    code, _, err = _exit(["ghost"], capsys)
    assert code == 2 and "invalid choice: 'ghost'" in err


def test_real_command_error_names_the_missing_path(tmp_path, capsys):
    missing = tmp_path / "missing"
    out_bag = tmp_path / "out.bag"
    assert main(["bag", str(missing), "--out", str(out_bag)]) == 1
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1 and err.startswith("jaxcomp: error: ")
    assert str(missing) in err
    assert not out_bag.exists()
    # A contradictory flag combination is a usage error (exit 2), before anything is read.
    assert main(["bag", str(missing), "--out", str(out_bag), "--storage", "mcap"]) == 2
    assert capsys.readouterr().err == (
        "jaxcomp bag: error: --storage applies to ROS 2 bags only (add --ros2) "
        "(see 'jaxcomp bag --help')\n"
    )
