"""Process supervision for `hpr up`: start each service as its own process, restart a crashed
one with exponential back-off, stop them all on exit with no orphans left.

Children run in their own process group and get ``PR_SET_PDEATHSIG`` (SIGTERM), so even a
``kill -9`` of the supervisor itself does not leave them running.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

log = logging.getLogger("hpr.supervisor")

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:  # not Linux: process groups still let stop_all() reach every child
        pass


@dataclass
class ChildSpec:
    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    restart: bool = True


@dataclass
class _Child:
    spec: ChildSpec
    proc: subprocess.Popen | None = None
    log_file: IO | None = None
    started_at: float = 0.0
    backoff_s: float = 0.0
    restart_at: float | None = None
    exits: list[int] = field(default_factory=list)


class Supervisor:
    """Start, watch and stop a set of child processes.

    Back-off: first restart after ``backoff_initial_s``, doubling up to ``backoff_max_s``; a child
    that stayed up for ``healthy_after_s`` starts again from the initial back-off.
    """

    def __init__(self, specs: list[ChildSpec], log_dir: Path, *, backoff_initial_s: float = 0.5,
                 backoff_max_s: float = 10.0, healthy_after_s: float = 30.0) -> None:
        self.log_dir = log_dir
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children = {s.name: _Child(s) for s in specs}
        self.restarts: Counter[str] = Counter()
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.healthy_after_s = healthy_after_s
        self.stopping = False

    def _spawn(self, child: _Child) -> None:
        if child.log_file is None:
            child.log_file = open(self.log_dir / f"{child.spec.name}.log", "ab", buffering=0)  # noqa: SIM115
        env = dict(os.environ, PYTHONUNBUFFERED="1", **child.spec.env)
        child.proc = subprocess.Popen(child.spec.argv, stdout=child.log_file, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, env=env, start_new_session=True,
                                      preexec_fn=_die_with_parent)
        child.started_at = time.monotonic()
        child.restart_at = None

    def start(self, name: str) -> None:
        self._spawn(self.children[name])

    def start_all(self) -> None:
        for child in self.children.values():
            self._spawn(child)

    def pid(self, name: str) -> int | None:
        proc = self.children[name].proc
        return proc.pid if proc and proc.poll() is None else None

    def poll(self) -> list[str]:
        """Reap exited children and restart due ones; returns names restarted now."""
        restarted = []
        now = time.monotonic()
        for child in self.children.values():
            proc = child.proc
            if proc is not None and child.restart_at is None:
                code = proc.poll()
                if code is None:
                    continue
                child.exits.append(code)
                if self.stopping or not child.spec.restart:
                    continue
                if now - child.started_at >= self.healthy_after_s:
                    child.backoff_s = 0.0
                child.backoff_s = min(self.backoff_max_s, max(self.backoff_initial_s, child.backoff_s * 2))
                child.restart_at = now + child.backoff_s
                log.warning("%s exited with %s; restarting in %.1f s", child.spec.name, code, child.backoff_s)
            if child.restart_at is not None and now >= child.restart_at and not self.stopping:
                self._spawn(child)
                self.restarts[child.spec.name] += 1
                restarted.append(child.spec.name)
        return restarted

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

    def tail(self, name: str, lines: int = 20) -> str:
        path = self.log_dir / f"{name}.log"
        if not path.is_file():
            return ""
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
