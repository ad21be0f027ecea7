"""Recorder and replay over a real loopback Zenoh network (separate processes, real files, kill -9)."""

from __future__ import annotations

import json
import os
import re
import signal
import threading
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from common import bus, keys
from common import messages as m
from services.recorder.mcapfile import BusMcapWriter, Recording, iter_recording
from services.recorder.replay import ReplayOptions, publish_on_zenoh, replay
from services.recorder.report import load, summarize
from tests.conftest import plain_client, spawn, stop, wait_matched, wait_until
from tests.recorder_mission import Truth, mission

T0 = 1_000_000_000  # stamps start at 1 s so that no publisher treats them as "unset"


def enc(msg: m.Message) -> str:
    return "application/json;" + type(msg).__name__


def start_recorder(rendezvous: str, out: Path, *extra: str):
    proc = spawn(["-m", "common.cli", "record", str(out), "--rendezvous", rendezvous, *extra])
    s = bus.open_session(None, rendezvous)
    if not bus.wait_for_liveliness(s, keys.health_token("r1", "recorder"), 20):
        proc.kill()
        s.close()
        raise AssertionError("recorder never came up: " + (proc.stdout.read() if proc.stdout else ""))
    return proc, s


class Collector:
    """A raw subscriber on hpr/** keeping (key, payload, encoding, arrival)."""

    def __init__(self, session: zenoh.Session, expr: str = "hpr/**") -> None:
        self.items: list[tuple[str, bytes, str, float]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(expr, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(s.key_expr), s.payload.to_bytes(), str(s.encoding), time.monotonic()))

    def of(self, pred) -> list[tuple[str, bytes, str, float]]:
        with self._lock:
            return [x for x in self.items if pred(x[0])]


def bus_messages(path: Path, robot: str = "r1", rec: Recording | None = None):
    """(key, payload, encoding) of the recorded bus traffic of ``robot`` minus the recorder's own."""
    out = []
    for _s, c, msg in iter_recording(path, rec):
        if c.topic.startswith(f"hpr/{robot}/") and "/recorder/" not in c.topic:
            out.append((c.topic, msg.data, c.metadata.get("zenoh_encoding")))
    return out


def test_record_over_zenoh_every_message_exact_and_counted(rendezvous, tmp_path):
    out = tmp_path / "run.mcap"
    proc, s = start_recorder(rendezvous, out, "--exclude", "hpr/*/secret/**")
    client = plain_client(rendezvous)
    diags: list[m.Diagnostics] = []
    try:
        b = bus.Bus(s, "r1")
        b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="recorder")
        publish, close = publish_on_zenoh(s)
        assert wait_matched(s, keys.WHEELS.key("r1")), "the recorder's subscription never reached us"
        assert wait_matched(client, "hpr/r1/vendor/blob"), "the recorder's subscription never reached the client"
        sent = []
        truth = Truth()
        for key, msg in mission(duration_s=3.0, t0_ns=T0, truth=truth):
            payload = bus.encode(msg)
            publish(key, payload, enc(msg))
            sent.append((key, payload, enc(msg)))
        for i in range(5):  # a plain client with foreign payloads
            client.put("hpr/r1/vendor/blob", bytes([0, 255, i]), encoding=zenoh.Encoding("application/octet-stream"))
            client.put("hpr/r1/secret/token", b"not for the file")
            sent.append(("hpr/r1/vendor/blob", bytes([0, 255, i]), "application/octet-stream"))
        n = len(sent)
        # written also counts the recorder's own start event and, when diagnostics k (seq k) is taken, its
        # k earlier diagnostics: every message sent is in the file once written reaches n + 1 + seq
        assert wait_until(lambda: diags and diags[-1].counters.get("written", 0) >= n + 1 + diags[-1].seq, 20), \
            diags[-1:]
        close()
        b.close()
    finally:
        s.close()
        client.close()
        stop(proc, 10)
    assert proc.returncode == 0
    got = bus_messages(out)
    vendor = [g for g in got if "vendor" in g[0]]
    assert len(vendor) == 5 and all(g[2] == "application/octet-stream" for g in vendor)
    assert not [g for g in got if "secret" in g[0]]
    # per key, every message, in publication order, byte for byte, with its encoding
    for key in {k for k, _p, _e in sent}:
        assert [g for g in got if g[0] == key] == [x for x in sent if x[0] == key], key
    last = diags[-1].counters
    assert last["dropped"] == 0 and last["seq_gaps"] == 0 and 4 <= last["excluded"] <= 5  # snapshot, not a sum
    # the final account, after the queue is drained: nothing received went missing
    log = proc.stdout.read()
    mt = re.search(r"recorded (\d+) of (\d+) messages \((\d+) excluded, (\d+) dropped, (\d+) seq gaps\)", log)
    assert mt, log
    written, received, excluded, dropped, gaps = map(int, mt.groups())
    assert written + excluded == received and dropped == 0 and gaps == 0 and excluded == 5
    assert written == len(got) + len([1 for _s, c, _m in iter_recording(out)
                                                   if "/recorder/" in c.topic and not c.topic.startswith("foxglove")])
    with open(out, "rb") as f:  # a complete, indexed file
        reader = make_reader(f)
        assert reader.get_summary() is not None
        md = {x.name: x.metadata for x in reader.iter_metadata()}
    assert md["hpr"]["robot_id"] == "r1" and md["hpr"]["software_version"]
    assert json.loads(md["config"]["robot_config_json"])["bus"]["rendezvous"] == rendezvous
    # and the recording reports: the drive's headline figures come out of the recorded file
    summary = summarize(load(out))  # the report's numbers (its figures are tested in test_recorder_report)
    assert summary["distance_m"] == pytest.approx(truth.distance_m, rel=1e-3)
    assert summary["energy_wh"]["fuel_cell"] == pytest.approx(truth.energy_wh["fuel_cell"], rel=0.01)
    assert summary["recorder"]["dropped"] == 0


def test_kill_9_keeps_everything_up_to_the_last_flush_and_recover(rendezvous, tmp_path):
    """kill -9 mid-run: every message the recorder reported as flushed (diagnostics) is readable."""
    out = tmp_path / "crash.mcap"
    proc, s = start_recorder(rendezvous, out)
    sent: list[tuple[str, bytes]] = []
    diags: list[m.Diagnostics] = []
    running = threading.Event()
    running.set()
    try:
        b = bus.Bus(s, "r1")
        b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="recorder")
        publish, close = publish_on_zenoh(s)
        assert wait_matched(s, keys.WHEELS.key("r1")), "the recorder's subscription never reached us"

        def publisher() -> None:  # the simulator's step mix at real-time pace, until the kill
            step: list[tuple[str, m.Message]] = []
            for key, msg in mission(duration_s=60.0, t0_ns=T0):
                step.append((key, msg))
                if isinstance(msg, m.MotionState):
                    for k2, m2 in step:
                        payload = bus.encode(m2)
                        publish(k2, payload, enc(m2))
                        sent.append((k2, payload))
                    step.clear()
                    time.sleep(0.01)
                if not running.is_set():
                    return

        th = threading.Thread(target=publisher, daemon=True)
        th.start()
        assert wait_until(lambda: diags and diags[-1].counters.get("flushed", 0) >= 800, 30), diags[-1:]
        flushed = diags[-1].counters["flushed"]
        os.kill(proc.pid, signal.SIGKILL)  # mid-run: the publisher is still going
        proc.wait(10)
        running.clear()
        th.join(10)
        close()
        b.close()
    finally:
        s.close()
        if proc.poll() is None:
            proc.kill()
    rec = Recording(out)
    everything = [c.topic for _s, c, _m in iter_recording(out, rec) if not c.topic.startswith("foxglove/")]
    assert not rec.complete, "a kill -9'd file has no summary"
    assert rec.metadata["hpr"]["robot_id"] == "r1"
    assert len(everything) >= flushed, (len(everything), flushed, rec.error, out.stat().st_size)
    got = [(k, p) for k, p, _e in bus_messages(out)]
    assert got == sent[:len(got)] and len(got) < len(sent)

    fixer = spawn(["-m", "common.cli", "record", "recover", str(out)])
    assert fixer.wait(60) == 0, fixer.stdout.read()
    fixed = out.with_name("crash-recovered.mcap")
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        again = [(c.topic, msg.data) for _s, c, msg in reader.iter_messages()
                 if c.topic.startswith("hpr/r1/") and "/recorder/" not in c.topic]
    assert again == got


def write_recording(path: Path, duration_s: float = 2.0, robot: str = "r1") -> list[tuple[str, bytes, str, int, int]]:
    """A recording as the recorder makes it of a lockstep run 10× faster than real time (receive time advances
    1 ms per 10 ms of stamps, from now), returned as written: (key, payload, encoding, received, stamp)."""
    w = BusMcapWriter(path)
    base = time.time_ns()
    out = []
    for key, msg in mission(duration_s=duration_s, t0_ns=T0, robot=robot):
        received = base + (msg.stamp - T0) // 10
        payload = bus.encode(msg)
        w.write(key, payload, enc(msg), received)
        out.append((key, payload, enc(msg), received, msg.stamp))
    w.close()
    return out


def test_replay_max_rate_keys_remap_clock(rendezvous, tmp_path, session):
    path = tmp_path / "r.mcap"
    written = write_recording(path, duration_s=1.5)
    listener = plain_client(rendezvous)
    try:
        col = Collector(listener)
        publish, close = publish_on_zenoh(session)
        assert wait_matched(session, keys.WHEELS.key("r1")), "the listener's subscription never reached us"
        # --max: everything, in order, bytes and encodings as recorded
        stats = replay(path, ReplayOptions(rate=None), publish)
        assert stats.published == len(written)
        assert wait_until(lambda: len(col.of(lambda k: k.startswith("hpr/r1/"))) >= len(written), 10)
        got = col.of(lambda k: k.startswith("hpr/r1/"))
        assert [(k, p, e) for k, p, e, _t in got] == [(k, p, e) for k, p, e, _l, _s in written]

        # --rate 2 with --keys and --remap-robot: only wheels, under r9, paced at twice mission time (the stamps,
        # not the 10× shorter receive times)
        wheels = [x for x in written if x[0].endswith("/io/wheels")]
        span = (wheels[-1][4] - wheels[0][4]) / 1e9
        t0 = time.monotonic()
        stats = replay(path, ReplayOptions(rate=2.0, keys=["hpr/*/io/wheels"], remap_robot="r9"), publish)
        took = time.monotonic() - t0
        assert stats.published == len(wheels)
        assert wait_until(lambda: len(col.of(lambda k: k.startswith("hpr/r9/"))) >= len(wheels), 10)
        r9 = col.of(lambda k: k.startswith("hpr/r9/"))
        assert {k for k, *_ in r9} == {"hpr/r9/io/wheels"}
        assert [p for _k, p, _e, _t in r9] == [p for _k, p, *_ in wheels]
        assert took >= 0.9 * span / 2.0, f"replayed {span:.2f} s at rate 2 in {took:.2f} s"  # pacing honoured
        assert took < span / 2.0 + 10.0  # generous hang guard, not a timing assertion

        # --clock from a start offset, looping twice: sim/clock follows the recorded stamps, never backwards
        n0 = len(col.items)
        stats = replay(path, ReplayOptions(rate=None, clock=True, loop=True, max_loops=2, start_offset_s=0.5,
                                           keys=["hpr/*/io/power", "hpr/*/sim/clock"]), publish)
        assert stats.loops == 2
        assert wait_until(lambda: len(col.items) - n0 >= stats.published + stats.clock_ticks, 10)
        new = col.items[n0:]
        clocks = [m.Clock.model_validate_json(p) for k, p, _e, _t in new if k == "hpr/r1/sim/clock"]
        powers = [m.PowerSample.model_validate_json(p) for k, p, _e, _t in new if k.endswith("io/power")]
        assert len(clocks) == stats.clock_ticks and [e for k, _p, e, _t in new if k.endswith("sim/clock")][0] == \
            "application/json;Clock"
        per_pass = len([x for x in written if x[0].endswith("io/power") and x[4] - T0 >= 0.5e9])
        assert len(powers) == 2 * per_pass  # recorded sim/clock replaced, not doubled; offset applied
        assert min(p.stamp for p in powers) >= T0 + 0.5e9
        stamps = [c.stamp for c in clocks]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        assert stamps[0] == T0 + 500_000_000
        assert all(b - a >= 10_000_000 for a, b in zip(stamps, stamps[1:], strict=False))
        assert [c.step for c in clocks] == sorted(c.step for c in clocks)
        span_pass = max(p.stamp for p in powers) - min(p.stamp for p in powers)
        assert stamps[-1] - stamps[0] >= 2 * span_pass  # the second pass continues after the first
        close()
    finally:
        listener.close()


def test_replay_cli_drives_sim_clock_services_on_recorded_time(rendezvous, tmp_path):
    """``hpr replay --clock --remap-robot`` feeds a recorded drive to services of another robot id.

    A recorder with ``[bus] clock = "sim"`` stamps its diagnostics with the replayed time; the example
    service answers every replayed wheel sample (the recorded motor commands are not replayed).
    """
    path = tmp_path / "c.mcap"
    written = write_recording(path, duration_s=1.0)
    s = bus.open_session(None, rendezvous)
    svc = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous, "--robot", "t5"])
    sim_rec = spawn(["-m", "common.cli", "run", "recorder", "--rendezvous", rendezvous, "--robot", "t5",
                     "--clock", "sim", "--out", str(tmp_path / "t5.mcap"), "--keys", "hpr/t5/**"])
    try:
        for name in ("example", "recorder"):
            assert bus.wait_for_liveliness(s, keys.health_token("t5", name), 20), name
        b = bus.Bus(s, "t5")
        cmds: list[m.MotorCommand] = []
        diags: list[m.Diagnostics] = []
        b.subscribe(keys.MOTOR_CMD, lambda msg, _k: cmds.append(msg))
        b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="recorder")
        rp = spawn(["-m", "common.cli", "replay", str(path), "--max", "--clock", "--remap-robot", "t5",
                    "--keys", "hpr/r1/io/**", "hpr/r1/sim/clock", "--rendezvous", rendezvous, "--wait", "1.0"])
        assert rp.wait(60) == 0, rp.stdout.read()
        out = rp.stdout.read()
        io = [x for x in written if "/io/" in x[0]]
        wheels = [x for x in io if x[0].endswith("io/wheels")]
        assert f"replayed {len(io)} messages" in out, out
        assert wait_until(lambda: len(cmds) >= len(wheels), 10), (len(cmds), len(wheels))
        assert [c.answers_step for c in cmds] == list(range(len(wheels)))
        last_stamp = max(x[4] for x in io)
        assert wait_until(lambda: diags and diags[-1].stamp == last_stamp, 5), (diags[-1:], last_stamp)
        b.close()
    finally:
        stop(svc)
        stop(sim_rec, 10)
        s.close()
    got = bus_messages(tmp_path / "t5.mcap", robot="t5")
    assert [p for k, p, _e in got if k == "hpr/t5/io/power"] == [p for k, p, *_ in io if k.endswith("io/power")]


def test_disk_full_and_bad_paths_fail_with_one_line(rendezvous, tmp_path):
    (tmp_path / "file.txt").write_text("a file, not a directory")
    # two robot ids: a second recorder of the same robot would refuse to start while the first is alive
    full = spawn(["-m", "common.cli", "record", "/dev/full", "--rendezvous", rendezvous, "--robot", "dfull"])
    bad = spawn(["-m", "common.cli", "record", str(tmp_path / "file.txt" / "x.mcap"), "--rendezvous", rendezvous,
                 "--robot", "dbad"])
    try:
        assert full.wait(30) == 1
        out = full.stdout.read()
        assert "write_error: writing /dev/full: OSError: [Errno 28] No space left on device" in out, out
        assert "Traceback" not in out
        assert bad.wait(30) == 2
        err = bad.stdout.read().strip()
        assert err.startswith("hpr record: error: recorder: cannot create") and "\n" not in err, err
    finally:
        for p in (full, bad):
            if p.poll() is None:
                p.kill()
                p.wait()
    rp = spawn(["-m", "common.cli", "replay", str(tmp_path / "none.mcap"), "--rendezvous", rendezvous])
    assert rp.wait(30) == 2 and "no such file" in rp.stdout.read()
