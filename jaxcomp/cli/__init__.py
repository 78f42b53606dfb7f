"""The ``jaxcomp`` command line.

Each subcommand lives in its own module under ``jaxcomp.cli`` and exposes two functions:

* ``configure(parser: argparse.ArgumentParser) -> None`` adds its arguments;
* ``run(args: argparse.Namespace) -> int`` does the work and returns the exit status.

Modules are imported lazily, only for the command that runs, so ``jaxcomp --help`` stays fast
and a command never pays for another's heavy imports (torch, rosbags, ...). For the same
reason (start-up time: ``jaxcomp --help`` and an argument error must not import jax or flax)
the modules of this package import the library inside their functions, without the
``# local:`` comment that such an import carries elsewhere in jaxcomp (tests/test_imports.py).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys

# name -> (module, one-line help). Groups map to a dict of sub-commands.
COMMANDS: dict[str, tuple[str, str] | dict[str, tuple[str, str]]] = {
    "demo": ("jaxcomp.cli.demo", "render a delay-compensated clip of the built-in synthetic world"),
    "replay": ("jaxcomp.cli.replay",
               "replay a bag or sequence through the delayed link and the live runtime"),
    "bench": ("jaxcomp.cli.bench", "time the whole compensation graph and its stages"),
    "ros": ("jaxcomp.cli.ros", "the live ROS 1 node: compensated feed at a steady rate"),
    "check": ("jaxcomp.cli.check", "validate a jaxcomp-sequence/1 directory"),
    "extract": ("jaxcomp.cli.extract",
                "extract ROS 1/2 bags (or TUM RGB-D directories) into jaxcomp-sequence/1 "
                "directories"),
    "bag": ("jaxcomp.cli.bag", "write a sequence back out as a ROS 1 or ROS 2 bag"),
    "synth": ("jaxcomp.cli.synth", "generate synthetic crop-row sequences"),
    "depth": ("jaxcomp.cli.depth", "predict metric depth for images or sequences"),
    "convert": {
        "depth": ("jaxcomp.cli.convert_depth", "convert Depth Anything V2 weights to a checkpoint"),
        "lpips": ("jaxcomp.cli.convert_lpips", "convert LPIPS AlexNet weights (torch-free file)"),
        "resnet18": ("jaxcomp.cli.convert_resnet18", "torchvision ResNet-18 -> inpainter init"),
    },
    "eval": {
        "offline": ("jaxcomp.cli.eval_offline", "paper-style offline evaluation of methods"),
        "depth": ("jaxcomp.cli.eval_depth", "Table I depth evaluation (AbsRel, delta1, PSNR t+5)"),
        "inpaint": ("jaxcomp.cli.eval_inpaint", "Table II hole fillers (Telea, push-pull, nets)"),
    },
    "train": {
        "depth": ("jaxcomp.cli.train_depth", "finetune the metric depth network"),
        "dynamics": ("jaxcomp.cli.train_dynamics",
                     "learn the slip gains mu, eta (and gamma) per terrain from future frames"),
        "inpaint": ("jaxcomp.cli.train_inpaint", "train the learned hole filler on the renders"),
    },
}


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line usage error: ``PROG: error: MESSAGE (see PROG --help)``, exit 2.

    argparse's own error prints the whole usage block first; a usage error here is one line,
    like every other error of the command line. Sub-parsers inherit the class.
    """

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _available(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def _add(subparsers, name: str, spec: tuple[str, str]) -> None:
    module, help_text = spec
    p = subparsers.add_parser(name, help=help_text, description=help_text)
    p.set_defaults(_module=module)
    # Arguments are configured on demand (see main) so that --help for one command imports
    # only that command's module.
    p.set_defaults(_configured=False)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """Builds the parser; configures only the subcommand named in ``argv``."""

    parser = _Parser(
        prog="jaxcomp",
        description="Delay-compensated video feeds for field-robot teleoperation.",
    )
    from jaxcomp import __version__

    parser.add_argument("--version", action="version", version=f"jaxcomp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    argv = list(sys.argv[1:] if argv is None else argv)
    words = [a for a in argv if not a.startswith("-")]
    for name, spec in COMMANDS.items():
        if isinstance(spec, dict):
            present = {k: v for k, v in spec.items() if _available(v[0])}
            if not present:
                continue
            gp = sub.add_parser(name, help=f"{name}: " + ", ".join(present))
            gsub = gp.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
            gp.set_defaults(_group_parser=gp)
            for sname, sspec in present.items():
                _add(gsub, sname, sspec)
                if words[:2] == [name, sname]:
                    _configure(gsub.choices[sname], sspec[0])
        elif _available(spec[0]):
            _add(sub, name, spec)
            if words[:1] == [name]:
                _configure(sub.choices[name], spec[0])
    return parser


def _configure(p: argparse.ArgumentParser, module: str) -> None:
    importlib.import_module(module).configure(p)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jaxcomp`` console script.

    It owns its process, so it tunes the host allocator first (:func:`jaxcomp._malloc.tune`,
    before any command imports jax and XLA starts its threads; ``JAXCOMP_MALLOC=system`` opts
    out).
    """
    from jaxcomp import _malloc

    _malloc.tune()
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    args._argv = ["jaxcomp", *(sys.argv[1:] if argv is None else argv)]  # for provenance
    module = getattr(args, "_module", None)
    if module is None:
        group = getattr(args, "_group_parser", None)
        (group or parser).print_help()
        return 2
    prog = " ".join(["jaxcomp", *[w for w in (getattr(args, "command", None),
                                              getattr(args, "subcommand", None)) if w]])
    return run_command(prog, lambda: importlib.import_module(module).run(args))


def run_command(prog: str, fn, interrupted: str = "interrupted", name: str = "jaxcomp") -> int:
    """Runs ``fn()`` and turns the outcome into the documented exit status and one line.

    0 (or ``fn``'s own status) when it returns; 2 and ``PROG: error: ... (see 'PROG --help')``
    for a :class:`~jaxcomp.errors.UsageError`; 1 and ``NAME: error: ...`` for any other
    :class:`~jaxcomp.errors.JaxcompError`; 130 (143 for SIGTERM) and ``NAME: <interrupted>``
    on an interrupt; 1 and ``NAME: error: PATH: REASON`` for an ``OSError`` (an output that
    cannot be written: a full disk, no permission). Any other exception is a bug and
    propagates with its traceback.
    """
    from jaxcomp.errors import JaxcompError, UsageError

    try:
        return int(fn() or 0)
    except UsageError as e:
        _close_bars()
        print(f"{prog}: error: {e} (see '{prog} --help')", file=sys.stderr)
        return 2
    except JaxcompError as e:
        _close_bars()
        print(f"{name}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        from jaxcomp.interrupts import exit_status

        _close_bars()
        print(f"{name}: {interrupted}", file=sys.stderr)
        return exit_status(e)
    except OSError as e:
        # Output that cannot be written (a full disk, a folder without write permission): one
        # line naming the path and the reason. Input errors are JaxcompErrors already.
        _close_bars()
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"{name}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 1


def _quiet_foreign_loop_errors(hook):
    """``sys.unraisablehook`` less the known echoes of a checkpoint write that failed (a full
    disk), which the one line of :func:`run_command` has reported already: tensorstore's
    threads then call back into orbax's asyncio loop that the failure has closed, and report
    ``RuntimeError: Event loop is closed`` as unraisable, with a traceback, for each pending
    write; orbax's writer threads log the failure with its traceback (absl logger, ERROR).
    Both are dropped (of the absl log, the records that carry a traceback: orbax logs each
    failure of its threads so, and the save re-raises it in the main thread); everything
    else goes to ``hook`` and the log as before."""
    import logging

    def unraisablehook(unraisable):
        if unraisable.exc_type is RuntimeError and \
                str(unraisable.exc_value) == "Event loop is closed":
            return
        hook(unraisable)

    def echo(record: logging.LogRecord) -> bool:  # orbax's logged tracebacks
        return not record.exc_info

    logging.getLogger("absl").addFilter(echo)
    return unraisablehook


def _close_bars() -> None:
    """The progress bars a failed run left open close first, so that its last line is the
    error's (:func:`jaxcomp._progress.close_all`; not imported if no bar was made)."""
    progress = sys.modules.get("jaxcomp._progress")
    if progress is not None:
        progress.close_all()


def console() -> None:
    """The ``jaxcomp`` console script: :func:`main` under the interrupt discipline.

    SIGINT and SIGTERM set a flag that the command acts on at its next safe point
    (:mod:`jaxcomp.interrupts`); the command cleans up and returns 130 or 143. The process then
    leaves through ``os._exit`` after flushing its streams, so that no exit status depends on
    the teardown of XLA's threads (which can abort a process left mid-compile). Only here:
    tests call :func:`main` in-process.
    """
    from jaxcomp import interrupts

    interrupts.install()
    sys.unraisablehook = _quiet_foreign_loop_errors(sys.unraisablehook)
    try:
        code = main()
    except SystemExit as e:  # argparse's --help, --version and usage errors
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
    except BaseException:  # a bug: its traceback, as Python would print it
        import traceback

        traceback.print_exc()
        code = 1
    if code == 0 and interrupts.pending() is not None:
        print("jaxcomp: the signal came after the work was complete; its outputs are complete",
              file=sys.stderr)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or a full disk: nothing more to say
            pass
    os._exit(int(code))


if __name__ == "__main__":
    console()
