"""The gps service on a real pseudo-terminal: the port closes and reopens mid-stream (unplug /
replug behind a stable symlink) and the stream resumes; `hpr gps decode` on a raw capture, with
its MCAP export read back by the mcap library."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pymap3d
import pytest
from mcap.reader import make_reader

from common import bus, keys
from services.gps import midg
from services.sim.emulated_devices import EmulatedMidg
from tests.conftest import ROOT, spawn, stop, wait_until


def test_port_closed_and_reopened_mid_stream(tmp_path, rendezvous, session):
    dev = EmulatedMidg(symlink=tmp_path / "midg")
    gps = spawn(["-m", "common.cli", "run", "gps", "--rendezvous", rendezvous, "--port", dev.path,
                 "--set", "gps.reopen_period_s=0.1", "--origin", "25.31,55.49,0"])
    try:
        b = bus.Bus(session, "r1")
        fixes = []
        lock = threading.Lock()

        def on_fix(msg, _k):
            with lock:
                fixes.append(msg)
        b.subscribe(keys.GPS_FIX, on_fix)
        events = []
        b.subscribe(keys.EVENTS, lambda msg, _k: events.append(msg), service="gps")
        assert bus.wait_for_liveliness(session, keys.health_token("r1", "gps"), 20)

        def stream(t0: int, n: int, lat: float) -> None:
            for k in range(n):
                dev.send_nav_pv(t0 + 20 * k, lat, 55.49, 1.0)
                time.sleep(0.01)

        deadline = time.monotonic() + 10
        while not fixes and time.monotonic() < deadline:   # until the service has the pty open and flushed
            stream(0, 2, 25.3100)
        stream(0, 20, 25.3100)
        assert wait_until(lambda: len(fixes) >= 15, 5), len(fixes)
        # Half a frame, then the cable goes: the reader must not carry the fragment over.
        dev.send_raw(midg.encode_nav_pv(999, midg.Position("LLA", 55.49, 25.3199, 1.0))[:12])
        losses = lambda: sum(e.kind == "port" and e.text.startswith("lost") for e in events)  # noqa: E731
        n_lost = losses()
        dev.unplug()
        assert wait_until(lambda: losses() > n_lost, 10), events  # the service saw the cable go
        dev.replug()
        with lock:
            n_before = len(fixes)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:   # until the service has the new pty open
            stream(10_000, 5, 25.3102)
            with lock:
                if len(fixes) > n_before:
                    break
        stream(20_000, 20, 25.3102)
        assert wait_until(lambda: sum(f.lat_deg == pytest.approx(25.3102) for f in fixes) >= 15, 5)
        with lock:
            assert all(f.lat_deg in (pytest.approx(25.31), pytest.approx(25.3102)) for f in fixes)
            assert all(f.gps_time_ms != 999 for f in fixes)
        b.close()
    finally:
        stop(gps)
        dev.close()


def test_decode_capture_json_and_mcap(tmp_path):
    origin = (25.31, 55.49, 0.0)
    cap = bytearray(b"\x00\x81\xa1garbage")
    expect = []
    for k in range(20):
        lat, lon, h = 25.31 + k * 1e-5, 55.49 - k * 1e-5, 2.0
        if k % 5 == 0:
            cap += midg.encode_gps_pv(k * 20, midg.Position("LLA", lon, lat, h))
            expect.append(("GPS_PV", lat, lon, h))
        cap += midg.encode_nav_pv(k * 20, midg.Position("ECEF", *pymap3d.geodetic2ecef(lat, lon, h)))
        expect.append(("NAV_PV", lat, lon, h))
        cap += midg.encode_nav_sensor(k * 20, 45.0)
        if k == 10:
            bad = bytearray(midg.encode_status(k))
            bad[6] ^= 0xFF
            cap += bad
    f = tmp_path / "capture.bin"
    f.write_bytes(bytes(cap))
    out = tmp_path / "gps.mcap"
    r = subprocess.run([sys.executable, "-m", "common.cli", "gps", "decode", str(f), "--origin", "25.31,55.49,0",
                        "--json", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert [x["msg"] for x in lines] == [e[0] for e in expect]
    for line, (_m, lat, lon, h) in zip(lines, expect, strict=True):
        e, n, u = pymap3d.geodetic2enu(lat, lon, h, *origin)
        assert abs(line["lat"] - lat) < 1e-7 and abs(line["lon"] - lon) < 1e-7
        assert abs(line["e"] - e) < 0.03 and abs(line["n"] - n) < 0.03 and abs(line["u"] - u) < 0.03
        assert line["valid"] is True and line["fix"] == 3
        assert set(line) == {"msg", "t_ms", "lat", "lon", "alt", "e", "n", "u", "valid", "fix"}
    summary = json.loads(r.stderr.strip().splitlines()[-1].split(": ", 1)[1])
    assert summary["rejected"] == 2 and summary["bytes_skipped"] > 0   # the fake header + the bad STATUS
    assert summary["frames"] == len(expect) + 20
    with out.open("rb") as fh:
        reader = make_reader(fh)
        topics: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert schema.name == keys.topic_for_key(channel.topic).model.__name__
            keys.topic_for_key(channel.topic).model.model_validate_json(message.data)
    assert topics == {"hpr/r1/gps/fix": len(expect), "hpr/r1/gps/enu": len(expect), "hpr/r1/gps/heading": 20}


def test_decode_bad_arguments_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "common.cli", "gps", "decode", str(tmp_path / "nope.bin")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "no such file" in r.stderr
    f = tmp_path / "x.bin"
    f.write_bytes(b"")
    r = subprocess.run([sys.executable, "-m", "common.cli", "gps", "decode", str(f), "--origin", "95,0,0"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--origin" in r.stderr and r.stderr.strip().count("\n") == 0
