"""Host side of the Arduino link (pure logic: no I/O, no Zenoh; time is passed in).

:class:`Bridge` is the session state machine and the unit conversions:

- link: ``disconnected`` → (port open) ``handshaking`` (HELLO_REQ every ``handshake_retry_s``) →
  (HELLO with our protocol version) ``ready`` → (no SENSORS for ``sensor_timeout_s``: the board
  reset or the link timed out) ``handshaking`` again. On every new session the last requested
  relay pattern is re-sent (the board boots with its power-on default) and the motors start at 0.
- sensors: each SENSORS frame → WheelSpeeds (encoder count deltas over the device-time delta;
  4096 counts/rev, thesis Table 1), PowerSample (calibrated ADC channels), RelayState.
- commands: MotorCommand volts → duty = |v| / V_bus clamped to ``max_duty`` (V_bus measured, or the
  nominal 24 V while the bus reading is below the MegaMoto's 5 V minimum, thesis Table 3),
  direction from the sign; RelayCommand → relay mask (S1…S4, thesis §4.4).
- host watchdog: no fresh MotorCommand for ``watchdog_ms`` while a motor is driven ⇒ zero both
  sides (the firmware runs the same watchdog on its own).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pydantic import ValidationError

from common.messages import FlatJson, MotorCommand, PowerSample, RelayCommand, RelayState, WheelSpeeds, field_bounds
from services.io_bridge import calibration as cal
from services.io_bridge import protocol as proto
from services.io_bridge.config import IoBridgeConfig

# What a SENSORS frame gives, as the leaf values put_values sends (common.messages.FlatJson).
POWER = FlatJson(PowerSample)     # bus_v, load_a, battery1 V, I, battery2 V, I, supercap V, I, fuel_cell V, I, motors
WHEELS = FlatJson(WheelSpeeds)    # left_rad_s, right_rad_s, left_counts, right_counts, dt_s, step
RAD_S = field_bounds(WheelSpeeds, "left_rad_s")
COUNTS = field_bounds(WheelSpeeds, "left_counts")
assert RAD_S == field_bounds(WheelSpeeds, "right_rad_s") and COUNTS == field_bounds(WheelSpeeds, "right_counts")


def power_values(channels: list[float]) -> tuple[float, ...]:
    """Calibrated channels (CHANNEL_NAMES order) → PowerSample's leaf values after stamp and seq."""
    b1v, b1i, b2v, b2i, scv, sci, fcv, fci, bus_v, load_i, ml, mr = channels
    return bus_v, load_i, b1v, b1i, b2v, b2i, scv, sci, fcv, fci, ml, mr


def power_sample(stamp_ns: int, seq: int, values: tuple[float, ...]) -> PowerSample:
    """The PowerSample of ``values`` (:func:`power_values`), validated: ValidationError if implausible."""
    return PowerSample.model_validate(POWER.fields((stamp_ns, seq, *values)))


def power_always_valid(channels: cal.CompiledChannels) -> bool:
    """Whether every PowerSample these channels can make from 10-bit counts is valid, so that a SENSORS
    frame's needs no check of its own. Each field is one channel's affine output and the schema bounds
    each field by an interval, so the two corner samples — every channel at its lowest, then at its
    highest — pass exactly when all samples do. Checked once, by the schema itself."""
    for values in channels.extremes():
        try:
            power_sample(0, 0, power_values(values))
        except ValidationError:
            return False
    return True


@dataclass
class BridgeCounters:
    sessions: int = 0
    hello_rejected: int = 0
    sensor_frames: int = 0
    lost_frames: int = 0
    implausible: int = 0
    host_watchdog: int = 0
    firmware_watchdog: int = 0
    heartbeat_acks: int = 0
    sensor_timeouts: int = 0
    motor_cmds: int = 0
    relay_cmds: int = 0
    relay_refused: int = 0  # commands that would have left the bus without a source (no e-stop)


@dataclass(slots=True)
class SensorOutput:
    """What one SENSORS frame gives. io/wheels and io/power as their valid leaf values after stamp and
    seq (``Publisher.put_values``); :meth:`wheel_speeds` and :meth:`power_sample` make the models."""

    stamp_ns: int
    wheels: tuple[float, float, int, int, float, int] | None
    power: tuple[float, ...] | None
    relays: RelayState | None
    relays_changed: bool

    def wheel_speeds(self, seq: int = 0) -> WheelSpeeds | None:
        return None if self.wheels is None else WheelSpeeds.model_validate(
            WHEELS.fields((self.stamp_ns, seq, *self.wheels)))

    def power_sample(self, seq: int = 0) -> PowerSample | None:
        return None if self.power is None else power_sample(self.stamp_ns, seq, self.power)


@dataclass
class Bridge:
    cfg: IoBridgeConfig
    state: str = "disconnected"
    hello: proto.Hello | None = None
    counters: BridgeCounters = field(default_factory=BridgeCounters)
    last_error: str = ""
    rtt_ms: float = 0.0
    _tx_seq: int = 0
    _last_hello_req_s: float = -1e9
    _last_sensor_s: float = 0.0
    _last_heartbeat_s: float = -1e9
    _hb_nonce: int = 0
    _hb_sent: dict[int, float] = field(default_factory=dict)
    _prev: proto.Sensors | None = None
    _prev_seq: int = -1
    _bus_v: float = 0.0
    _last_motor_s: float = -1e9
    _driving: bool = False
    _host_faults: int = 0
    _relay_mask: int | None = None  # the RELAYS byte requested last (e-stop bit included)
    _relay_made: int | None = None  # make-before-break: the made pattern sent, waiting for SENSORS to show it
    _device_relays: int | None = None  # the outputs the last SENSORS frame reported
    _relays_published: tuple[int, int] | None = None
    _last_relay_pub_s: float = -1e9

    def __post_init__(self) -> None:
        self._channels = cal.compile_channels(self.cfg.calibration)
        self._power_in_range = power_always_valid(self._channels)

    # --- framing -------------------------------------------------------------------------
    def _frame(self, msg: proto.Payload) -> bytes:
        f = proto.encode(msg, self._tx_seq)
        self._tx_seq = (self._tx_seq + 1) & 0xFF
        return f

    # --- link state ----------------------------------------------------------------------
    def on_open(self, now_s: float) -> list[bytes]:
        self.state = "handshaking"
        self.hello = None
        self._prev = None
        self._last_hello_req_s = now_s
        return [self._hello_req()]

    def on_close(self) -> None:
        self.state = "disconnected"
        self.hello = None
        self._prev = None
        self._driving = False

    def _hello_req(self) -> bytes:
        return self._frame(proto.HelloReq(proto.PROTOCOL_VERSION, self.cfg.watchdog_ms, self.cfg.link_timeout_ms,
                                          self.cfg.sensor_period_ms))

    def tick(self, now_s: float) -> list[bytes]:
        """Periodic duties, due at :meth:`next_due_s`: handshake retries, heartbeat, watchdog, timeouts.
        Calling it early or more often is harmless: what is not due yet is left."""
        out: list[bytes] = []
        if self.state == "handshaking":
            if now_s - self._last_hello_req_s >= self.cfg.handshake_retry_s:
                self._last_hello_req_s = now_s
                out.append(self._hello_req())
            return out
        if self.state != "ready":
            return out
        if now_s - self._last_sensor_s > self.cfg.sensor_timeout_s:
            self.counters.sensor_timeouts += 1
            self.last_error = f"no sensor frame for {self.cfg.sensor_timeout_s:.2f} s: re-handshaking"
            self.state = "handshaking"
            self._prev = None
            self._driving = False
            self._last_hello_req_s = now_s
            out.append(self._hello_req())
            return out
        out.extend(self.watchdog(now_s))
        if now_s - self._last_heartbeat_s >= self.cfg.heartbeat_period_s:
            self._last_heartbeat_s = now_s
            self._hb_nonce = (self._hb_nonce + 1) & 0xFFFF
            self._hb_sent = {k: v for k, v in self._hb_sent.items() if now_s - v < 5.0}
            self._hb_sent[self._hb_nonce] = now_s
            out.append(self._frame(proto.Heartbeat(self._hb_nonce)))
        return out

    @property
    def driving(self) -> bool:
        """A motor is commanded to turn (the host watchdog is running)."""
        return self._driving

    def next_due_s(self) -> float:
        """The earliest time (the ``now_s`` clock) at which :meth:`tick` has something to do: the next
        handshake retry, sensor timeout, heartbeat or host-watchdog expiry; +inf when no session is up
        (the port's events drive it then). The service sleeps until this, not on a fixed period: with
        SENSORS at 100 Hz the sensor deadline keeps moving, and a 20 ms poll woke its loop 50 times a
        second to find nothing due (docs/performance.md)."""
        if self.state == "handshaking":
            return self._last_hello_req_s + self.cfg.handshake_retry_s
        if self.state != "ready":
            return math.inf
        due = min(self._last_sensor_s + self.cfg.sensor_timeout_s, self._last_heartbeat_s + self.cfg.heartbeat_period_s)
        if self._driving:
            due = min(due, self._last_motor_s + self.cfg.watchdog_ms / 1000.0)
        return due

    def watchdog(self, now_s: float) -> list[bytes]:
        if self._driving and now_s - self._last_motor_s > self.cfg.watchdog_ms / 1000.0:
            self._driving = False
            self._host_faults |= proto.F_HOST_WATCHDOG
            self.counters.host_watchdog += 1
            return [self._frame(proto.Motor(0, 0, 0))]
        return []

    # --- device → host -------------------------------------------------------------------
    def on_frame(self, seq: int, msg: proto.Payload, now_s: float, stamp_ns: int) -> tuple[list[bytes],
                                                                                             SensorOutput | None]:
        if type(msg) is proto.Sensors:   # nearly every frame: tested first
            if self.state != "ready":
                return [], None
            out = self._on_sensors(seq, msg, now_s, stamp_ns)
            return self.watchdog(now_s) + self._relay_break(msg.relays), out
        if isinstance(msg, proto.Hello):
            return self._on_hello(msg, now_s), None
        if isinstance(msg, proto.HeartbeatAck):
            sent = self._hb_sent.pop(msg.nonce, None)
            if sent is not None:
                self.counters.heartbeat_acks += 1
                self.rtt_ms = (now_s - sent) * 1000.0
            return [], None
        return [], None

    def _on_hello(self, msg: proto.Hello, now_s: float) -> list[bytes]:
        if msg.protocol != proto.PROTOCOL_VERSION or msg.n_adc != proto.N_ADC:
            self.counters.hello_rejected += 1
            self.last_error = (f"firmware {msg.firmware} speaks protocol {msg.protocol} with {msg.n_adc} ADC channels;"
                               f" this host needs protocol {proto.PROTOCOL_VERSION} with {proto.N_ADC}")
            self.state = "incompatible"
            return []
        if self.state not in ("handshaking", "ready"):
            return []
        self.hello = msg
        self.state = "ready"
        self.counters.sessions += 1
        self.last_error = ""
        self._last_sensor_s = now_s
        self._last_heartbeat_s = now_s
        self._prev = None
        self._prev_seq = -1
        self._driving = False
        out = [self._frame(proto.Motor(0, 0, 0))]
        self._device_relays = None  # a rebooted board is back at its power-on pattern: learn it from SENSORS
        self._relay_made = None
        if self._relay_mask is not None:
            out.append(self._frame(proto.Relays(self._relay_mask)))  # the firmware's own interlock applies
        return out

    def _on_sensors(self, seq: int, s: proto.Sensors, now_s: float, stamp_ns: int) -> SensorOutput:
        if self.cfg.sim_steps:  # the emulated board runs on the simulator's step clock: its time is sim time
            stamp_ns = s.t_ms * 1_000_000
        self.counters.sensor_frames += 1
        self._last_sensor_s = now_s
        if self._prev_seq >= 0:
            self.counters.lost_frames += (seq - self._prev_seq - 1) & 0xFF
        self._prev_seq = seq
        if s.faults & proto.F_WATCHDOG and self._prev is not None and not self._prev.faults & proto.F_WATCHDOG:
            self.counters.firmware_watchdog += 1
        c = self.cfg.calibration
        # CHANNEL_NAMES order: b1 V, b1 I, b2 V, b2 I, sc V, sc I, fc V, fc I, bus V, load I, motor L, motor R.
        power: tuple[float, ...] | None = power_values(self._channels.apply(s.adc))
        self._bus_v = power[0]
        if not (self._power_in_range and max(s.adc) <= cal.ADC_MAX):  # else valid by construction
            try:
                power_sample(stamp_ns, 0, power)
            except ValidationError:
                self.counters.implausible += 1
                power = None
        wheels: tuple[float, float, int, int, float, int] | None = None
        prev, self._prev = self._prev, s
        if prev is not None:
            dt_ms = (s.t_ms - prev.t_ms) & 0xFFFFFFFF
            dl = cal.counts_delta(s.enc_left, prev.enc_left)
            dr = cal.counts_delta(s.enc_right, prev.enc_right)
            if 0 < dt_ms <= 10_000:
                dt = dt_ms / 1000.0
                wl, wr = cal.wheel_speeds(c.encoders, dl, dr, dt)
                sl = -dl if c.encoders.invert_left else dl
                sr = -dr if c.encoders.invert_right else dr
                step = s.t_ms // self.cfg.sensor_period_ms if self.cfg.sim_steps else -1
                # the schema's bounds for what can leave them; dt_s (0, 10 s] and step ≥ -1 hold above
                if (RAD_S[0] <= wl <= RAD_S[1] and RAD_S[0] <= wr <= RAD_S[1] and COUNTS[0] <= sl <= COUNTS[1]
                        and COUNTS[0] <= sr <= COUNTS[1]):
                    wheels = (wl, wr, sl, sr, dt, step)
                else:
                    self.counters.implausible += 1
            else:
                self.counters.implausible += 1
        faults = s.faults | self._host_faults
        self._host_faults = 0
        key = (s.relays & 0x0F, faults)
        changed = key != self._relays_published
        relays = None
        if changed or now_s - self._last_relay_pub_s >= self.cfg.relay_period_s:
            self._relays_published = key
            self._last_relay_pub_s = now_s
            r = proto.relays_from_mask(s.relays)
            relays = RelayState(stamp=stamp_ns, seq=0, faults=faults & 0xFFFF, **r)
        return SensorOutput(stamp_ns, wheels, power, relays, changed)

    # --- host → device -------------------------------------------------------------------
    def duty(self, volts: float) -> tuple[int, bool]:
        """Volts → (wire duty 0…10000, reverse?) with duty = |v| / V_bus clamped."""
        v_bus = self._bus_v if self._bus_v >= self.cfg.min_bus_v else self.cfg.nominal_bus_v
        d = min(abs(volts) / v_bus, self.cfg.max_duty)
        return round(d * proto.DUTY_FULL), volts < 0

    def motor_command(self, cmd: MotorCommand, now_s: float) -> list[bytes]:
        self.counters.motor_cmds += 1
        if self.state != "ready":
            return []
        if cmd.enable:
            dl, rl = self.duty(cmd.left_v)
            dr, rr = self.duty(cmd.right_v)
        else:
            dl = dr = 0
            rl = rr = False
        rl ^= self.cfg.motor_invert_left
        rr ^= self.cfg.motor_invert_right
        self._last_motor_s = now_s
        self._driving = dl > 0 or dr > 0
        direction = (proto.DIR_LEFT_REVERSE if rl else 0) | (proto.DIR_RIGHT_REVERSE if rr else 0)
        seq = self._tx_seq
        self._tx_seq = (seq + 1) & 0xFF
        return [proto.encode_motor(dl, dr, direction, seq)]   # _frame(Motor(dl, dr, direction)), 100 Hz

    def relay_command(self, cmd: RelayCommand) -> list[bytes]:
        """RELAYS for a relay command, through the interlock (protocol.relay_next, as the firmware's):
        a command opening every source is refused unless it is an e-stop, and a switch that keeps no
        closed source closed is sent as make (old ∪ new) first, the break once SENSORS shows the make."""
        self.counters.relay_cmds += 1
        request = proto.mask_from_relays(cmd.battery1, cmd.battery2, cmd.supercap, cmd.fuel_cell, cmd.estop)
        if request == 0:
            self.counters.relay_refused += 1
            return []
        self._relay_mask = request
        self._relay_made = None
        if self.state != "ready":
            return []   # sent once the session is up
        if self._device_relays is not None:
            first, _ = proto.relay_next(self._device_relays, request)
            if first != request & proto.RELAY_MASK:
                self._relay_made = first
                return [self._frame(proto.Relays(first))]
        return [self._frame(proto.Relays(request))]

    def _relay_break(self, device_relays: int) -> list[bytes]:
        """On SENSORS: once the device reports the made pattern, send the requested one (the break)."""
        self._device_relays = device_relays & proto.RELAY_MASK
        if self._relay_made is None or self._relay_mask is None or self._device_relays != self._relay_made:
            return []
        self._relay_made = None
        return [self._frame(proto.Relays(self._relay_mask))]
