"""The interrupt discipline (jaxcomp.interrupts) and the console script's exit path.

Each case runs in a subprocess: the handlers are process-wide, and the console script leaves
through ``os._exit``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from jaxcomp import interrupts


def _py(code: str, env: dict | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, **(env or {})})


def test_a_signal_only_sets_the_flag_until_a_safe_point():
    r = _py("""
        import os, signal
        from jaxcomp import interrupts
        interrupts.install()
        os.kill(os.getpid(), signal.SIGINT)
        print("ran on", interrupts.pending())      # no KeyboardInterrupt here
        try:
            interrupts.checkpoint("work")
        except interrupts.Interrupted as e:
            print("raised", e.signum, e.exit_status, isinstance(e, KeyboardInterrupt))
    """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:2] == ["ran on 2", "raised 2 130 True"]


def test_sigterm_exits_143_and_a_second_signal_aborts_at_once():
    r = _py("""
        import os, signal, time
        from jaxcomp import interrupts
        interrupts.install()
        os.kill(os.getpid(), signal.SIGTERM)
        try:
            interrupts.checkpoint()
        except interrupts.Interrupted as e:
            print(e.exit_status, flush=True)
        os.kill(os.getpid(), signal.SIGINT)   # the second: abort inside the clean-up
        time.sleep(5)
        print("not reached")
    """)
    assert r.stdout.split() == ["143"]
    assert r.returncode == 130 and "jaxcomp: aborted" in r.stderr


def test_the_library_installs_nothing_on_import():
    r = _py("""
        import signal
        before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
        import jaxcomp, jaxcomp.interrupts, jaxcomp.cli
        after = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
        print(before == after, jaxcomp.interrupts.installed())
    """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["True", "False"]


@pytest.mark.parametrize("installed", [True, False])
def test_deferred_holds_the_signal_to_the_end_of_the_block(installed):
    r = _py(f"""
        import os, signal
        from jaxcomp import interrupts
        if {installed}:
            interrupts.install()
        try:
            with interrupts.deferred() as held:
                os.kill(os.getpid(), signal.SIGINT)
                print("inside", flush=True)
            print("not reached")
        except KeyboardInterrupt:
            print("after", bool(held))
    """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:2] == ["inside", "after True"]


def test_the_hook_signals_at_the_named_moment_and_count():
    r = _py("""
        from jaxcomp import interrupts
        interrupts.install()
        for i in range(1, 6):
            try:
                interrupts.checkpoint("work")
            except interrupts.Interrupted as e:
                print("stopped at", i, e.signum)
                break
    """, env={interrupts.TEST_ENV: "compile,work:3@TERM"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "stopped at 3 15"


def test_the_console_script_exits_through_one_path():
    ok = subprocess.run([sys.executable, "-m", "jaxcomp.cli", "--version"], capture_output=True,
                        text=True, timeout=60)
    assert ok.returncode == 0 and ok.stdout.startswith("jaxcomp ")
    bad = subprocess.run([sys.executable, "-m", "jaxcomp.cli", "no-such-command"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_an_unwritable_output_is_one_line(tmp_path):
    from jaxcomp.cli import run_command

    def fail():
        raise OSError(28, "No space left on device", str(tmp_path / "x.json"))

    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        status = run_command("jaxcomp test", fail)
    assert status == 1
    assert err.getvalue() == f"jaxcomp: error: {tmp_path / 'x.json'}: No space left on device\n"


def test_progress_off_a_terminal_is_plain_lines():
    r = _py("""
        import time
        from jaxcomp._progress import tqdm
        for _ in tqdm(range(20), desc="t"):
            time.sleep(0.02)
    """, env={"JAXCOMP_PROGRESS_S": "0.1"})
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert 2 <= len(lines) <= 20 and lines[-1].startswith("t: 100%"), lines


def test_a_final_block_completes_the_run_and_keeps_the_signal_pending():
    r = _py("""
        import os, signal
        from jaxcomp import interrupts
        interrupts.install()
        with interrupts.deferred(final=True) as held:
            os.kill(os.getpid(), signal.SIGINT)
        print("complete", bool(held), interrupts.pending())
    """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "complete True 2"


def test_checking_an_output_sweeps_what_a_killed_run_left(tmp_path):
    from jaxcomp import _io

    (tmp_path / ".r.json.partial-abc").write_text("{")
    (tmp_path / ".r.json.partial-dir").mkdir()
    (tmp_path / ".r.json.partial-dir" / "x").write_text("")
    (tmp_path / ".other.json.partial-abc").write_text("{")  # another output's: kept
    _io.check_output(tmp_path / "r.json", "file")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.json.partial-abc"]
