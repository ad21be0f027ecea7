"""Serial-device emulation: an Arduino Mega (io_bridge protocol) and a MIDG II (mBin) on pseudo-terminals.

Each emulator opens a pty pair (``os.openpty``), keeps the master side and exposes the slave path
(``/dev/pts/N``, plus an optional stable symlink such as ``/tmp/hpr-arduino``, as udev gives on
the robot). ``gps`` and ``io_bridge`` open that path unchanged, so the whole stack runs
hardware-in-the-loop on one host. No dependency on the simulator's plant: the owner feeds
physical values in and receives commands through callbacks.

How the simulator plugs them in (each 10 ms step)::

    from services.io_bridge.calibration import Calibration
    from services.sim.emulated_devices import EmulatedArduino, EmulatedMidg, adc_counts_from_power, encoder_counts

    cal = Calibration()                       # the same [io_bridge.calibration] the host reads
    arduino = EmulatedArduino(on_motor=plant.set_duty, on_relays=plant.set_relays, symlink="/tmp/hpr-arduino")
    midg = EmulatedMidg(symlink="/tmp/hpr-midg")
    # start `hpr run io_bridge --port /tmp/hpr-arduino --reset-wait 0 --set io_bridge.sim_steps=true`
    # (sim_steps: WheelSpeeds.step = t_ms / 10, so motion's answers_step matches k in lockstep)
    # and `hpr run gps --port /tmp/hpr-midg`; wait until `arduino.streaming` (handshake done);
    # then per step k (t_ms = 10·k):
    enc_l, enc_r = encoder_counts(cal.encoders, plant.left_angle, plant.right_angle)
    arduino.send_sensors(enc_l, enc_r, adc_counts_from_power(cal, power_sample), t_ms=10 * k)
    if k % 2 == 0:                            # MIDG messages at 50 Hz
        midg.send_nav_pv(10 * k, lat, lon, alt, vel_enu=(ve, vn, vu))
        midg.send_nav_sensor(10 * k, yaw_deg=math.degrees(math.pi / 2 - theta))   # clockwise from North
    if k % 100 == 0:
        midg.send_gps_pv(10 * k, lat, lon, alt)
        midg.send_status(10 * k, mode=7)      # INS mode: gps marks the heading valid
    ...
    arduino.close(); midg.close()

``on_motor(duty_l, dir_l, duty_r, dir_r)`` runs in the emulator's reader thread for every motor
command the host sends (duty in [0, 1], dir +1 forward / −1 reverse, per the wire's direction
bits, i.e. motor terminals, before any chassis mirroring) and again with zero duty when the
emulated firmware's watchdog trips. ``on_relays(mask)`` runs for every relay command (bit 0 S1
battery1, bit 1 S2 battery2, bit 2 S3 supercap, bit 3 S4 fuel_cell). Pass ``t_ms`` to
``send_sensors`` to run the firmware's watchdog on simulator time (deterministic in lockstep);
without it the emulator uses the wall clock, as the real board does.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import select
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from common.geodesy import EnuFrame, lla_to_ecef
from common.messages import PowerSample
from services.gps import midg
from services.io_bridge import calibration as calmod
from services.io_bridge import protocol as proto
from services.io_bridge.calibration import Calibration, adc_from_physical, encoder_counts

__all__ = ["EmulatedArduino", "EmulatedMidg", "PtyPort", "adc_counts_from_power", "adc_from_physical",
           "encoder_counts", "FIRMWARE_VERSION"]

log = logging.getLogger("hpr.sim.devices")

# Must match HPR_FW_MAJOR/MINOR/PATCH in services/io_bridge/firmware/hpr_config.h.
FIRMWARE_VERSION = (1, 0, 0)
DEFAULT_RELAYS = 0x01        # firmware power-on default: S1 (primary battery) closed (hpr_config.h)
# MegaMoto surge current (thesis Table 3): above it the firmware cuts that side until the next
# MOTOR command (cycle-by-cycle at the sensor rate, not latched); hpr_config.h HPR_OVERCURRENT_MA.
OVERCURRENT_A = 30.0


@dataclass
class FirmwareWatchdog:
    """The firmware's motor-command watchdog (hpr_config.h HPR_WATCHDOG_MS, default 200 ms).

    No MOTOR command for more than ``timeout_ms`` ⇒ the motors stop and stay stopped until the next
    command; ``expired`` is latched until :meth:`feed`. Time is the device's milliseconds (the
    simulator passes simulated time, so a lockstep run trips at the same step every time).
    """

    timeout_ms: int = 200
    last_ms: int = 0
    expired: bool = False

    def feed(self, now_ms: int) -> None:
        """A motor command arrived."""
        self.last_ms = now_ms
        self.expired = False

    def check(self, now_ms: int, moving: bool) -> bool:
        """True when the watchdog trips now with a motor running: stop the motors."""
        if self.expired or now_ms - self.last_ms <= self.timeout_ms:
            return False
        self.expired = True
        return moving


class PtyPort:
    """The device end of a pseudo-terminal pair; the host opens :attr:`path`.

    The slave is set raw (no echo, no CR/LF translation) and kept open here, so bytes written
    before the host opens the port wait in the line buffer (the host flushes them, as it would a
    real device's boot chatter); when that buffer is full further writes are dropped and counted,
    like a UART with nobody listening. ``unplug()`` closes the pair (the host sees EIO, as on a
    USB unplug) and removes the symlink; ``replug()`` makes a new pair and re-points the symlink.
    """

    def __init__(self, symlink: str | os.PathLike | None = None) -> None:
        self.symlink = Path(symlink) if symlink else None
        self.master = -1
        self.slave = -1
        self.slave_name = ""
        self.dropped_bytes = 0
        self._lock = threading.Lock()
        self.replug()

    @property
    def path(self) -> str:
        """What the host should open: the symlink if one was asked for, else /dev/pts/N."""
        return str(self.symlink) if self.symlink else self.slave_name

    @property
    def connected(self) -> bool:
        return self.master >= 0

    def replug(self) -> None:
        with self._lock:
            if self.master >= 0:
                return
            master, slave = os.openpty()
            tty.setraw(slave, termios.TCSANOW)
            attrs = termios.tcgetattr(slave)
            attrs[3] &= ~termios.ECHO
            termios.tcsetattr(slave, termios.TCSANOW, attrs)
            os.set_blocking(master, False)
            self.master, self.slave, self.slave_name = master, slave, os.ttyname(slave)
            if self.symlink:
                tmp = self.symlink.with_name(self.symlink.name + ".new")
                tmp.unlink(missing_ok=True)
                tmp.symlink_to(self.slave_name)
                tmp.replace(self.symlink)

    def unplug(self) -> None:
        with self._lock:
            if self.master < 0:
                return
            if self.symlink and self.symlink.is_symlink():
                self.symlink.unlink(missing_ok=True)
            for fd in (self.master, self.slave):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self.master = self.slave = -1

    close = unplug

    def write(self, data: bytes) -> bool:
        """Write without blocking; False (and counted) if the port is gone or its buffer is full."""
        with self._lock:
            fd = self.master
            if fd < 0:
                return False
            try:
                n = os.write(fd, data)
            except BlockingIOError:
                n = 0
            except OSError:
                n = 0
        if n < len(data):
            self.dropped_bytes += len(data) - n
            return False
        return True

    def read(self, timeout_s: float) -> bytes:
        """Whatever the host wrote, waiting at most ``timeout_s`` (b"" on timeout or when unplugged)."""
        fd = self.master
        if fd < 0:
            time.sleep(timeout_s)
            return b""
        try:
            ready, _, _ = select.select([fd], [], [], timeout_s)
            if not ready:
                return b""
            return os.read(fd, 4096)
        except (OSError, ValueError) as exc:   # closed under us by unplug(), or EIO when nobody has it open
            if isinstance(exc, OSError) and exc.errno not in (errno.EIO, errno.EBADF, errno.EAGAIN):
                log.debug("pty read: %s", exc)
            time.sleep(min(timeout_s, 0.01))
            return b""


class CaptureFile:
    """Instead of a pty: the bytes a device sends, appended to a file (a raw serial capture, as
    ``cat /dev/hpr-midg > capture.bin`` would record it from the real MIDG II)."""

    connected = False  # nothing to read back from a host
    dropped_bytes = 0

    def __init__(self, path: str | os.PathLike) -> None:
        self.file = open(path, "wb")  # noqa: SIM115 - closed by close()

    @property
    def path(self) -> str:
        return self.file.name

    def write(self, data: bytes) -> bool:
        self.file.write(data)
        return True

    def read(self, timeout_s: float) -> bytes:
        return b""

    def unplug(self) -> None:
        pass

    def replug(self) -> None:
        pass

    def close(self) -> None:
        self.file.close()


def adc_counts_from_power(cal: Calibration, sample: PowerSample) -> list[int]:
    """The 12 raw ADC counts the Arduino reads for a :class:`PowerSample` (same calibration as io_bridge)."""
    values = {"bus_v": sample.bus_v, "load_i": sample.load_a,
              "motor_left_i": sample.motor_left_a, "motor_right_i": sample.motor_right_a}
    for name in ("battery1", "battery2", "supercap", "fuel_cell"):
        src = getattr(sample, name)
        values[f"{name}_v"] = src.voltage
        values[f"{name}_i"] = src.current
    return adc_from_physical(cal, values)


@dataclass
class ArduinoStats:
    hello: int = 0
    motor_cmds: int = 0
    relay_cmds: int = 0
    relay_refused: int = 0  # RELAYS that would open every source without the e-stop bit (firmware interlock)
    heartbeats: int = 0
    sensor_frames: int = 0
    watchdog_trips: int = 0
    link_timeouts: int = 0
    rx_bad: int = 0


class EmulatedArduino:
    """The Mega 2560 firmware's behaviour on a pty (services/io_bridge/firmware/hpr_io.ino).

    Streams SENSORS only after a HELLO_REQ (the handshake), applies MOTOR and RELAYS commands,
    answers HEARTBEAT, zeroes the motors when no MOTOR frame arrived within the watchdog time, and
    stops streaming (motors zero) when the host has been silent for the link timeout.
    """

    def __init__(self, *, on_motor: Callable[[float, int, float, int], object] | None = None,
                 on_relays: Callable[[int], object] | None = None, symlink: str | os.PathLike | None = None,
                 initial_relays: int = DEFAULT_RELAYS, firmware: tuple[int, int, int] = FIRMWARE_VERSION,
                 calibration: Calibration | None = None, start: bool = True) -> None:
        self.on_motor = on_motor
        self.on_relays = on_relays
        self.firmware = firmware
        self.calibration = calibration or Calibration()
        self.initial_relays = initial_relays & 0x0F
        self.port = PtyPort(symlink)
        self.stats = ArduinoStats()
        self._lock = threading.RLock()
        self._reader = proto.device_reader()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._external_ms: int | None = None
        self._t0 = time.monotonic()
        self._boot()
        if start:
            self.start()

    # --- owner API ---------------------------------------------------------------------
    @property
    def path(self) -> str:
        return self.port.path

    @property
    def streaming(self) -> bool:
        return self._streaming

    @property
    def motor(self) -> tuple[float, int, float, int]:
        """The applied (duty_l, dir_l, duty_r, dir_r)."""
        with self._lock:
            return self._motor

    @property
    def relays(self) -> int:
        return self._relays

    @property
    def watchdog_tripped(self) -> bool:
        return self._watchdog.expired

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="emulated-arduino", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self.port.close()

    def __enter__(self) -> EmulatedArduino:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def unplug(self) -> None:
        """USB cable out: the pty disappears, the board loses power."""
        self.port.unplug()
        with self._lock:
            self._streaming = False
            self._set_motor(0.0, 1, 0.0, 1, notify=True)

    def replug(self) -> None:
        """USB cable in: a new pty, and the board boots (relays to their power-on default)."""
        with self._lock:
            self._boot()
        self.port.replug()

    def send_sensors(self, encoder_left: int, encoder_right: int, adc_counts: list[int] | tuple[int, ...],
                     relays: int | None = None, faults: int = 0, t_ms: int | None = None) -> bool:
        """Emit one SENSORS frame (as the firmware does every 10 ms); False when not streaming.

        ``relays`` overrides the reported relay mask (default: the commanded outputs); ``faults`` is
        OR-ed into the firmware's own flags; ``t_ms`` is the device time (default: wall clock).
        """
        if len(adc_counts) != proto.N_ADC:
            raise ValueError(f"send_sensors: {len(adc_counts)} ADC counts, expected {proto.N_ADC}")
        with self._lock:
            if t_ms is not None:
                if self._external_ms is None:   # switching to the owner's clock: re-base the timers
                    self._last_rx_ms = self._watchdog.last_ms = int(t_ms)
                self._external_ms = int(t_ms)
            now = self._now_ms()
            self._check_timers(now)
            if not self._streaming:
                return False
            adc = tuple(min(max(int(c), 0), calmod.ADC_MAX) for c in adc_counts)
            self._check_overcurrent(adc)
            msg = proto.Sensors(now & 0xFFFFFFFF, int(encoder_left), int(encoder_right), adc,
                                self._relays if relays is None else relays & 0xFF,
                                (self._faults | faults | (proto.F_WATCHDOG if self._watchdog.expired else 0)) & 0xFFFF,
                                self._cmd_seq, self.stats.rx_bad)
            # Per-frame flags: reported once, then cleared (over-current is cycle-by-cycle, not latched).
            self._faults &= ~(proto.F_BOOT | proto.F_RX_ERROR | proto.F_OVERCURRENT_L | proto.F_OVERCURRENT_R
                              | proto.F_RELAY_REFUSED)
            frame = proto.encode(msg, self._tx_seq)
            self._tx_seq = (self._tx_seq + 1) & 0xFF
            self.stats.sensor_frames += 1
        return self.port.write(frame)

    # --- firmware behaviour ------------------------------------------------------------
    def _boot(self) -> None:
        self._streaming = False
        self._motor: tuple[float, int, float, int] = (0.0, 1, 0.0, 1)
        self._relays = self.initial_relays
        self._interlock = proto.RelayInterlock(self.initial_relays)  # as hpr_relay_next in the firmware
        self._faults = proto.F_BOOT
        self._watchdog = FirmwareWatchdog()
        self._link_timeout_ms = 1000
        self._period_ms = 10
        self._tx_seq = 0
        self._cmd_seq = 0
        self._last_rx_ms = 0
        self._reader.reset()

    def _now_ms(self) -> int:
        if self._external_ms is not None:
            return self._external_ms
        return int((time.monotonic() - self._t0) * 1000)

    def _set_motor(self, duty_l: float, dir_l: int, duty_r: float, dir_r: int, notify: bool) -> None:
        self._motor = (duty_l, dir_l, duty_r, dir_r)
        if notify and self.on_motor is not None:
            try:
                self.on_motor(duty_l, dir_l, duty_r, dir_r)
            except Exception:
                log.exception("on_motor callback failed")

    def _check_timers(self, now: int) -> None:
        if not self._streaming:
            return
        if self._interlock.poll(now):  # make-before-break: the make has settled, break
            self._apply_relays()
        if now - self._last_rx_ms > self._link_timeout_ms:
            self.stats.link_timeouts += 1
            self._streaming = False
            self._set_motor(0.0, 1, 0.0, 1, notify=True)
            return
        if self._watchdog.check(now, moving=self._motor[0] > 0.0 or self._motor[2] > 0.0):
            self.stats.watchdog_trips += 1
            self._set_motor(0.0, self._motor[1], 0.0, self._motor[3], notify=True)

    def _check_overcurrent(self, adc: tuple[int, ...]) -> None:
        ch = self.calibration.channels
        sides = ((proto.F_OVERCURRENT_L, ch.motor_left_i, 0), (proto.F_OVERCURRENT_R, ch.motor_right_i, 2))
        for bit, sense, side in sides:
            amps = sense.to_physical(calmod.adc_to_volts(self.calibration, adc[sense.adc]))
            if amps > OVERCURRENT_A:
                self._faults |= bit
                if self._motor[side] > 0.0:
                    m = list(self._motor)
                    m[side] = 0.0
                    self._set_motor(*m, notify=True)

    def _apply_relays(self) -> None:
        self._relays = self._interlock.outputs
        if self.on_relays is not None:
            try:
                self.on_relays(self._relays)
            except Exception:
                log.exception("on_relays callback failed")

    def _handle(self, seq: int, msg: proto.Payload) -> None:
        now = self._now_ms()
        if isinstance(msg, proto.HelloReq):
            self.stats.hello += 1
            self._watchdog.timeout_ms = max(msg.watchdog_ms, 20)
            self._link_timeout_ms = max(msg.link_timeout_ms, 100)
            self._period_ms = max(msg.sensor_period_ms, 1)
            self._streaming = msg.protocol == proto.PROTOCOL_VERSION
            self._last_rx_ms = now
            self._watchdog.feed(now)
            self._faults = proto.F_BOOT
            self._set_motor(0.0, 1, 0.0, 1, notify=True)
            hello = proto.Hello(proto.PROTOCOL_VERSION, *self.firmware, proto.N_ADC, self._watchdog.timeout_ms,
                                self._link_timeout_ms, self._period_ms)
            self.port.write(proto.encode(hello, self._tx_seq))
            self._tx_seq = (self._tx_seq + 1) & 0xFF
            return
        if not self._streaming:
            return  # no session: the firmware ignores everything but HELLO_REQ
        self._last_rx_ms = now
        if isinstance(msg, proto.Motor):
            self.stats.motor_cmds += 1
            self._watchdog.feed(now)
            self._cmd_seq = seq
            dl = min(msg.duty_left, proto.DUTY_FULL) / proto.DUTY_FULL
            dr = min(msg.duty_right, proto.DUTY_FULL) / proto.DUTY_FULL
            self._set_motor(dl, -1 if msg.left_reverse else 1, dr, -1 if msg.right_reverse else 1, notify=True)
        elif isinstance(msg, proto.Relays):
            self.stats.relay_cmds += 1
            before = self._interlock.outputs
            if not self._interlock.command(msg.mask, now):
                self.stats.relay_refused += 1
                self._faults |= proto.F_RELAY_REFUSED
            elif self._interlock.outputs != before or self._relays != before:
                self._apply_relays()
        elif isinstance(msg, proto.Heartbeat):
            self.stats.heartbeats += 1
            ack = proto.HeartbeatAck(msg.nonce, now & 0xFFFFFFFF)
            self.port.write(proto.encode(ack, self._tx_seq))
            self._tx_seq = (self._tx_seq + 1) & 0xFF

    def _run(self) -> None:
        while not self._stop.is_set():
            data = self.port.read(0.01)
            with self._lock:
                if data:
                    before = self._reader.stats.rejected + self._reader.stats.oversize
                    for seq, msg in self._reader.feed(data):
                        self._handle(seq, msg)
                    bad = self._reader.stats.rejected + self._reader.stats.oversize - before
                    if bad:
                        self.stats.rx_bad += bad
                        self._faults |= proto.F_RX_ERROR
                if self._external_ms is None:
                    self._check_timers(self._now_ms())


class EmulatedMidg:
    """A MIDG II on a pty: the owner calls ``send_*`` at the device's rates (≤ 50 Hz each).

    Positions are given as latitude/longitude/altitude and sent in the chosen wire format (LLA,
    ECEF, or ENU about ``enu_origin``). Bytes the host sends (polls, configuration) are read and
    discarded.
    """

    def __init__(self, symlink: str | os.PathLike | None = None, enu_origin: EnuFrame | None = None,
                 port: PtyPort | CaptureFile | None = None) -> None:
        self.port = port if port is not None else PtyPort(symlink)
        self.enu_origin = enu_origin
        self.frames_sent = 0
        self.bytes_from_host = 0

    @property
    def path(self) -> str:
        return self.port.path

    def close(self) -> None:
        self.port.close()

    def __enter__(self) -> EmulatedMidg:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def unplug(self) -> None:
        self.port.unplug()

    def replug(self) -> None:
        self.port.replug()

    def send_raw(self, data: bytes) -> bool:
        self.bytes_from_host += len(self.port.read(0.0)) if self.port.connected else 0
        return self.port.write(data)

    def _position(self, fmt: str, lat: float, lon: float, alt: float) -> midg.Position:
        if fmt == midg.FMT_LLA:
            return midg.Position(fmt, lon, lat, alt)      # wire order: X = longitude, Y = latitude
        if fmt == midg.FMT_ECEF:
            return midg.Position(fmt, *lla_to_ecef(lat, lon, alt))
        if fmt == midg.FMT_ENU:
            if self.enu_origin is None:
                raise ValueError("EmulatedMidg: ENU position format needs enu_origin")
            return midg.Position(fmt, *self.enu_origin.lla_to_enu(lat, lon, alt))
        raise ValueError(f"EmulatedMidg: unknown position format {fmt!r} (LLA, ECEF, ENU)")

    def send_gps_pv(self, t_ms: int, lat: float, lon: float, alt: float,
                    vel_enu: tuple[float, float, float] = (0.0, 0.0, 0.0), *, fmt: str = midg.FMT_LLA,
                    satellites: int = 8, fix_type: int = 3, fix_valid: bool = True, pdop: float = 1.5,
                    pos_acc_m: float = 2.5, speed_acc_m_s: float = 0.1, week: int = 2000) -> bool:
        det = midg.gps_details(fmt, satellites=satellites, fix_type=fix_type, fix_valid=fix_valid,
                               enu_first_fix=False)
        frame = midg.encode_gps_pv(t_ms, self._position(fmt, lat, lon, alt), vel_enu, week=week, details=det,
                                   pdop=pdop, pos_acc_m=pos_acc_m, speed_acc_m_s=speed_acc_m_s)
        self.frames_sent += 1
        return self.send_raw(frame)

    def send_nav_pv(self, t_ms: int, lat: float, lon: float, alt: float,
                    vel_enu: tuple[float, float, float] = (0.0, 0.0, 0.0), *, fmt: str = midg.FMT_LLA,
                    pos_valid: bool = True, vel_valid: bool = True) -> bool:
        det = midg.nav_details(fmt, pos_valid=pos_valid, vel_valid=vel_valid)
        frame = midg.encode_nav_pv(t_ms, self._position(fmt, lat, lon, alt), vel_enu, details=det)
        self.frames_sent += 1
        return self.send_raw(frame)

    def send_nav_sensor(self, t_ms: int, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0, *,
                        rates_deg_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
                        accel_g: tuple[float, float, float] = (0.0, 0.0, -1.0)) -> bool:
        """Attitude; ``yaw_deg`` clockwise from North as the MIDG reports it (ENU yaw θ: 90° − θ)."""
        if not all(map(math.isfinite, (yaw_deg, pitch_deg, roll_deg))):
            raise ValueError("EmulatedMidg.send_nav_sensor: non-finite angle")
        frame = midg.encode_nav_sensor(t_ms, yaw_deg, pitch_deg, roll_deg, rates_deg_s=rates_deg_s, accel_g=accel_g)
        self.frames_sent += 1
        return self.send_raw(frame)

    def send_status(self, t_ms: int, mode: int = 7, *, temperature_c: float = 25.0) -> bool:
        """STATUS; mode 1 IMU, 2–6 VG stages, 7 INS."""
        self.frames_sent += 1
        return self.send_raw(midg.encode_status(t_ms, mode, temperature_c=temperature_c))
