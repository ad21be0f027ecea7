"""[io_bridge] section: the Arduino Mega port, the link timing, the motor drive and the sensor calibration."""

from __future__ import annotations

from pydantic import Field

from common.config import StrictModel
from services.io_bridge import calibration as cal


class IoBridgeConfig(StrictModel):
    port: str = Field(default="/dev/hpr-arduino", description="device path (udev symlink) or pyserial URL")
    baudrate: int = Field(default=115200, description="hpr_config.h HPR_BAUD")
    reset_wait_s: float = Field(default=2.0, ge=0.0, le=10.0,
                                description="opening the port resets the Mega; its bootloader waits ≈1–2 s")
    handshake_retry_s: float = Field(default=0.25, gt=0.0, le=5.0)
    watchdog_ms: int = Field(default=200, ge=20, le=10_000, description="no fresh motor command ⇒ motors to zero")
    link_timeout_ms: int = Field(default=1000, ge=100, le=60_000, description="firmware: host silent ⇒ stop, zero")
    sensor_period_ms: int = Field(default=10, ge=5, le=100, description="100 Hz sensor frames (Δ = 0.01 s)")
    heartbeat_period_s: float = Field(default=0.2, gt=0.0, le=10.0)
    sensor_timeout_s: float = Field(default=0.5, gt=0.0, le=10.0, description="no SENSORS this long ⇒ re-handshake")
    reopen_period_s: float = Field(default=1.0, gt=0.0, le=3600.0)
    relay_period_s: float = Field(default=0.1, gt=0.0, le=10.0,
                                  description="io/relays at 10 Hz and on change (like the sim)")
    nominal_bus_v: float = Field(default=24.0, gt=0.0, le=60.0, description="PMDC rated 24 V (thesis Table 1)")
    min_bus_v: float = Field(default=5.0, ge=0.0, le=60.0, description="MegaMoto minimum supply 5 V (thesis Table 3)")
    max_duty: float = Field(default=1.0, gt=0.0, le=1.0)
    motor_invert_left: bool = Field(default=False, description="swap the left motor's direction (wiring)")
    motor_invert_right: bool = Field(default=False, description="swap the right motor's direction (wiring)")
    sim_steps: bool = Field(default=False, description="WheelSpeeds.step = device t_ms / sensor period "
                                                       "(emulated board on the simulator's step clock)")
    calibration: cal.Calibration = cal.Calibration()
