"""[gps] section: the MIDG II port and how its solution becomes gps/fix, gps/enu, gps/heading."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from common.config import GeodeticPoint, StrictModel
from common.geodesy import EnuFrame


class GpsConfig(StrictModel):
    port: str = Field(default="/dev/hpr-midg", description="device path or pyserial URL (socket://, loop://, …)")
    baudrate: int = Field(default=115200, description="MIDG II: 115200 8N1, 57600…9600 configurable (docs/midg2.md)")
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
