"""Shared fixtures: a free loopback rendezvous port per test and plain Zenoh client sessions."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common import bus, keys

ROOT = Path(__file__).resolve().parents[1]
# The thesis tables as CSV (typed from the thesis; the independent truth the tests compare against).
REFERENCE = ROOT / "tests" / "data" / "reference"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def rendezvous() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def session(rendezvous: str) -> Iterator[zenoh.Session]:
    """A session configured like a service (it may bind the rendezvous itself)."""
    s = bus.open_session(None, rendezvous)
    yield s
    s.close()


def plain_client(rendezvous: str) -> zenoh.Session:
    """A plain zenoh-python client that only connects to the rendezvous (as a user's tool would)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{rendezvous}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def spawn(args: list[str], **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.update(kw.pop("env", {}))
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


def wait_until(pred, timeout: float = 10.0, period: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(period)
    return pred()


def stop(proc: subprocess.Popen, timeout: float = 20.0) -> float:
    """SIGTERM and wait; returns seconds to exit (kills and fails on a hang).

    The timeout only catches a hang: a torch-loaded interpreter alone takes seconds to finalize on a
    loaded machine. A test that cares how prompt the exit is asserts on the returned seconds.
    """
    t0 = time.monotonic()
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"process {proc.args} did not exit within {timeout} s of SIGTERM") from None
    return time.monotonic() - t0


class TokenWatch:
    """When each liveliness token matching ``key_expr`` last appeared (time.monotonic), from a subscriber."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.appeared: dict[str, float] = {}
        self._sub = session.liveliness().declare_subscriber(key_expr, self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.appeared[str(sample.key_expr)] = time.monotonic()

    def since(self, key: str, t: float) -> bool:
        """The token ``key`` (re)appeared after ``t``."""
        return self.appeared.get(key, -1.0) > t

    def close(self) -> None:
        self._sub.undeclare()


def wait_matched(session: zenoh.Session, key: str, timeout: float = 10.0) -> bool:
    """Until a put on ``key`` from ``session`` would reach a subscriber (Zenoh matching status).

    What is published before the subscriber's declaration has arrived is lost, so a test waits for
    this instead of sleeping "until the subscription propagates".
    """
    pub = session.declare_publisher(key)
    try:
        return wait_until(lambda: pub.matching_status.matching, timeout)
    finally:
        pub.undeclare()


def wait_linked(session: zenoh.Session, robot: str, service: str, publish_keys: list[str],
                timeout: float = 20.0) -> bool:
    """Until traffic flows both ways between ``session`` and a running ``service``.

    Ours reaches it: a put on each of ``publish_keys`` would match its subscribers. Its reaches us: a
    diagnostics message (1 Hz) arrives on a subscriber declared after the caller's own, so the service
    has also taken in every subscription the caller declared before (declarations keep their order).
    """
    heard = threading.Event()
    sub = session.declare_subscriber(keys.DIAGNOSTICS.key(robot, service=service), lambda _s: heard.set())
    try:
        return all(wait_matched(session, k, timeout) for k in publish_keys) and heard.wait(timeout)
    finally:
        sub.undeclare()


@pytest.fixture(scope="module")
def ccodec(tmp_path_factory):
    """The firmware codec compiled for the host (tests/ccodec.py), one process per test module."""
    from tests.ccodec import CCodec

    c = CCodec(tmp_path_factory.mktemp("codec"))
    yield c
    c.close()
