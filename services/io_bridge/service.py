"""io_bridge: the Arduino Mega link (sensors, encoders, relays, H-bridges).

Reads:   ``motion/cmd``      MotorCommand  → MOTOR frame (duty = |v| / V_bus, direction)
         ``power/relay_cmd`` RelayCommand  → RELAYS frame (S1 battery1 … S4 fuel_cell)
Writes:  ``io/wheels``  WheelSpeeds  one per SENSORS frame (100 Hz)
         ``io/power``   PowerSample  one per SENSORS frame (100 Hz)
         ``io/relays``  RelayState   on change and at 10 Hz

The serial port is read on the runner's reader thread (services/io_bridge/serial_port.py); the
pure state machine (services/io_bridge/bridge.py) is driven on the service loop by what was read,
by the motor and relay commands, and by a wall-clock timer armed for the bridge's next deadline
(handshake retries, heartbeats, the sensor timeout and the host watchdog: ``Bridge.next_due_s``).
"""

from __future__ import annotations

import argparse
import math
import time

from common import keys
from common.config import validate_section
from common.messages import MotorCommand, RelayCommand
from common.runner import ServiceContext, ServiceDef
from services.io_bridge import protocol as proto
from services.io_bridge.bridge import Bridge
from services.io_bridge.config import IoBridgeConfig
from services.io_bridge.serial_port import Data, Lost, Opened, PortEvent, SerialPort, check_present

PAST_DUE_S = 0.001   # the timer fires this far past a deadline: the bridge's timeout checks are strict (>)


def main(ctx: ServiceContext) -> None:
    cfg: IoBridgeConfig = ctx.config or IoBridgeConfig()
    wheels_pub = ctx.publisher(keys.WHEELS)
    power_pub = ctx.publisher(keys.POWER)
    relays_pub = ctx.publisher(keys.RELAYS)
    bridge = Bridge(cfg)
    reader = proto.host_reader()
    port = SerialPort(cfg.port, cfg.baudrate, reset_wait_s=cfg.reset_wait_s, reopen_period_s=cfg.reopen_period_s,
                      name="io_bridge")

    armed = [math.inf]   # the deadline the tick timer is set for (time.monotonic)

    def send(frames: list[bytes]) -> None:
        for f in frames:
            port.write(f)

    def arm() -> None:
        """Set the tick timer for the bridge's next deadline if that is earlier than the one set (a later
        deadline needs nothing: the tick finds nothing due and arms again). A timer set earlier still
        fires, finds its deadline superseded and does nothing: one chain of timers, never several."""
        due = bridge.next_due_s()
        if due < armed[0]:
            armed[0] = due
            ctx.after(max(0.0, due - time.monotonic()) + PAST_DUE_S, lambda: tick(due))

    def on_bytes(data: bytes) -> None:
        now = time.monotonic()
        for seq, msg in reader.feed(data):
            was = bridge.state
            writes, out = bridge.on_frame(seq, msg, now, ctx.clock.now_ns())
            if writes:
                send(writes)
            if bridge.state != was:
                arm()
                ctx.event("link", f"{was} → {bridge.state}" + (f": firmware {bridge.hello.firmware}"
                                                               if bridge.state == "ready" and bridge.hello else
                                                               f": {bridge.last_error}"),
                          level="error" if bridge.state == "incompatible" else "info")
            if out is None:
                continue
            if out.power is not None:   # valid: the bridge checked or proved it
                power_pub.put_values(out.stamp_ns, out.power)
            if out.relays is not None:
                relays_pub.put(out.relays)
            if out.wheels is not None:   # last: motion answers it (sim's order: power, relays, wheels)
                wheels_pub.put_values(out.stamp_ns, out.wheels)

    def on_port(ev: PortEvent) -> None:
        if isinstance(ev, Data):
            on_bytes(ev.data)
        elif isinstance(ev, Opened):   # open, waited and flushed
            reader.reset()
            send(bridge.on_open(time.monotonic()))
            arm()
            ctx.event("port", f"opened {cfg.port}: handshaking")
        elif isinstance(ev, Lost):
            bridge.on_close()
            ctx.event("port", f"lost {cfg.port}: {ev.reason}", level="warning")

    def on_motor(msg: MotorCommand, _key: str) -> None:
        driving = bridge.driving
        send(bridge.motor_command(msg, time.monotonic()))
        if not driving:
            arm()   # it may drive now: the host watchdog's deadline (while driving, each command only delays it)

    def on_relay(msg: RelayCommand, _key: str) -> None:
        mask = proto.mask_from_relays(msg.battery1, msg.battery2, msg.supercap, msg.fuel_cell)
        send(bridge.relay_command(msg))
        ctx.event("relays", f"relay command S4..S1 {mask:04b} ({msg.reason})", mask=mask)

    def tick(due: float) -> None:
        if due != armed[0]:
            return   # superseded by an earlier deadline, whose timer has re-armed since
        armed[0] = math.inf
        was = bridge.state
        try:
            send(bridge.tick(time.monotonic()))
        finally:
            arm()   # whatever happened: the next duty keeps its timer
        if bridge.state != was:
            ctx.event("link", f"{was} → {bridge.state}: {bridge.last_error}", level="warning")

    def health() -> None:
        c = bridge.counters
        for name in ("sessions", "sensor_frames", "lost_frames", "implausible", "host_watchdog", "firmware_watchdog",
                     "sensor_timeouts", "hello_rejected", "relay_refused"):
            ctx.counters[name] = getattr(c, name)
        ctx.counters["frames_rejected"] = reader.stats.rejected + reader.stats.oversize
        ctx.counters["port_opens"] = port.opens
        ctx.counters["port_losses"] = port.losses
        ctx.counters["write_errors"] = port.write_errors
        if bridge.state == "ready":
            ctx.state = "ok"
            ctx.message = f"firmware {bridge.hello.firmware if bridge.hello else '?'}; rtt {bridge.rtt_ms:.1f} ms"
        elif bridge.state == "incompatible":
            ctx.state, ctx.message = "error", bridge.last_error
        else:
            ctx.state = "stale"
            ctx.message = f"{bridge.state}: {bridge.last_error or port.last_error}"

    ctx.subscribe(keys.MOTOR_CMD, on_motor)
    ctx.subscribe(keys.RELAY_CMD, on_relay)
    ctx.reader(port.read, on_port, name="serial")
    ctx.every(1.0, health, sim_time=False)

    def close() -> None:   # after the reader has stopped
        if bridge.state == "ready":
            port.write(proto.encode(proto.Motor(0, 0, 0), 0))   # leave the robot standing
        port.close()

    ctx.on_close(close)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", help="Arduino device path or pyserial URL (overrides [io_bridge] port)")
    p.add_argument("--baudrate", type=int, help="serial speed (overrides [io_bridge] baudrate)")
    p.add_argument("--reset-wait", type=float, metavar="S", help="wait after opening the port (Mega reset)")
    p.add_argument("--watchdog-ms", type=int, help="motor command timeout (overrides [io_bridge] watchdog_ms)")


def apply_arguments(cfg: IoBridgeConfig, args: argparse.Namespace) -> IoBridgeConfig:
    updates: dict = {}
    for arg, name in (("port", "port"), ("baudrate", "baudrate"), ("reset_wait", "reset_wait_s"),
                      ("watchdog_ms", "watchdog_ms")):
        value = getattr(args, arg, None)
        if value is not None:
            updates[name] = value
    if not updates:
        return cfg
    return validate_section({**cfg.model_dump(), **updates}, IoBridgeConfig, "command line", "io_bridge")


def check(cfg: IoBridgeConfig, _robot_config: object) -> None:
    check_present(cfg.port, "[io_bridge] port")


SERVICE = ServiceDef(name="io_bridge", main=main, config_model=IoBridgeConfig, add_arguments=add_arguments,
                     apply_arguments=apply_arguments, check=check,
                     description="Arduino Mega link: io/wheels, io/power, io/relays; motion/cmd, power/relay_cmd",
                     reads=(keys.MOTOR_CMD, keys.RELAY_CMD), writes=(keys.WHEELS, keys.POWER, keys.RELAYS))
