"""[sim] section of the robot TOML (deploy/robot.toml) and the `hpr run sim` flags that override it."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator

from common.config import ConfigError, StrictModel, parse_initial_soc
from common.keys import check_id
from models.supercap import rating_warning
from services.sim.faults import MAX_TIME_S, FaultError, parse_fault
from services.sim.plant import PlantConfig


class SimConfig(StrictModel):
    speed: float | Literal["max"] = Field(
        default="max", description="'max' = lockstep as fast as possible; a float = real-time factor")
    group_steps_per_wake: int = Field(default=4, ge=1, le=10, description=(
        "at a set speed under --together (devices = bus): steps run per wake-up, the later ones early by up "
        "to (n-1)·Δ/speed; a step's commands are still applied before the next (docs/performance.md)"))
    answer_timeout_s: float = Field(default=0.05, gt=0.0, le=10.0,
                                    description="lockstep: wall wait for the motor command answering a step")
    first_answer_timeout_s: float = Field(default=2.0, gt=0.0, le=60.0,
                                          description="lockstep: longer wait until motion's first answer (its warm-up)")
    wait_for_motion: bool = Field(default=True, description="lockstep: wait for hpr/<robot>/health/motion first")
    wait_also: list[str] = Field(default_factory=list, max_length=32, description=(
        "lockstep: also wait for these services' health tokens (hpr up names the whole stack: each then "
        "sees the run from its first step)"))
    motion_timeout_s: float = Field(default=10.0, ge=0.0, le=3600.0,
                                    description="how long to wait for motion's liveliness before free-running")
    duration_s: float | None = Field(default=None, gt=0.0, le=MAX_TIME_S,
                                     description="stop after this much simulated time")
    relay_period_s: float = Field(default=0.1, gt=0.0, le=10.0, description="io/relays also at 10 Hz (docs/bus.md)")
    state_dir: Path | None = Field(default=None, description="plant snapshots: a restarted sim resumes (snapshot.py)")
    snapshot_steps: int = Field(default=100, ge=1, le=1_000_000, description="snapshot every 1 s of simulated time")
    clock_period_s: float = Field(default=0.1, gt=0.0, le=10.0,
                                  description="sim/clock period; services also follow the stamped io/* samples")
    watchdog_s: float = Field(default=0.2, gt=0.0, le=10.0,
                              description="motor-command watchdog, as the firmware's (hpr_config.h: 200 ms)")
    faults: list[str] = Field(default_factory=list, description="fault specs, see services/sim/faults.py")
    devices: Literal["bus", "emulated"] = Field(
        default="bus", description="bus: publish io/* and gps/*; emulated: drive the serial-device emulators")
    arduino_link: str = Field(default="/tmp/hpr-arduino", description="emulated Arduino pty symlink")
    midg_link: str = Field(default="/tmp/hpr-midg", description="emulated MIDG II pty symlink")
    plant: PlantConfig = PlantConfig()

    @field_validator("speed")
    @classmethod
    def _speed(cls, v: float | str) -> float | str:
        if isinstance(v, float) and not (0.0 < v <= 1000.0 and math.isfinite(v)):
            raise ValueError("speed must be 'max' or a real-time factor in (0, 1000]")
        return v

    @field_validator("faults")
    @classmethod
    def _faults(cls, v: list[str]) -> list[str]:
        for spec in v:
            parse_fault(spec)  # raises FaultError (a ValueError) with the offending spec
        return v

    @property
    def lockstep(self) -> bool:
        return self.speed == "max"

    def config_warnings(self) -> list[str]:
        """Settings that validate but are physically doubtful (``hpr config check`` prints them)."""
        plant = self.plant
        parts = plant.sources.split("+")
        out = []
        if "sc" in parts and "fc" in parts:
            fc_v = plant.fuel_cell.no_load_v
            w = rating_warning(plant.supercap, fc_v,
                               f"sources = {plant.sources!r} with the fuel cell's {fc_v:g} V no-load")
            if w is not None:
                out.append(f"plant.{w}")
        return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--speed", help="'max' (lockstep, as fast as possible) or a real-time factor, e.g. 1.0")
    p.add_argument("--sources", choices=["battery", "battery+sc", "battery+fc", "battery+sc+fc"],
                   help="initial relay configuration (thesis Table 10)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND:start=S[,duration=D][,k=v]",
                   help="inject a fault (repeatable), e.g. gps_outage:start=30,duration=10")
    p.add_argument("--seed", type=int, help="noise seed (a lockstep run is bit-for-bit repeatable)")
    p.add_argument("--initial-soc", action="append", default=[], metavar="PACK=SOC",
                   help="initial state of charge, e.g. battery1=0.15 (repeatable)")
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    p.add_argument("--no-wait-motion", action="store_true", help="do not wait for the motion service")
    p.add_argument("--wait-for", action="append", default=[], metavar="SERVICE",
                   help="lockstep: also wait for this service's liveliness before the first step (repeatable)")
    p.add_argument("--answer-timeout", type=float, help="lockstep wall wait per step for motion's answer [s]")
    p.add_argument("--devices", choices=["bus", "emulated"], help="emulated: serve the Arduino/MIDG II emulators")
    p.add_argument("--state-dir", help="keep plant snapshots here; a restarted sim resumes from the last one")
    p.add_argument("--device-dir", metavar="DIR",
                   help="with --devices emulated: put the pty symlinks at DIR/arduino and DIR/midg")


def apply_arguments(cfg: SimConfig, args: argparse.Namespace) -> SimConfig:
    data = cfg.model_dump()
    plant = data["plant"]
    if args.speed is not None:
        if args.speed == "max":
            data["speed"] = "max"
        else:
            try:
                data["speed"] = float(args.speed)
            except ValueError:
                raise ConfigError(f"--speed {args.speed!r}: expected 'max' or a number") from None
    if args.sources:
        plant["sources"] = args.sources
    if args.seed is not None:
        plant["seed"] = args.seed
    for item in args.initial_soc:
        name, soc = parse_initial_soc(item)
        plant[f"soc_{name}"] = soc
    if args.duration is not None:
        data["duration_s"] = args.duration
    if args.no_wait_motion:
        data["wait_for_motion"] = False
    if args.answer_timeout is not None:
        data["answer_timeout_s"] = args.answer_timeout
    for name in getattr(args, "wait_for", []):
        try:
            data["wait_also"] = [*data["wait_also"], check_id(name, "--wait-for")]
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    if args.devices:
        data["devices"] = args.devices
    if getattr(args, "state_dir", None):
        data["state_dir"] = args.state_dir
    if args.device_dir:
        from pathlib import Path

        d = Path(args.device_dir)
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--device-dir {d}: {exc.strerror}") from None
        data["arduino_link"] = str(d / "arduino")
        data["midg_link"] = str(d / "midg")
    data["faults"] = list(data["faults"]) + list(args.fault)
    try:
        for spec in args.fault:
            parse_fault(spec)
        return SimConfig.model_validate(data)
    except FaultError as exc:
        raise ConfigError(str(exc)) from None
    except ValueError as exc:  # pydantic ValidationError
        from pydantic import ValidationError

        from common.config import format_error

        if isinstance(exc, ValidationError):
            raise ConfigError(format_error("command line", "sim", exc)) from None
        raise ConfigError(str(exc)) from None
