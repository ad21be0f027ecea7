"""The supervisor restarts crashed children with back-off and leaves no orphans."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from services.stack.supervisor import ChildSpec, Supervisor
from tests.conftest import wait_until

SLEEPER = [sys.executable, "-c", "import time,signal,sys; signal.signal(signal.SIGTERM, lambda *a: sys.exit(0));"
           " [time.sleep(0.05) for _ in range(100000)]"]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0): look at its state
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(")")[-1].split()[0] != "Z"


def test_restart_with_backoff_and_clean_stop(tmp_path):
    sup = Supervisor([ChildSpec("a", SLEEPER), ChildSpec("b", SLEEPER)], tmp_path, backoff_initial_s=0.2)
    sup.start_all()
    try:
        pid = sup.pid("a")
        assert pid and sup.pid("b")
        os.kill(pid, signal.SIGKILL)
        t0 = time.monotonic()
        assert wait_until(lambda: bool(sup.poll()) or (sup.pid("a") not in (None, pid)), 5)
        assert sup.restarts["a"] == 1 and time.monotonic() - t0 >= 0.15  # waited for the back-off
        new = sup.pid("a")
        assert new and new != pid
        os.kill(new, signal.SIGKILL)
        wait_until(lambda: sup.poll() == ["a"], 5)
        assert sup.children["a"].backoff_s == 0.4  # doubled
    finally:
        pids = [sup.pid("a"), sup.pid("b")]
        codes = sup.stop_all(timeout_s=5)
    assert codes["b"] == 0
    assert not any(p and alive(p) for p in pids)


def test_children_die_with_a_killed_supervisor(tmp_path):
    """kill -9 of the supervisor itself leaves no orphans (PR_SET_PDEATHSIG)."""
    # the child is what `hpr run` is: it asks for the parent-death signal itself, first thing
    child = [sys.executable, "-c", "from common.process import die_with_parent; assert die_with_parent();"
             + SLEEPER[2]]
    script = (
        "import sys, time; from pathlib import Path;"
        "from services.stack.supervisor import ChildSpec, Supervisor;"
        f"s = Supervisor([ChildSpec('x', {child!r})], Path({str(tmp_path)!r}));"
        "s.start_all(); print(s.pid('x'), flush=True); time.sleep(60)"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    child_pid = int(parent.stdout.readline())
    assert alive(child_pid)
    parent.kill()
    parent.wait()
    assert wait_until(lambda: not alive(child_pid), 5), "child outlived its supervisor"


def exiting(code: int) -> list[str]:
    return [sys.executable, "-c", f"import sys; print('bad value in [x] y', flush=True); sys.exit({code})"]


def test_a_configuration_error_is_not_restarted(tmp_path):
    sup = Supervisor([ChildSpec("a", exiting(2)), ChildSpec("b", SLEEPER)], tmp_path, backoff_initial_s=0.05)
    sup.start_all()
    try:
        assert wait_until(lambda: (sup.poll(), sup.failure)[1] is not None, 10)
        assert sup.failure.name == "a" and sup.failure.code == 2 and "not restarted" in sup.failure.reason
        time_left = time.monotonic() + 0.3
        while time.monotonic() < time_left:  # polled on: still no restart
            assert sup.poll() == []
        assert sup.restarts["a"] == 0 and sup.children["a"].exits == [2]
        assert sup.tail("a") == "bad value in [x] y"
    finally:
        sup.stop_all(timeout_s=5)


def test_a_crash_loop_is_given_up_after_max_restarts(tmp_path):
    sup = Supervisor([ChildSpec("a", exiting(1))], tmp_path, backoff_initial_s=0.02, backoff_max_s=0.05,
                     max_restarts=3)
    sup.start_all()
    try:
        assert wait_until(lambda: (sup.poll(), sup.failure)[1] is not None, 20)
        assert sup.restarts["a"] == 3 and sup.children["a"].exits == [1, 1, 1, 1]
        assert sup.failure.reason == "exited with 1 after 3 restart(s) in a row: crash loop, given up"
    finally:
        sup.stop_all(timeout_s=5)


def test_children_are_told_who_their_supervisor_is(tmp_path):
    """No preexec_fn: the child learns the supervisor's pid from the environment and asks for the signal itself."""
    probe = [sys.executable, "-c", "import os, sys; from common.process import PARENT_ENV, die_with_parent;"
             "print(os.environ[PARENT_ENV] == str(os.getppid()), die_with_parent(), flush=True)"]
    sup = Supervisor([ChildSpec("p", probe, restart=False)], tmp_path)
    sup.start_all()
    try:
        assert wait_until(lambda: sup.tail("p") != "", 20)
    finally:
        sup.stop_all(timeout_s=5)
    assert sup.tail("p") == "True True"
