"""Defence in depth at the device: every layer that drives the relays refuses to leave the bus
without a source unless told it is an emergency stop, and makes before it breaks.

Layers: the firmware's C (host-compiled), the Python twin, the emulated board over a pty, the real
io_bridge service over a pty, the simulator service over Zenoh. Truth: the invariants themselves —
the driven pattern is never empty without the e-stop bit, and a switch never opens the only
closed sources before the new ones are closed.
"""

from __future__ import annotations

import threading
import time

import serial

from common import bus, keys
from common import messages as m
from services.io_bridge import protocol as proto
from services.io_bridge.calibration import Calibration
from services.sim.emulated_devices import EmulatedArduino, adc_counts_from_power
from tests.conftest import spawn, stop, wait_until

B1, B2, SC, FC = (proto.RELAY_BITS[n] for n in ("battery1", "battery2", "supercap", "fuel_cell"))


def test_interlock_invariants_hold_for_every_state_and_command_in_c_and_python(ccodec):
    for current in range(16):
        for request in range(256):
            nxt, refused = proto.relay_next(current, request)
            assert ccodec(f"RN {current} {request}") == f"{nxt} {int(refused)}", (current, request)
            want = request & proto.RELAY_MASK
            if request & proto.RELAY_ESTOP:
                assert (nxt, refused) == (want, False)  # an e-stop acts at once, even to all open
                continue
            assert nxt != 0 or current == 0  # never darkens a lit bus
            if want == 0:
                assert refused and nxt == current
                continue
            assert not refused and nxt & want == want  # every requested source is closed now
            if current:
                assert nxt & current  # a closed source stays closed until the new ones are
                again, _ = proto.relay_next(nxt, request)
                assert again == want  # … and the second step is the request itself (the break)


def test_python_interlock_breaks_only_after_the_settle_time():
    lock = proto.RelayInterlock(B1)
    assert lock.command(B2, now_ms=1000) and lock.outputs == B1 | B2
    assert not lock.poll(1000 + proto.RELAY_SETTLE_MS - 1) and lock.outputs == B1 | B2
    assert lock.poll(1000 + proto.RELAY_SETTLE_MS) and lock.outputs == B2
    assert not lock.command(0, 2000) and lock.outputs == B2 and lock.refused == 1
    assert lock.command(proto.RELAY_ESTOP, 2001) and lock.outputs == 0


def _frames(port, reader, timeout=1.0):
    out, end = [], time.monotonic() + timeout
    while time.monotonic() < end and not out:
        out += reader.feed(port.read(512))
    return out


def test_emulated_board_refuses_all_open_and_makes_before_it_breaks():
    relays: list[int] = []
    dev = EmulatedArduino(on_relays=relays.append)
    port = serial.serial_for_url(dev.path, 115200, timeout=0.05)
    reader = proto.host_reader()
    adc = [512] * 10 + [0, 0]
    try:
        port.write(proto.encode(proto.HelloReq(1, 5000, 5000, 10), 1))
        assert _frames(port, reader)
        port.write(proto.encode(proto.Relays(0), 2))  # every source open, no e-stop
        port.write(proto.encode(proto.Motor(0, 0, 0), 3))
        assert wait_until(lambda: dev.stats.relay_refused == 1 and dev.stats.motor_cmds == 1, 2)
        assert dev.relays == B1 and relays == []
        assert dev.send_sensors(0, 0, adc)
        (_, s), = _frames(port, reader)
        assert s.relays == B1 and s.faults & proto.F_RELAY_REFUSED  # reported once …
        assert dev.send_sensors(0, 0, adc)
        (_, s), = _frames(port, reader)
        assert not s.faults & proto.F_RELAY_REFUSED  # … then cleared
        port.write(proto.encode(proto.Relays(B2 | FC), 4))  # the only closed source (S1) is not kept
        assert wait_until(lambda: relays == [B1 | B2 | FC, B2 | FC], 2), relays  # make, then break
        port.write(proto.encode(proto.Relays(proto.RELAY_ESTOP), 5))
        assert wait_until(lambda: relays[-1:] == [0], 2) and dev.relays == 0
    finally:
        port.close()
        dev.close()


def _relay_cmd(b1=False, b2=False, sc=False, fc=False, estop=False) -> m.RelayCommand:
    return m.RelayCommand(stamp=0, seq=0, battery1=b1, battery2=b2, supercap=sc, fuel_cell=fc, estop=estop)


def test_io_bridge_over_a_pty_refuses_all_open_and_sends_make_before_break(tmp_path, rendezvous, session):
    relays: list[int] = []
    ard = EmulatedArduino(on_relays=relays.append, symlink=tmp_path / "arduino")
    io = spawn(["-m", "common.cli", "run", "io_bridge", "--rendezvous", rendezvous, "--port", ard.path,
                "--reset-wait", "0"])
    stop_feed = threading.Event()
    adc = adc_counts_from_power(Calibration(), m.PowerSample(
        stamp=1, seq=0, bus_v=24.0, load_a=1.0, battery1=m.SourceReading(voltage=24.3, current=1.0),
        battery2=m.SourceReading(voltage=24.5, current=0.0), supercap=m.SourceReading(voltage=0.0, current=0.0),
        fuel_cell=m.SourceReading(voltage=0.0, current=0.0), motor_left_a=0.0, motor_right_a=0.0))

    def feed() -> None:  # the board's 100 Hz SENSORS, as the firmware streams them
        while not stop_feed.is_set():
            ard.send_sensors(0, 0, adc)
            time.sleep(0.01)

    feeder = threading.Thread(target=feed, daemon=True)
    b = bus.Bus(session, "r1")
    diags: list[m.Diagnostics] = []
    b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="io_bridge")
    try:
        pub = b.publisher(keys.RELAY_CMD)
        assert bus.wait_for_liveliness(session, keys.health_token("r1", "io_bridge"), 30)
        assert wait_until(lambda: ard.streaming, 10), "io_bridge never completed the handshake"
        feeder.start()
        pub.put(_relay_cmd())  # all open, no e-stop: refused by the host before it reaches the wire
        assert wait_until(lambda: any(d.counters.get("relay_refused", 0) >= 1 for d in diags), 10)
        assert relays == [] and ard.stats.relay_cmds == 0 and ard.relays == B1
        pub.put(_relay_cmd(b2=True))  # battery1 → battery2
        assert wait_until(lambda: relays[-1:] == [B2], 5), relays
        assert relays == [B1 | B2, B2]  # the make reached the board before the break
        pub.put(_relay_cmd(estop=True))
        assert wait_until(lambda: relays[-1:] == [0], 5) and ard.relays == 0
        assert io.poll() is None
    finally:
        stop_feed.set()
        b.close()
        stop(io)
        ard.close()


def test_simulator_refuses_all_open_and_makes_before_it_breaks(rendezvous, session):
    sim = spawn(["-m", "common.cli", "run", "sim", "--rendezvous", rendezvous, "--robot", "ri", "--speed", "1.0",
                 "--no-wait-motion", "--sources", "battery"])
    b = bus.Bus(session, "ri")
    states: list[tuple[bool, bool, bool, bool]] = []
    lock = threading.Lock()

    def on_relays(msg: m.RelayState, _k) -> None:
        with lock:
            states.append((msg.battery1, msg.battery2, msg.supercap, msg.fuel_cell))

    b.subscribe(keys.RELAYS, on_relays)
    diags: list[m.Diagnostics] = []
    b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="sim")
    try:
        pub = b.publisher(keys.RELAY_CMD)
        assert bus.wait_for_liveliness(session, keys.health_token("ri", "sim"), 60)
        assert wait_until(lambda: len(states) >= 2, 20)
        pub.put(_relay_cmd(b1=True))
        assert wait_until(lambda: states[-1] == (True, False, False, False), 10)
        pub.put(_relay_cmd())  # all open, no e-stop
        assert wait_until(lambda: any(d.counters.get("relay_refused", 0) >= 1 for d in diags), 10)
        with lock:
            assert all(any(s) for s in states)  # the simulated bus never lost every source
        pub.put(_relay_cmd(b2=True))
        assert wait_until(lambda: states[-1] == (False, True, False, False), 10)
        with lock:
            seen = list(dict.fromkeys(states))
        assert seen.index((True, True, False, False)) < seen.index((False, True, False, False))
        assert all(any(s) for s in states)
        pub.put(_relay_cmd(estop=True))
        assert wait_until(lambda: states[-1] == (False, False, False, False), 10)
        assert sim.poll() is None
    finally:
        b.close()
        stop(sim)
