"""A Python plant follows its supervisor as the Rust nodes do
(``PILCO_PARENT_PID``, see ``pilco_bridge.supervision``)."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from pilco_bridge.supervision import PARENT_PID_ENV, parent_gone


def test_without_the_variable_nothing_is_arranged():
    assert parent_gone({}) is False


def test_the_named_parent_alive_is_not_gone():
    assert parent_gone({PARENT_PID_ENV: str(os.getppid())}) is False


def test_another_pid_than_the_parent_is_gone():
    assert parent_gone({PARENT_PID_ENV: str(os.getppid() + 100000)}) is True


@pytest.mark.parametrize("value", ["", "lab", "-3", "0", "12x"])
def test_a_value_that_is_no_pid_is_named(value):
    with pytest.raises(ValueError, match=PARENT_PID_ENV):
        parent_gone({PARENT_PID_ENV: value})


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_sigkilled_supervisor_sends_its_child_a_sigterm(tmp_path):
    # supervisor -> child; the child follows the supervisor, then waits for
    # SIGTERM and writes a file when it gets one. SIGKILL the supervisor:
    # the child must get its SIGTERM.
    marker = tmp_path / "terminated"
    ready = tmp_path / "ready"
    child = textwrap.dedent(f"""
        import os, signal, sys, time
        from pilco_bridge.supervision import parent_gone
        def on_term(*_):
            open({str(marker)!r}, "w").write("SIGTERM")
            sys.exit(0)
        signal.signal(signal.SIGTERM, on_term)
        assert not parent_gone()
        open({str(ready)!r}, "w").write("ready")
        time.sleep(60)
    """)
    supervisor = textwrap.dedent(f"""
        import os, subprocess, sys, time
        env = dict(os.environ, {PARENT_PID_ENV}=str(os.getpid()))
        subprocess.Popen([sys.executable, "-c", {child!r}], env=env)
        time.sleep(60)
    """)
    sup = subprocess.Popen([sys.executable, "-c", supervisor])
    try:
        deadline = time.monotonic() + 20
        while not ready.exists():
            assert time.monotonic() < deadline, "the child did not start"
            time.sleep(0.05)
        sup.send_signal(signal.SIGKILL)
        sup.wait(timeout=10)
        deadline = time.monotonic() + 10
        while not marker.exists():
            assert time.monotonic() < deadline, "the child got no SIGTERM when its supervisor died"
            time.sleep(0.05)
        assert marker.read_text() == "SIGTERM"
    finally:
        if sup.poll() is None:
            sup.kill()
