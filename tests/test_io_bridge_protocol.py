"""io_bridge link codec and host logic: bad input never escapes, units against independent truth."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from common.messages import MotorCommand, PowerSample, RelayCommand, WheelSpeeds
from services.io_bridge import bridge
from services.io_bridge import calibration as cal
from services.io_bridge import protocol as proto
from services.io_bridge.bridge import Bridge
from services.io_bridge.config import IoBridgeConfig

adc12 = st.lists(st.integers(0, 1023), min_size=12, max_size=12).map(tuple)
sensors = st.builds(proto.Sensors, st.integers(0, 2**32 - 1), st.integers(-2**31, 2**31 - 1),
                    st.integers(-2**31, 2**31 - 1), adc12, st.integers(0, 255), st.integers(0, 0xFFFF),
                    st.integers(0, 255), st.integers(0, 0xFFFF))
device_msgs = st.one_of(
    sensors,
    st.builds(proto.Hello, st.integers(0, 255), st.integers(0, 255), st.integers(0, 255), st.integers(0, 255),
              st.integers(0, 255), st.integers(0, 0xFFFF), st.integers(0, 0xFFFF), st.integers(0, 255)),
    st.builds(proto.HeartbeatAck, st.integers(0, 0xFFFF), st.integers(0, 2**32 - 1)))
framed = st.lists(st.tuples(device_msgs, st.integers(0, 255)), min_size=1, max_size=8)


def wire(msgs) -> bytes:
    return b"".join(proto.encode(m, s) for m, s in msgs)


@settings(max_examples=150, deadline=None)
@given(framed)
def test_round_trip_in_random_chunks(msgs):
    data = wire(msgs)
    r = proto.host_reader()
    rng = random.Random(len(data))
    got = []
    i = 0
    while i < len(data):
        n = rng.randint(1, 20)
        got += r.feed(data[i:i + n])
        i += n
    assert got == [(s & 0xFF, m) for m, s in msgs]
    assert r.stats.rejected == 0


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=600), framed)
def test_garbage_then_frames_all_recovered(garbage, msgs):
    r = proto.host_reader()
    r.feed(garbage)
    assert r.feed(wire(msgs)) == [(s, m) for m, s in msgs]


@settings(max_examples=60, deadline=None)
@given(framed, st.data())
def test_truncation_at_every_offset(msgs, data):
    first = wire(msgs[:1])
    rest = wire(msgs[1:] + [(proto.HeartbeatAck(7, 7), 9)])
    for cut in range(len(first)):
        r = proto.host_reader()
        got = r.feed(first[:cut] + rest)
        assert got[-1] == (9, proto.HeartbeatAck(7, 7))
        assert [x for x in got if x != (9, proto.HeartbeatAck(7, 7))] == [(s, m) for m, s in msgs[1:]]


@settings(max_examples=100, deadline=None)
@given(sensors, st.integers(0, 46 * 8 - 1))
def test_bit_flip_rejected_and_next_frame_kept(msg, bit):
    f = bytearray(proto.encode(msg, 1))
    i, b = divmod(bit, 8)
    i %= len(f) - 1          # not the delimiter
    f[i] ^= 1 << b
    nxt = proto.encode(proto.HeartbeatAck(1, 2), 2)
    r = proto.host_reader()
    got = r.feed(bytes(f) + nxt)
    assert got[-1] == (2, proto.HeartbeatAck(1, 2))
    # CRC-16 detects every single-bit error; a flip that makes a 0x00 splits the frame in two bad halves.
    assert (1, msg) not in got
    assert r.stats.rejected >= 1


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2000), st.integers(1, 50), framed)
def test_oversize_runs_and_delimiter_bursts(n_long, n_zeros, msgs):
    r = proto.host_reader()
    data = bytes([0x41]) * n_long + b"\x00" * n_zeros + wire(msgs) + b"\x00" * n_zeros + wire(msgs)
    got = r.feed(data)
    assert got == [(s, m) for m, s in msgs] * 2
    assert r.stats.oversize == (1 if n_long > proto.MAX_FRAME + 2 else 0)


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_raise(data):
    for reader in (proto.host_reader(), proto.device_reader(), proto.FrameReader()):
        for seq, msg in reader.feed(data):
            assert 0 <= seq <= 255 and type(msg) in proto.TYPE_OF


def test_direction_filter():
    host_frame = proto.encode(proto.Motor(1, 2, 0), 0)
    assert proto.host_reader().feed(host_frame) == []
    assert proto.device_reader().feed(host_frame) == [(0, proto.Motor(1, 2, 0))]


# --- calibration: the transfer functions of docs/models.md, written out independently ------------

def test_hall_sensor_transfer_function():
    c = cal.Calibration()
    # HXS 20-NP at I_PN = 20 A: 10 A → 2.5 + 0.625·10/20 = 2.8125 V → 2.8125·1024/5 = 576 counts.
    counts = cal.adc_from_physical(c, {"battery1_i": 10.0})
    assert counts[1] == 576
    assert cal.physical_from_adc(c, counts)["battery1_i"] == pytest.approx(10.0)
    # Zero current reads mid-scale (2.5 V = 512 counts).
    assert cal.adc_from_physical(c, {})[1] == 512


def test_megamoto_and_divider_transfer_functions():
    c = cal.Calibration()
    counts = cal.adc_from_physical(c, {"motor_left_i": 13.0, "bus_v": 24.0})
    assert counts[10] == round(13.0 * 0.0745 * 1024 / 5)          # Table 3: 0.0745 V/A
    assert counts[8] == round(24.0 * 10 / 66 * 1024 / 5)           # 56 kΩ / 10 kΩ divider
    phys = cal.physical_from_adc(c, counts)
    assert phys["bus_v"] == pytest.approx(24.0, abs=5 / 1024 * 6.6 / 2)
    # Regenerative (negative) motor current reads as its magnitude: the sense cannot tell direction.
    assert cal.adc_from_physical(c, {"motor_left_i": -13.0})[10] == counts[10]
    # Beyond range the converter saturates.
    assert cal.adc_from_physical(c, {"bus_v": 60.0})[8] == 1023


@settings(max_examples=100, deadline=None)
@given(st.floats(-40, 40), st.floats(0, 32))
def test_round_trip_within_one_count(i, v):
    c = cal.Calibration()
    phys = cal.physical_from_adc(c, cal.adc_from_physical(c, {"fuel_cell_i": i, "fuel_cell_v": v}))
    assert phys["fuel_cell_i"] == pytest.approx(i, abs=0.5 * 5 / 1024 * 20 / 0.625 + 1e-9)
    assert phys["fuel_cell_v"] == pytest.approx(v, abs=0.5 * 5 / 1024 * 6.6 + 1e-9)


@settings(max_examples=100, deadline=None)
@given(adc12)
def test_compiled_channels_equal_the_transfer_functions(adc):
    c = cal.Calibration()
    assert cal.compile_channels(c).apply(adc) == pytest.approx(
        [cal.physical_from_adc(c, adc)[n] for n in cal.CHANNEL_NAMES], abs=1e-9)


def test_robot_toml_sections_validate():
    from common import config
    from tests.conftest import ROOT

    rc = config.load(ROOT / "deploy" / "robot.toml")
    assert rc.section("io_bridge", IoBridgeConfig).calibration == cal.Calibration()
    with pytest.raises(config.ConfigError, match="io_bridge.calibration.channels.bus_v"):
        config.validate_section({"calibration": {"channels": {"bus_v": {"kind": "hall", "adc": 99}}}},
                                IoBridgeConfig, "robot.toml", "io_bridge")


def test_encoder_counts_to_rad_s():
    enc = cal.Encoders()
    # One wheel revolution in one second = 4096 counts = 2π rad/s (1024 P/R × 4, thesis Table 1).
    assert cal.wheel_speeds(enc, 4096, -2048, 1.0) == pytest.approx((2 * math.pi, -math.pi))
    # Across the I4 wrap.
    assert cal.counts_delta(-2**31 + 5, 2**31 - 5) == 10
    inv = cal.Encoders(invert_left=True, gear_ratio=2.0)
    assert cal.wheel_speeds(inv, 4096, 0, 1.0)[0] == pytest.approx(-math.pi)


# --- bridge state machine ------------------------------------------------------------------

def _ready(cfg: IoBridgeConfig | None = None) -> Bridge:
    b = Bridge(cfg or IoBridgeConfig())
    frames = b.on_open(0.0)
    assert proto.device_reader().feed(frames[0]) == [(0, proto.HelloReq(1, 200, 1000, 10))]
    b.on_frame(0, proto.Hello(1, 1, 0, 0, 12, 200, 1000, 10), 0.01, 1)
    assert b.state == "ready"
    return b


def _motor(frames: list[bytes]) -> proto.Motor:
    (_, m), = proto.device_reader().feed(frames[-1])
    assert isinstance(m, proto.Motor)
    return m


def test_duty_from_measured_bus_and_direction():
    b = _ready()
    adc = cal.adc_from_physical(b.cfg.calibration, {"bus_v": 20.0})
    b.on_frame(0, proto.Sensors(0, 0, 0, tuple(adc), 1, 0, 0, 0), 0.02, 1)
    bus = cal.physical_from_adc(b.cfg.calibration, adc)["bus_v"]
    m = _motor(b.motor_command(MotorCommand(stamp=1, seq=0, left_v=10.0, right_v=-30.0), 0.03))
    assert m.duty_left == round(10.0 / bus * 10000)
    assert m.duty_right == 10000                            # clamped to 100 %
    assert (m.left_reverse, m.right_reverse) == (False, True)
    m = _motor(b.motor_command(MotorCommand(stamp=1, seq=0, left_v=10.0, right_v=5.0, enable=False), 0.04))
    assert (m.duty_left, m.duty_right) == (0, 0)


def test_nominal_bus_when_unmeasured():
    b = _ready()
    m = _motor(b.motor_command(MotorCommand(stamp=1, seq=0, left_v=12.0, right_v=0.0), 0.0))
    assert m.duty_left == 5000                              # 12 V of the nominal 24 V


def test_host_watchdog_zeroes_both_motors_once():
    b = _ready()
    b.motor_command(MotorCommand(stamp=1, seq=0, left_v=12.0, right_v=12.0), 1.0)
    assert b.watchdog(1.19) == []                           # 190 ms: still fresh
    out = b.watchdog(1.21)
    assert _motor(out) == proto.Motor(0, 0, 0)
    assert b.watchdog(1.3) == []                            # once, not every tick
    assert b.counters.host_watchdog == 1


def test_next_due_names_each_duty_at_its_time():
    """The service sleeps until next_due_s: a bridge ticked only then (1 ms past) still retries the
    handshake, sends heartbeats, trips the host watchdog and notices silent sensors on time."""
    cfg = IoBridgeConfig()
    b = Bridge(cfg)
    assert b.next_due_s() == math.inf                       # no port: nothing to do
    b.on_open(0.0)
    assert b.next_due_s() == pytest.approx(cfg.handshake_retry_s)
    b.on_frame(0, proto.Hello(1, 1, 0, 0, 12, 200, 1000, 10), 0.01, 1)
    assert b.next_due_s() == pytest.approx(0.01 + cfg.heartbeat_period_s)   # heartbeat before the 0.5 s timeout
    adc = tuple([512] * 12)
    b.motor_command(MotorCommand(stamp=1, seq=0, left_v=12.0, right_v=12.0), 0.15)
    b.on_frame(1, proto.Sensors(1000, 0, 0, adc, 1, 0, 0, 0), 0.15, 2)
    t, sent = 0.15, []
    while b.state == "ready" and t < 2.0:                   # commands and frames stop at 0.15 s
        t = b.next_due_s() + 0.001
        sent += [m for f in b.tick(t) for _, m in proto.device_reader().feed(f)]
    beats = [m for m in sent if isinstance(m, proto.Heartbeat)]
    assert len(beats) == 3                                  # at 0.21, 0.41, 0.61 s
    assert sent.index(proto.Motor(0, 0, 0)) == 1            # the watchdog at 0.351 s, after the first beat
    assert b.counters.host_watchdog == 1
    assert b.state == "handshaking" and t == pytest.approx(0.15 + cfg.sensor_timeout_s + 0.001)
    assert isinstance(sent[-1], proto.HelloReq)


def test_sensor_frames_give_wheels_power_relays():
    b = _ready()
    enc = b.cfg.calibration.encoders
    adc = tuple(cal.adc_from_physical(b.cfg.calibration, {"battery1_v": 24.0, "battery1_i": 5.0}))
    _, first = b.on_frame(0, proto.Sensors(1000, 0, 0, adc, 0b0101, 0, 0, 0), 0.02, 5)
    assert first.wheels is None                             # no delta yet
    assert first.relays.battery1 and first.relays.supercap and not first.relays.battery2
    power = first.power_sample()                            # the values of a valid sample
    assert power.battery1.voltage == pytest.approx(24.0, abs=0.02)
    assert power.battery1.current == pytest.approx(5.0, abs=0.1)
    d = round(10.0 * enc.counts_per_rev / (2 * math.pi) * 0.01)   # 10 rad/s for 10 ms
    _, out = b.on_frame(2, proto.Sensors(1010, d, -d, adc, 0b0101, 0, 0, 0), 0.03, 6)
    wheels = out.wheel_speeds()
    assert wheels.dt_s == pytest.approx(0.01) and wheels.stamp == 6
    assert wheels.left_rad_s == pytest.approx(10.0, rel=0.01)
    assert wheels.right_rad_s == pytest.approx(-10.0, rel=0.01)
    assert (wheels.left_counts, wheels.right_counts) == (d, -d)
    assert b.counters.lost_frames == 1                      # seq 1 missing
    assert out.relays is None                               # unchanged and < 100 ms later


def test_relays_resent_on_new_session_and_handshake_retry():
    b = Bridge(IoBridgeConfig())
    assert b.relay_command(RelayCommand(stamp=1, seq=0, battery1=False, battery2=True, supercap=True,
                                        fuel_cell=False)) == []
    b.on_open(0.0)
    assert b.tick(0.1) == []
    retry = b.tick(0.3)
    assert isinstance(proto.device_reader().feed(retry[0])[0][1], proto.HelloReq)
    out, _ = b.on_frame(0, proto.Hello(1, 1, 0, 0, 12, 200, 1000, 10), 0.35, 1)
    msgs = [m for f in out for _, m in proto.device_reader().feed(f)]
    assert proto.Relays(0b0110) in msgs and proto.Motor(0, 0, 0) in msgs


def test_incompatible_firmware_and_sensor_timeout():
    b = Bridge(IoBridgeConfig())
    b.on_open(0.0)
    b.on_frame(0, proto.Hello(2, 9, 0, 0, 12, 200, 1000, 10), 0.1, 1)
    assert b.state == "incompatible" and "protocol 2" in b.last_error
    b = _ready()
    b.tick(0.2)
    assert b.state == "ready"
    out = b.tick(0.6)                                       # 0.5 s without SENSORS
    assert b.state == "handshaking" and isinstance(proto.device_reader().feed(out[0])[0][1], proto.HelloReq)


def test_sim_steps_from_device_time():
    b = _ready(IoBridgeConfig(sim_steps=True))
    adc = tuple([512] * 12)
    b.on_frame(0, proto.Sensors(1230, 0, 0, adc, 1, 0, 0, 0), 0.0, 1)
    _, out = b.on_frame(1, proto.Sensors(1240, 5, 5, adc, 1, 0, 0, 0), 0.01, 2)
    assert out.wheel_speeds().step == 124
    assert _ready().cfg.sim_steps is False


def _cal_with_divider(r_top: float) -> cal.Calibration:
    channels = cal.Channels(bus_v=cal.Divider(adc=8, r_top=r_top))
    return cal.Calibration(channels=channels)


def test_power_is_checked_per_frame_unless_the_calibration_keeps_every_reading_in_range():
    # Default wiring: 10-bit counts map into the schema's bounds (a 56k/10k divider reads at most 33 V).
    assert bridge.power_always_valid(cal.compile_channels(cal.Calibration()))
    # A 230 kΩ top resistor reads up to 120 V at 1023 counts: beyond the schema's ±100 V.
    wide = _cal_with_divider(230_000.0)
    assert not bridge.power_always_valid(cal.compile_channels(wide))
    b = _ready(IoBridgeConfig(calibration=wide))
    low = [512] * 12
    high = list(low)
    high[8] = 1023
    _, ok = b.on_frame(0, proto.Sensors(1000, 0, 0, tuple(low), 1, 0, 0, 0), 0.02, 5)
    _, bad = b.on_frame(1, proto.Sensors(1010, 0, 0, tuple(high), 1, 0, 0, 0), 0.03, 6)
    assert ok.power is not None and ok.power_sample().bus_v == pytest.approx(60.0, abs=0.01)
    assert bad.power is None and b.counters.implausible == 1
    # A proven calibration still checks counts a 10-bit converter cannot give (a corrupted frame with a good CRC).
    b = _ready()
    _, odd = b.on_frame(0, proto.Sensors(1000, 0, 0, tuple([512] * 11 + [65535]), 1, 0, 0, 0), 0.02, 5)
    assert odd.power is None and b.counters.implausible == 1


def test_power_values_are_the_calibrated_readings_of_every_field_for_any_reading():
    rng = random.Random(3)
    b = _ready()
    c = b.cfg.calibration
    for k in range(300):
        adc = tuple(rng.randrange(0, 1024) for _ in range(12))
        _, out = b.on_frame(k & 0xFF, proto.Sensors(1000 + 10 * k, 0, 0, adc, 1, 0, 0, 0), 0.02 + 0.01 * k, 5 + k)
        want = cal.physical_from_adc(c, adc)          # the transfer functions one by one, by channel name
        sent = PowerSample.model_validate_json(bridge.POWER.encode((5 + k, k, *out.power)))   # what goes out
        assert sent == out.power_sample(k)
        assert (sent.stamp, sent.seq) == (5 + k, k)
        got = {"battery1_v": sent.battery1.voltage, "battery1_i": sent.battery1.current,
               "battery2_v": sent.battery2.voltage, "battery2_i": sent.battery2.current,
               "supercap_v": sent.supercap.voltage, "supercap_i": sent.supercap.current,
               "fuel_cell_v": sent.fuel_cell.voltage, "fuel_cell_i": sent.fuel_cell.current, "bus_v": sent.bus_v,
               "load_i": sent.load_a, "motor_left_i": sent.motor_left_a, "motor_right_i": sent.motor_right_a}
        assert got == pytest.approx(want, abs=1e-9)


def test_wheel_samples_leave_the_schema_bounds_exactly_as_validation_would():
    b = _ready()
    k = cal.wheel_counts_per_rad(b.cfg.calibration.encoders) * 0.01   # counts per rad/s over 10 ms
    adc = tuple([512] * 12)
    t, enc, seq, checked = 1000, 0, 0, 0
    b.on_frame(seq, proto.Sensors(t, enc, 0, adc, 1, 0, 0, 0), 0.02, 1)
    for d in [*range(round(1000 * k) - 20, round(1000 * k) + 20), 999_999, 1_000_001, -2**31, 2**31 - 1]:
        t, seq = t + 10, seq + 1
        enc = (enc + d + 2**31) % 2**32 - 2**31
        before = b.counters.implausible
        _, out = b.on_frame(seq & 0xFF, proto.Sensors(t, enc, enc, adc, 1, 0, 0, 0), 0.02 + seq * 0.01, 1 + seq)
        try:
            WheelSpeeds(stamp=1, seq=0, left_rad_s=d / k, right_rad_s=d / k, left_counts=d, right_counts=d,
                        dt_s=0.01)
            valid = True
        except ValidationError:
            valid = False
        assert (out.wheels is not None) == valid, d
        assert b.counters.implausible == before + (not valid)
        checked += valid
    assert 0 < checked < 44
    t, seq, enc = t + 10, seq + 1, enc + 10
    _, out = b.on_frame(seq & 0xFF, proto.Sensors(t, enc, enc, adc, 1, 0, 0, 0), 0.02 + seq * 0.01, 1 + seq)
    assert out.wheels is not None and out.wheel_speeds().left_counts == 10


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0xFFFF), st.integers(0, 0xFFFF), st.integers(0, 3), st.integers(0, 1000))
def test_the_motor_frame_shortcut_is_the_generic_encoding(duty_left, duty_right, direction, seq):
    assert proto.encode_motor(duty_left, duty_right, direction, seq) == \
        proto.encode(proto.Motor(duty_left, duty_right, direction), seq)
