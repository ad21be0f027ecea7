"""Process supervision for `hpr up`: start each service as its own process, restart a crashed
one with exponential back-off, stop them all on exit with no orphans left.

Exit codes follow :mod:`common.process`: a child that exits with
:data:`~common.process.EXIT_CONFIG` (2, a configuration or usage error) is not restarted, and a
child that crashes more than ``max_restarts`` times in a row (without staying up
``healthy_after_s`` in between) is given up; either way :attr:`Supervisor.failure` says which and
why, and the caller stops the stack.

Children run in their own session (``start_new_session``: a process group ``stop_all`` signals as a
whole) and are started without ``preexec_fn`` — nothing runs between fork and exec, which is what
keeps a threaded parent (Zenoh's threads) safe. Each child is told the supervisor's pid
(:data:`common.process.PARENT_ENV`) and sets ``PR_SET_PDEATHSIG`` on itself at start-up
(``hpr run`` calls :func:`common.process.die_with_parent`), so even a ``kill -9`` of the supervisor
does not leave them running. Start children from the main thread (the signal follows the thread).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from common.process import EXIT_CONFIG, PARENT_ENV

log = logging.getLogger("hpr.supervisor")

# Consecutive restarts before a crash loop is given up: with the default back-off (0.5 s doubling)
# five restarts span 0.5 + 1 + 2 + 4 + 8 = 15.5 s — long enough for a transient (a device
# re-enumerating, a port in use), short enough that a broken service ends the run in seconds.
MAX_RESTARTS = 5


@dataclass(frozen=True)
class Failure:
    """A child the supervisor will not restart: its name, last exit code and the reason."""

    name: str
    code: int
    reason: str


@dataclass
class ChildSpec:
    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    restart: bool = True
    together: tuple[str, ...] = ()  # the services this child runs in one process (empty: just ``name``)

    @property
    def services(self) -> tuple[str, ...]:
        return self.together or (self.name,)


@dataclass
class _Child:
    spec: ChildSpec
    proc: subprocess.Popen | None = None
    log_file: IO | None = None
    started_at: float = 0.0
    backoff_s: float = 0.0
    restart_at: float | None = None
    exits: list[int] = field(default_factory=list)
    crashes: int = 0  # restarts since it last stayed up healthy_after_s
    down: bool = False  # exited and reaped


class Supervisor:
    """Start, watch and stop a set of child processes.

    Back-off: first restart after ``backoff_initial_s``, doubling up to ``backoff_max_s``; a child
    that stayed up for ``healthy_after_s`` starts again from the initial back-off and its crash
    count. Exit code 2, or more than ``max_restarts`` consecutive crashes: no restart, :attr:`failure`.
    """

    def __init__(self, specs: list[ChildSpec], log_dir: Path, *, backoff_initial_s: float = 0.5,
                 backoff_max_s: float = 10.0, healthy_after_s: float = 30.0,
                 max_restarts: int = MAX_RESTARTS) -> None:
        self.log_dir = log_dir
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children = {s.name: _Child(s) for s in specs}
        self.restarts: Counter[str] = Counter()
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.healthy_after_s = healthy_after_s
        self.max_restarts = max_restarts
        self.stopping = False
        self.failure: Failure | None = None

    def _spawn(self, child: _Child) -> None:
        if child.log_file is None:
            child.log_file = open(self.log_dir / f"{child.spec.name}.log", "ab", buffering=0)  # noqa: SIM115
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())}, **child.spec.env)
        child.proc = subprocess.Popen(child.spec.argv, stdout=child.log_file, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        child.started_at = time.monotonic()
        child.restart_at = None
        child.down = False

    def start(self, name: str) -> None:
        self._spawn(self.children[name])

    def start_all(self) -> None:
        for child in self.children.values():
            self._spawn(child)

    def pid(self, name: str) -> int | None:
        proc = self.children[name].proc
        return proc.pid if proc and proc.poll() is None else None

    def poll(self) -> list[str]:
        """Reap exited children and restart due ones; returns names restarted now. A child that will not
        be restarted (exit 2, crash loop) sets :attr:`failure` (the first one) and is left down."""
        restarted = []
        now = time.monotonic()
        for child in self.children.values():
            proc = child.proc
            if proc is not None and child.restart_at is None and not child.down:
                code = proc.poll()
                if code is None:
                    continue
                child.exits.append(code)
                child.down = True  # until restarted
                if self.stopping or not child.spec.restart or self.failure is not None:
                    continue
                if now - child.started_at >= self.healthy_after_s:
                    child.backoff_s, child.crashes = 0.0, 0
                if code == EXIT_CONFIG:
                    self._fail(child, code, f"exited with {code} (a configuration error: not restarted)")
                    continue
                if child.crashes >= self.max_restarts:
                    self._fail(child, code, f"exited with {describe_exit(code)} after {child.crashes} restart(s) "
                                            f"in a row: crash loop, given up")
                    continue
                child.crashes += 1
                child.backoff_s = min(self.backoff_max_s, max(self.backoff_initial_s, child.backoff_s * 2))
                child.restart_at = now + child.backoff_s
                log.warning("%s exited with %s; restarting in %.1f s", child.spec.name, describe_exit(code),
                            child.backoff_s)
            if child.restart_at is not None and now >= child.restart_at and not self.stopping:
                self._spawn(child)
                self.restarts[child.spec.name] += 1
                restarted.append(child.spec.name)
        return restarted

    def _fail(self, child: _Child, code: int, reason: str) -> None:
        self.failure = Failure(child.spec.name, code, reason)  # the caller reports it and stops the stack

    def stop_all(self, timeout_s: float = 5.0, order: list[str] | None = None) -> dict[str, int | None]:
        """SIGTERM every child's process group, wait, then SIGKILL what is left."""
        self.stopping = True
        names = order or list(self.children)
        for name in names:
            proc = self.children[name].proc
            if proc is not None and proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int | None] = {}
        for name in names:
            child = self.children[name]
            proc = child.proc
            if proc is None:
                codes[name] = None
                continue
            try:
                codes[name] = proc.wait(max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("%s did not stop within %.0f s: killed", name, timeout_s)
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                codes[name] = proc.wait()
            if child.log_file is not None:
                child.log_file.close()
                child.log_file = None
        return codes

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{name}.log"

    def tail(self, name: str, lines: int = 20) -> str:
        path = self.log_dir / f"{name}.log"
        if not path.is_file():
            return ""
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


def describe_exit(code: int) -> str:
    """``2`` or ``SIGKILL`` (Popen's negative code of a child ended by a signal)."""
    if code < 0:
        try:
            return signal.Signals(-code).name
        except ValueError:
            return f"signal {-code}"
    return str(code)
