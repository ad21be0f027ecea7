"""gps: the MIDG II INS/GPS driver.

Reads the MIDG II serial port (device path or pyserial URL; reopened after an unplug) on the
runner's reader thread; the service loop parses the mBin frames (services/gps/midg.py) and publishes:

- ``gps/fix``      GpsFix       LLA solution (NAV_PV, or GPS_PV as fallback) with fix validity
- ``gps/enu``      EnuPosition  the same position in ENU about the configured origin / first fix
- ``gps/heading``  Heading      NAV_SENSOR yaw converted to ENU (rad, counter-clockwise from East)

It subscribes to nothing.
"""

from __future__ import annotations

import argparse
import time

from common import keys
from common.runner import ServiceContext, ServiceDef
from services.gps import midg
from services.gps.config import BAUDRATES, GpsConfig
from services.gps.solution import GpsSolver
from services.io_bridge.serial_port import Data, Lost, Opened, PortEvent, SerialPort, check_present


def main(ctx: ServiceContext) -> None:
    cfg: GpsConfig = ctx.config or GpsConfig()
    fix_pub = ctx.publisher(keys.GPS_FIX)
    enu_pub = ctx.publisher(keys.GPS_ENU)
    heading_pub = ctx.publisher(keys.GPS_HEADING)
    reader = midg.MidgReader()
    solver = GpsSolver(cfg)
    last_frame = [0.0]

    def on_bytes(data: bytes) -> None:
        frames = reader.feed(data)
        if frames:
            last_frame[0] = time.monotonic()
        for frame in frames:
            ctx.counters["frame:" + frame.name] += 1
            try:
                msg = midg.decode(frame)
            except midg.PayloadError:
                ctx.counters["bad_payload"] += 1
                continue
            if msg is None:
                continue
            out = solver.handle(msg, time.monotonic())
            if out.origin_set:
                f = solver.frame
                ctx.event("origin", f"ENU origin set to the first valid fix {f.lat0_deg:.7f}, {f.lon0_deg:.7f}, "
                                    f"{f.alt0_m:.2f} m", lat=f.lat0_deg, lon=f.lon0_deg, alt=f.alt0_m)
            if out.fix is not None:
                out.fix.stamp = ctx.clock.now_ns()
                fix_pub.put(out.fix)
            if out.enu is not None:
                out.enu.stamp = ctx.clock.now_ns()
                enu_pub.put(out.enu)
            if out.heading is not None:
                out.heading.stamp = ctx.clock.now_ns()
                heading_pub.put(out.heading)

    def on_port(ev: PortEvent) -> None:
        if isinstance(ev, Data):
            on_bytes(ev.data)
        elif isinstance(ev, Opened):
            ctx.event("port", f"opened {cfg.port} at {cfg.baudrate} Bd")
        elif isinstance(ev, Lost):
            ctx.event("port", f"lost {cfg.port}: {ev.reason}", level="warning")

    port = SerialPort(cfg.port, cfg.baudrate, reopen_period_s=cfg.reopen_period_s,
                      read_timeout_s=cfg.read_timeout_s, name="gps")

    def health() -> None:
        st = reader.stats
        ctx.counters["frames"] = st.frames
        ctx.counters["checksum_rejected"] = st.rejected
        ctx.counters["bytes_skipped"] = st.bytes_skipped
        ctx.counters["port_opens"] = port.opens
        ctx.counters["port_losses"] = port.losses
        ctx.counters["out_of_range"] = solver.counters.out_of_range
        ctx.counters["no_origin"] = solver.counters.no_origin
        if not port.is_open:
            ctx.state, ctx.message = "error", port.last_error or f"{cfg.port} not open"
        elif time.monotonic() - last_frame[0] > cfg.stale_s:
            ctx.state, ctx.message = "stale", f"no MIDG frame for {cfg.stale_s:.1f} s"
        else:
            ctx.state, ctx.message = "ok", ""

    ctx.reader(port.read, on_port, name="midg")
    ctx.every(1.0, health, sim_time=False)
    ctx.on_close(port.close)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", help="MIDG II device path or pyserial URL (overrides [gps] port)")
    p.add_argument("--baudrate", type=int, choices=BAUDRATES, help="serial speed (overrides [gps] baudrate)")
    p.add_argument("--origin", metavar="LAT,LON,H", help="ENU origin (overrides [gps] origin; default first fix)")


def parse_origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, h = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--origin {text!r}: expected LAT,LON,H in degrees, degrees, metres") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -1000 <= h <= 20000):
        raise ValueError(f"--origin {text!r}: out of range (lat ±90, lon ±180, h −1000…20000 m)")
    return lat, lon, h


def apply_arguments(cfg: GpsConfig, args: argparse.Namespace) -> GpsConfig:
    from common.config import ConfigError

    updates: dict = {}
    if args.port:
        updates["port"] = args.port
    if args.baudrate:
        updates["baudrate"] = args.baudrate
    if args.origin:
        try:
            updates["origin"] = parse_origin(args.origin)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    return cfg.model_copy(update=updates)


def check(cfg: GpsConfig, _robot_config: object) -> None:
    check_present(cfg.port, "[gps] port")


SERVICE = ServiceDef(name="gps", main=main, config_model=GpsConfig, add_arguments=add_arguments,
                     apply_arguments=apply_arguments, check=check,
                     description="MIDG II INS/GPS driver: gps/fix, gps/enu, gps/heading",
                     writes=(keys.GPS_FIX, keys.GPS_ENU, keys.GPS_HEADING))
