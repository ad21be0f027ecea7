"""MIDG II messages → gps/fix, gps/enu and gps/heading (pure logic: no I/O, no Zenoh).

- Position in any wire format (LLA, ECEF, ENU) → LLA → ECEF → ENU about the configured origin or
  the first valid fix (thesis eq. 70–73, WGS-84, common/geodesy.py).
- ENU-format positions are relative to the MIDG's own ENU reference: ``device_enu_origin`` when
  configured, else assumed to coincide with this service's origin.
- Heading: NAV_SENSOR yaw is degrees clockwise from North; ENU yaw is counter-clockwise from East,
  so yaw_enu = π/2 − radians(yaw_midg), wrapped to (−π, π].
- Source selection ``auto``: NAV_PV (the INS-filtered solution) when it is flowing, GPS_PV as the
  fallback when no NAV_PV arrived for ``gps_fallback_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from pydantic import Field, ValidationError

from common.config import GeodeticPoint, StrictModel
from common.geodesy import EnuFrame, ecef_to_lla
from common.messages import EnuPosition, GpsFix, Heading
from services.gps import midg


class GpsConfig(StrictModel):
    port: str = Field(default="/dev/hpr-midg", description="device path or pyserial URL (socket://, loop://, …)")
    baudrate: int = Field(default=115200, description="midg2-protocol.md: 115200 8N1 (57600…9600 configurable)")
    origin: GeodeticPoint | None = Field(
        default=None, description="ENU origin (lat° ±90, lon° ±180, alt −1000…20000 m); None: the first valid fix")
    device_enu_origin: GeodeticPoint | None = Field(
        default=None, description="reference of the MIDG's ENU position format, if it is configured for ENU")
    position_source: Literal["auto", "NAV_PV", "GPS_PV", "both"] = "auto"
    gps_fallback_s: float = Field(default=1.0, gt=0.0, le=3600.0,
                                  description="auto: GPS_PV used after this long without NAV_PV")
    min_fix_type: int = Field(default=2, ge=0, le=4, description="GPS_PV valid: fix-valid bit and at least this type")
    heading_min_mode: int = Field(default=7, ge=0, le=15, description="STATUS mode for a valid heading (7 = INS)")
    reopen_period_s: float = Field(default=1.0, gt=0.0, le=3600.0)
    read_timeout_s: float = Field(default=0.05, gt=0.0, le=1.0)
    stale_s: float = Field(default=1.0, gt=0.0, le=3600.0,
                           description="diagnostics 'stale' after this long without frames")

    def frame(self) -> EnuFrame | None:
        return EnuFrame(*self.origin) if self.origin else None


BAUDRATES = (115200, 57600, 38400, 19200, 9600)


def enu_yaw(midg_yaw_deg: float) -> float:
    """MIDG yaw (deg, clockwise from North) → ENU yaw (rad, counter-clockwise from East) in (−π, π]."""
    a = math.pi / 2 - math.radians(midg_yaw_deg)
    a = math.remainder(a, 2 * math.pi)
    return math.pi if a == -math.pi else a


@dataclass
class Output:
    fix: GpsFix | None = None
    enu: EnuPosition | None = None
    heading: Heading | None = None
    origin_set: bool = False


@dataclass
class Counters:
    out_of_range: int = 0
    no_origin: int = 0
    suppressed: int = 0


class GpsSolver:
    """Turns decoded MIDG messages into bus messages. ``now_s`` is any monotonic clock."""

    def __init__(self, cfg: GpsConfig) -> None:
        self.cfg = cfg
        self.frame: EnuFrame | None = cfg.frame()
        self.device_frame: EnuFrame | None = EnuFrame(*cfg.device_enu_origin) if cfg.device_enu_origin else None
        self.counters = Counters()
        self.last_gps: midg.GpsPv | None = None
        self.status: midg.Status | None = None
        self._last_nav_s: float | None = None

    def lla(self, pos: midg.Position) -> tuple[float, float, float] | None:
        """Latitude, longitude, altitude of a position in any wire format (None if it cannot be placed)."""
        if pos.fmt == midg.FMT_LLA:
            return pos.y, pos.x, pos.z           # X = longitude, Y = latitude (midg2-protocol.md)
        if pos.fmt == midg.FMT_ECEF:
            return ecef_to_lla(pos.x, pos.y, pos.z)
        ref = self.device_frame or self.frame
        if ref is None:
            return None
        return ref.enu_to_lla(pos.x, pos.y, pos.z)

    def _wanted(self, source: str, now_s: float) -> bool:
        mode = self.cfg.position_source
        if mode == "both" or mode == source:
            return True
        if mode != "auto":
            return False
        if source == "NAV_PV":
            return True
        return self._last_nav_s is None or now_s - self._last_nav_s > self.cfg.gps_fallback_s

    def handle(self, msg: midg.Decoded, now_s: float) -> Output:
        if isinstance(msg, midg.Status):
            self.status = msg
            return Output()
        if isinstance(msg, midg.NavSensor):
            valid = self.status is not None and self.status.mode >= self.cfg.heading_min_mode
            return Output(heading=Heading(stamp=0, seq=0, yaw_rad=enu_yaw(msg.yaw_deg), valid=valid))
        if isinstance(msg, midg.GpsPv):
            self.last_gps = msg
            source = "GPS_PV"
            valid = msg.fix_valid and msg.fix_type >= self.cfg.min_fix_type and msg.fix_type > 0
        else:
            self._last_nav_s = now_s
            source = "NAV_PV"
            valid = msg.pos_valid
        if not self._wanted(source, now_s):
            self.counters.suppressed += 1
            return Output()
        return self._position(source, msg, valid)

    def _position(self, source: str, msg: midg.GpsPv | midg.NavPv, valid: bool) -> Output:
        lla = self.lla(msg.pos)
        if lla is None:
            self.counters.no_origin += 1
            return Output()
        lat, lon, alt = lla
        g = self.last_gps
        try:
            fix = GpsFix(stamp=0, seq=0, lat_deg=lat, lon_deg=lon, alt_m=alt,
                         fix_type=min(g.fix_type, 4) if g else 0, satellites=g.satellites if g else 0,
                         pdop=min(g.pdop, 100.0) if g else 0.0, valid=valid, source=source,
                         gps_time_ms=msg.t_ms, accuracy_m=min(g.pos_acc_m, 1000.0) if g else 0.0)
        except ValidationError:
            self.counters.out_of_range += 1
            return Output()
        out = Output(fix=fix)
        if self.frame is None:
            if not valid:
                return out
            self.frame = EnuFrame(lat, lon, alt)
            out.origin_set = True
        e, n, u = self.frame.lla_to_enu(lat, lon, alt)
        try:
            out.enu = EnuPosition(stamp=0, seq=0, e_m=e, n_m=n, u_m=u, valid=valid, origin_lat_deg=self.frame.lat0_deg,
                                  origin_lon_deg=self.frame.lon0_deg, origin_alt_m=self.frame.alt0_m)
        except ValidationError:   # more than 1000 km from the origin: not this robot's field
            self.counters.out_of_range += 1
        return out
