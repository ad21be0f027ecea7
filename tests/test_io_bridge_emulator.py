"""The emulated Arduino alone on a real pty, driven by hand-made host frames: handshake,
commands, the firmware's watchdog and link timeout, over-current cut-off, and ADC counts."""

from __future__ import annotations

import time

import pytest
import serial

from services.io_bridge import protocol as proto
from services.io_bridge.calibration import Calibration
from services.sim.emulated_devices import EmulatedArduino, adc_counts_from_power
from tests.conftest import wait_until


@pytest.fixture
def board():
    motors: list[tuple] = []
    relays: list[int] = []
    dev = EmulatedArduino(on_motor=lambda *a: motors.append(a), on_relays=relays.append)
    port = serial.serial_for_url(dev.path, 115200, timeout=0.05)
    yield dev, port, motors, relays
    port.close()
    dev.close()


def read_frames(port, reader, timeout=0.5):
    out = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        out += reader.feed(port.read(512))
        if out:
            break
    return out


def test_handshake_commands_watchdog_and_link_timeout(board):
    dev, port, motors, relays = board
    reader = proto.host_reader()
    adc = [512] * 10 + [0, 0]
    assert dev.send_sensors(0, 0, adc) is False                   # no session yet
    port.write(proto.encode(proto.Motor(5000, 5000, 0), 0))       # ignored before the handshake
    port.write(proto.encode(proto.HelloReq(1, 150, 600, 10), 1))
    (seq, hello), = read_frames(port, reader)
    assert hello == proto.Hello(1, 1, 0, 0, 12, 150, 600, 10)
    assert dev.streaming and motors[-1] == (0.0, 1, 0.0, 1)
    port.write(proto.encode(proto.Motor(2500, 10000, proto.DIR_LEFT_REVERSE), 7))
    port.write(proto.encode(proto.Relays(0b1010), 8))
    # S1 was the only closed source: make (S1 kept, S2 + S4 closed), then break after the settle time
    assert wait_until(lambda: relays == [0b1011, 0b1010], 2)
    assert motors[-1] == (0.25, -1, 1.0, 1)
    assert dev.send_sensors(10, -10, adc)
    (_, s), = read_frames(port, reader)
    assert (s.enc_left, s.enc_right, s.relays, s.cmd_seq) == (10, -10, 0b1010, 7)
    assert s.faults & proto.F_BOOT
    # Watchdog (150 ms asked in HELLO_REQ): both motors to zero, flag set until the next MOTOR.
    assert wait_until(lambda: motors[-1][0] == 0.0 and motors[-1][2] == 0.0, 1.0)
    assert dev.watchdog_tripped and dev.stats.watchdog_trips == 1
    port.write(proto.encode(proto.Heartbeat(0x1234), 9))
    (_, ack), = read_frames(port, reader)
    assert isinstance(ack, proto.HeartbeatAck) and ack.nonce == 0x1234
    # Link timeout (600 ms without any host frame): streaming stops.
    assert wait_until(lambda: not dev.streaming, 2.0)
    assert dev.send_sensors(0, 0, adc) is False


def test_corrupted_host_frames_counted_and_overcurrent_cut(board):
    dev, port, motors, _relays = board
    reader = proto.host_reader()
    port.write(proto.encode(proto.HelloReq(1, 200, 1000, 10), 0))
    read_frames(port, reader)
    bad = bytearray(proto.encode(proto.Motor(9000, 9000, 0), 1))
    bad[2] ^= 0x10
    port.write(bytes(bad) + proto.encode(proto.Motor(4000, 4000, 0), 2))
    assert wait_until(lambda: motors and motors[-1] == (0.4, 1, 0.4, 1), 2)
    cal = Calibration()
    adc = [512] * 12
    adc[10] = 458                    # 458 counts = 2.236 V = 30.0 A on the MegaMoto sense: above the surge limit
    adc[11] = 457
    dev.send_sensors(0, 0, adc, t_ms=5)
    (_, s), = read_frames(port, reader)
    assert s.rx_bad == 1 and s.faults & proto.F_RX_ERROR
    assert s.faults & proto.F_OVERCURRENT_L and not s.faults & proto.F_OVERCURRENT_R
    assert motors[-1] == (0.0, 1, 0.4, 1)
    # ADC helper: what io_bridge's calibration reads back.
    from common.messages import PowerSample, SourceReading
    z = SourceReading(voltage=0.0, current=0.0)
    counts = adc_counts_from_power(cal, PowerSample(stamp=1, seq=0, bus_v=24.0, load_a=0.0, battery1=z, battery2=z,
                                                    supercap=z, fuel_cell=z, motor_left_a=0.0, motor_right_a=0.0))
    assert counts[8] == round(24.0 / 6.6 * 1024 / 5) and counts[1] == 512 and counts[10] == 0


def test_simulated_time_watchdog_is_deterministic(board):
    dev, port, motors, _relays = board
    reader = proto.host_reader()
    port.write(proto.encode(proto.HelloReq(1, 200, 1000, 10), 0))
    read_frames(port, reader)
    adc = [512] * 10 + [0, 0]
    dev.send_sensors(0, 0, adc, t_ms=0)
    port.write(proto.encode(proto.Motor(5000, 5000, 0), 1))
    assert wait_until(lambda: motors[-1] == (0.5, 1, 0.5, 1), 2)
    time.sleep(0.3)                  # wall time passes, device time does not: no trip
    assert motors[-1] == (0.5, 1, 0.5, 1)
    for k in range(1, 20):
        dev.send_sensors(0, 0, adc, t_ms=10 * k)
    assert motors[-1] == (0.5, 1, 0.5, 1)    # 190 ms of device time: still fresh
    for k in range(20, 25):
        dev.send_sensors(0, 0, adc, t_ms=10 * k)
    assert motors[-1] == (0.0, 1, 0.0, 1)    # > 200 ms of device time without MOTOR


def test_firmware_watchdog_trips_after_the_timeout_latches_and_is_fed_by_a_command():
    from services.sim.emulated_devices import FirmwareWatchdog

    wd = FirmwareWatchdog(200)
    wd.feed(1000)
    assert not wd.check(1200, moving=True)          # exactly 200 ms: the firmware's test is '>'
    assert wd.check(1201, moving=True) and wd.expired
    assert not wd.check(1500, moving=True)          # latched: trips once per outage
    wd.feed(1600)
    assert not wd.expired and not wd.check(1700, moving=True)
    assert not wd.check(1801, moving=False) and wd.expired  # expired with the motors already stopped
