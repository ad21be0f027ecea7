"""`hpr view` and `hpr up --view` refuse bad settings with one line and exit 2, before serving anything."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

from tests.conftest import ROOT


def hpr(*args: str, rendezvous: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "common.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=60, env=dict(os.environ, HPR_RENDEZVOUS=rendezvous))


def test_a_busy_port_is_one_line_and_exit_2(rendezvous):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        res = hpr("view", "--robot", f"c{os.getpid()}", "--port", str(busy.getsockname()[1]), rendezvous=rendezvous)
    assert res.returncode == 2, res.stderr
    line = res.stderr.strip().splitlines()[-1]
    assert line.startswith("hpr view: error: viewer: cannot serve on 127.0.0.1:"), res.stderr


def test_bad_view_settings_are_refused_before_anything_starts(rendezvous):
    res = hpr("view", "--tls-cert", "/nonexistent.pem", rendezvous=rendezvous)
    assert res.returncode == 2 and "tls_cert and tls_key go together" in res.stderr, res.stderr
    res = hpr("view", "--host", "robot.example", rendezvous=rendezvous)
    assert res.returncode == 2 and "not an IP address" in res.stderr, res.stderr
    res = hpr("up", "--sim", "--view", "70000", rendezvous=rendezvous)
    assert res.returncode == 2 and res.stderr.strip() == "hpr up: error: --view 70000: a TCP port in [0, 65535]"
