"""The CLI registry: every listed command exists, configures and shows help."""

from __future__ import annotations

import argparse
import importlib

import pytest

from jaxcomp.cli import COMMANDS, main


def _modules():
    for name, spec in COMMANDS.items():
        if isinstance(spec, dict):
            for sub, (module, _) in spec.items():
                yield f"{name} {sub}", module
        else:
            yield name, spec[0]


@pytest.mark.parametrize("name,module", list(_modules()))
def test_every_command_is_implemented(name, module):
    mod = importlib.import_module(module)
    assert callable(mod.run), name
    parser = argparse.ArgumentParser(prog=f"jaxcomp {name}")
    mod.configure(parser)
    assert parser.format_help()


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_group_without_subcommand_prints_its_help(capsys):
    assert main(["eval"]) == 2
    assert "offline" in capsys.readouterr().out
