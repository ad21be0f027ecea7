"""Emulated Arduino and MIDG II on real pseudo-terminals ↔ the real io_bridge and gps services
(separate processes) over a loopback Zenoh session."""

from __future__ import annotations

import math
import threading
import time

import pymap3d
import pytest

from common import bus, keys
from common import messages as m
from services.io_bridge import protocol as proto
from services.io_bridge.calibration import Calibration, encoder_counts
from services.sim.emulated_devices import EmulatedArduino, EmulatedMidg, adc_counts_from_power
from tests.conftest import spawn, stop, wait_matched, wait_until


def _power(bus_v: float, b1_i: float, fc_i: float) -> m.PowerSample:
    z = m.SourceReading(voltage=0.0, current=0.0)
    return m.PowerSample(stamp=1, seq=0, bus_v=bus_v, load_a=b1_i + fc_i,
                         battery1=m.SourceReading(voltage=bus_v + 0.3, current=b1_i), battery2=z, supercap=z,
                         fuel_cell=m.SourceReading(voltage=bus_v + 0.5, current=fc_i), motor_left_a=2.0,
                         motor_right_a=1.0)


class Collector:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: dict[str, list] = {}

    def __call__(self, msg, _key):
        with self.lock:
            self.items.setdefault(type(msg).__name__, []).append(msg)

    def get(self, name: str) -> list:
        with self.lock:
            return list(self.items.get(name, []))


@pytest.fixture
def devices(tmp_path):
    motors: list[tuple] = []
    relays: list[int] = []
    ard = EmulatedArduino(on_motor=lambda *a: motors.append(a), on_relays=relays.append,
                          symlink=tmp_path / "arduino")
    gps = EmulatedMidg(symlink=tmp_path / "midg")
    yield ard, gps, motors, relays
    ard.close()
    gps.close()


def test_services_against_emulated_devices(devices, rendezvous, session):
    ard, midg_dev, motors, relays = devices
    io = spawn(["-m", "common.cli", "run", "io_bridge", "--rendezvous", rendezvous, "--port", ard.path,
                "--reset-wait", "0", "--set", "io_bridge.heartbeat_period_s=0.05"])
    gp = spawn(["-m", "common.cli", "run", "gps", "--rendezvous", rendezvous, "--port", midg_dev.path,
                "--origin", "25.31,55.49,0"])
    try:
        b = bus.Bus(session, "r1")
        got = Collector()
        for topic in (keys.WHEELS, keys.POWER, keys.RELAYS, keys.GPS_FIX, keys.GPS_ENU, keys.GPS_HEADING):
            b.subscribe(topic, got)
        cmd_pub = b.publisher(keys.MOTOR_CMD)
        relay_pub = b.publisher(keys.RELAY_CMD)
        assert bus.wait_for_liveliness(session, keys.health_token("r1", "io_bridge"), 20)
        assert bus.wait_for_liveliness(session, keys.health_token("r1", "gps"), 20)
        assert wait_until(lambda: ard.streaming, 10), "io_bridge never completed the handshake"

        deadline = time.monotonic() + 10
        while not got.get("EnuPosition") and time.monotonic() < deadline:   # gps has its port open
            midg_dev.send_nav_pv(0, 25.3101, 55.4902, 12.0, fmt="ECEF")
            time.sleep(0.02)
        cal = Calibration()
        sample = _power(24.0, 3.0, 5.0)
        adc = adc_counts_from_power(cal, sample)
        # Wheels turning at 10 rad/s (left) and -5 rad/s (right), one frame per 10 ms of device time.
        t0 = 1000
        for k in range(60):
            enc = encoder_counts(cal.encoders, 10.0 * 0.01 * k, -5.0 * 0.01 * k)
            ard.send_sensors(*enc, adc, t_ms=t0 + 10 * k)
            if k % 2 == 0:
                midg_dev.send_status(k * 10, mode=7)
                midg_dev.send_nav_pv(k * 10, 25.3101, 55.4902, 12.0, fmt="ECEF")
                midg_dev.send_nav_sensor(k * 10, yaw_deg=30.0)
            time.sleep(0.004)
        assert wait_until(lambda: len(got.get("WheelSpeeds")) >= 50, 10), len(got.get("WheelSpeeds"))
        w = got.get("WheelSpeeds")[-1]
        # Independent truth: 10 rad/s ⇒ 4096·10/(2π)·0.01 ≈ 65.2 counts per 10 ms.
        assert w.dt_s == pytest.approx(0.01)
        assert w.left_rad_s == pytest.approx(10.0, abs=2 * math.pi / 4096 / 0.01)
        assert w.right_rad_s == pytest.approx(-5.0, abs=2 * math.pi / 4096 / 0.01)
        p = got.get("PowerSample")[-1]
        lsb_v = 5.0 / 1024 * 6.6           # one ADC count through the 56k/10k divider
        lsb_a = 5.0 / 1024 * 20 / 0.625    # one ADC count of the HXS at I_PN 20 A
        assert p.bus_v == pytest.approx(24.0, abs=lsb_v)
        assert p.battery1.current == pytest.approx(3.0, abs=lsb_a)
        assert p.fuel_cell.current == pytest.approx(5.0, abs=lsb_a)
        assert p.fuel_cell.voltage == pytest.approx(24.5, abs=lsb_v)
        assert p.motor_left_a == pytest.approx(2.0, abs=5.0 / 1024 / 0.0745)
        r = got.get("RelayState")[-1]
        assert (r.battery1, r.battery2, r.supercap, r.fuel_cell) == (True, False, False, False)  # power-on default

        # GPS: ECEF-format NAV_PV → LLA → ENU, checked against pymap3d.
        assert wait_until(lambda: len(got.get("EnuPosition")) >= 20, 10)
        enu = got.get("EnuPosition")[-1]
        e, n, u = pymap3d.geodetic2enu(25.3101, 55.4902, 12.0, 25.31, 55.49, 0.0)
        assert math.dist((enu.e_m, enu.n_m, enu.u_m), (e, n, u)) < 0.02   # cm quantisation of ECEF
        fix = got.get("GpsFix")[-1]
        assert fix.source == "NAV_PV" and fix.valid
        assert fix.lat_deg == pytest.approx(25.3101, abs=1e-6)
        hdg = got.get("Heading")[-1]
        assert hdg.valid and hdg.yaw_rad == pytest.approx(math.radians(60.0), abs=1e-4)  # 30° CW of N = 60° CCW of E

        # Commands: volts → duty over the measured bus; relays by name.
        motors.clear()
        cmd_pub.put(m.MotorCommand(stamp=1, seq=0, left_v=12.0, right_v=-6.0))
        relay_pub.put(m.RelayCommand(stamp=1, seq=0, battery1=True, battery2=False, supercap=True, fuel_cell=True,
                                     reason="test"))
        assert wait_until(lambda: any(d[0] > 0 for d in motors), 5), motors
        duty_l, dir_l, duty_r, dir_r = next(d for d in motors if d[0] > 0)
        bus_meas = p.bus_v
        assert duty_l == pytest.approx(12.0 / bus_meas, abs=1e-4) and dir_l == 1
        assert duty_r == pytest.approx(6.0 / bus_meas, abs=1e-4) and dir_r == -1
        assert wait_until(lambda: relays and relays[-1] == 0b1101, 5), relays
        # Watchdog: no further command ⇒ the motors go to zero within 200 ms (+ margin), on both sides.
        assert wait_until(lambda: motors[-1][0] == 0.0 and motors[-1][2] == 0.0, 2.0), motors[-1]
        assert ard.stats.heartbeats > 0
    finally:
        stop(io)
        stop(gp)


def test_io_bridge_reconnects_after_unplug(devices, rendezvous, session):
    ard, _gps, _motors, relays = devices
    io = spawn(["-m", "common.cli", "run", "io_bridge", "--rendezvous", rendezvous, "--port", ard.path,
                "--reset-wait", "0", "--set", "io_bridge.reopen_period_s=0.1"])
    try:
        b = bus.Bus(session, "r1")
        got = Collector()
        b.subscribe(keys.WHEELS, got)
        events: list[m.Event] = []
        b.subscribe(keys.EVENTS, lambda msg, _k: events.append(msg), service="io_bridge")
        relay_pub = b.publisher(keys.RELAY_CMD)
        # its relay subscriber is declared before its token: once the token is here, a command reaches it
        assert bus.wait_for_liveliness(session, keys.health_token("r1", "io_bridge"), 20)
        assert wait_until(lambda: ard.streaming, 20)
        assert wait_matched(session, relay_pub.key), "io_bridge's subscription never reached us"
        relay_pub.put(m.RelayCommand(stamp=1, seq=0, battery1=False, battery2=True, supercap=False,
                                     fuel_cell=False))
        assert wait_until(lambda: ard.relays == proto.RELAY_BITS["battery2"], 5)
        adc = [512] * proto.N_ADC
        adc[10] = adc[11] = 0
        for k in range(20):
            ard.send_sensors(k, k, adc)
            time.sleep(0.01)
        assert wait_until(lambda: len(got.get("WheelSpeeds")) >= 15, 5)
        losses = lambda: sum(e.kind == "port" and e.text.startswith("lost") for e in events)  # noqa: E731
        n_lost = losses()
        ard.unplug()
        assert wait_until(lambda: losses() > n_lost, 10), events  # the host saw the cable go
        ard.replug()     # the board reboots: relays back to the power-on default, no session
        assert ard.relays == 0x01 and not ard.streaming
        assert wait_until(lambda: ard.streaming, 10), "no new handshake after replug"
        # The host re-applies the relay pattern it was asked for.
        assert wait_until(lambda: ard.relays == proto.RELAY_BITS["battery2"], 5)
        before = len(got.get("WheelSpeeds"))
        for k in range(20):
            ard.send_sensors(100 + k, 100 + k, adc)
            time.sleep(0.01)
        assert wait_until(lambda: len(got.get("WheelSpeeds")) >= before + 15, 5)
    finally:
        stop(io)
