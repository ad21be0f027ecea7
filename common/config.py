"""Robot configuration: one TOML file per robot, one section per service, pydantic-validated.

Errors are one line naming the file, the field and what is allowed, e.g.
``deploy/robot.toml: motion.gpc.lam: Input should be greater than 0 (got -1)``.
CLI flags override the file (``--set section.field=value`` or a service's own flags). An override
must name a known section (``robot``, ``bus`` or a service) and a field of its model: the section it
touches is validated at load time, so ``--set nosuch.x=1`` or ``--set motion.nosuch=1`` is an error
for every command, not only for the service that owns the section.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.keys import check_id
from common.messages import PACKS

C = TypeVar("C", bound=BaseModel)


class ConfigError(Exception):
    """A configuration problem, with a one-line message for the user."""


def parse_initial_soc(item: str, flag: str = "--initial-soc") -> tuple[str, float]:
    """``PACK=SOC`` with a known pack and 0 ≤ SOC ≤ 1: the one parser of every ``--initial-soc``."""
    name, eq, value = item.partition("=")
    if not eq or name not in PACKS:
        raise ConfigError(f"{flag} {item!r}: expected {'=SOC or '.join(PACKS)}=SOC")
    try:
        soc = float(value)
    except ValueError:
        raise ConfigError(f"{flag} {item!r}: {value!r} is not a number") from None
    if not 0.0 <= soc <= 1.0:  # NaN fails too
        raise ConfigError(f"{flag} {item!r}: SOC must be in [0, 1]")
    return name, soc


# Geodetic coordinates (WGS-84, degrees) and the altitudes the MIDG II reports (as common/messages.py GpsFix).
Latitude = Annotated[float, Field(ge=-90.0, le=90.0)]
Longitude = Annotated[float, Field(ge=-180.0, le=180.0)]
Altitude = Annotated[float, Field(ge=-1000.0, le=20000.0)]
GeodeticPoint = tuple[Latitude, Longitude, Altitude]
# A covariance/variance entry: finite (allow_inf_nan=False) and positive, bounded so that products in
# the filters (P·Fᵀ, Q sums) stay far from float overflow: 1e6 is 2500× the largest wheel-speed
# variance the robot can show ((20 rad/s)², thesis Table 1).
Variance = Annotated[float, Field(gt=0.0, le=1e6)]


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_assignment=True)


class RobotSection(StrictModel):
    id: str = Field(default="r1", pattern=r"^[A-Za-z0-9_\-]+$")
    name: str = "hybrid-power robot"


class BusSection(StrictModel):
    rendezvous: str = Field(default="tcp/127.0.0.1:7447", description="endpoint every peer listens on/connects to")
    zenoh_config: Path | None = Field(default=None, description="Zenoh JSON5 config file (overrides the default)")
    clock: Literal["wall", "sim"] = "wall"
    future_margin_s: float = Field(default=1.0, gt=0.0, le=3600.0,
                                   description="reject samples stamped further ahead of the receiver's clock "
                                               "(common/bus.py FUTURE_MARGIN_S; above sim.clock_period_s)")


class RobotConfig(BaseModel):
    """The whole file: common sections typed here, service sections validated by each service."""

    model_config = ConfigDict(extra="allow")
    robot: RobotSection = RobotSection()
    bus: BusSection = BusSection()

    source: str = Field(default="<defaults>", exclude=True)

    def raw_section(self, name: str) -> dict[str, Any]:
        extra = self.model_extra or {}
        value = extra.get(name, {})
        if not isinstance(value, dict):
            raise ConfigError(f"{self.source}: [{name}] must be a table")
        return value

    def section(self, name: str, model: type[C]) -> C:
        return validate_section(self.raw_section(name), model, self.source, name)


def format_error(source: str, prefix: str, exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(x) for x in (prefix, *err.get("loc", ())) if x != "")
    got = err.get("input")
    got_s = "" if isinstance(got, dict) or got is None else f" (got {got!r})"
    return f"{source}: {loc}: {err.get('msg')}{got_s}"


def validate_section(raw: dict[str, Any], model: type[C], source: str, prefix: str) -> C:
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(format_error(source, prefix, exc)) from None


def default_path() -> Path | None:
    env = os.environ.get("HPR_CONFIG")
    return Path(env) if env else None


COMMON_SECTIONS = ("robot", "bus")


def service_section_model(name: str) -> type[BaseModel] | None:
    """The config model of service ``name``; raises :class:`ConfigError` for a name that is no service."""
    from common.cli import load_service, service_names  # import-light: services are found on disk

    if name not in service_names():
        raise ConfigError(f"unknown section {name!r} (allowed: {', '.join([*COMMON_SECTIONS, *service_names()])})")
    return load_service(name).config_model


def load(path: str | Path | None = None, overrides: list[str] | None = None,
         section_model: Callable[[str], type[BaseModel] | None] = service_section_model) -> RobotConfig:
    """Load and validate the robot TOML (or defaults when no file is given).

    Each service section an override touches is validated with ``section_model(name)`` (by default
    the service's own config model).
    """
    p = Path(path) if path else default_path()
    data: dict[str, Any] = {}
    source = "<defaults>"
    if p is not None:
        source = str(p)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{p}: no such file") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    touched: dict[str, str] = {}
    for item in overrides or []:
        touched.setdefault(apply_override(data, item), item)
    try:
        cfg = RobotConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_error(source, "", exc)) from None
    cfg.source = source
    check_id(cfg.robot.id, "robot id")
    for name, item in touched.items():
        if name in COMMON_SECTIONS:
            continue  # validated with RobotConfig above
        try:
            model = section_model(name)
        except ConfigError as exc:
            raise ConfigError(f"--set {item!r}: {exc}") from None
        if model is not None:
            validate_section(cfg.raw_section(name), model, f"{source} with --set", name)
    return cfg


def apply_override(data: dict[str, Any], item: str) -> str:
    """Apply ``a.b.c=value`` (value parsed as TOML, else taken as a string); returns the section ``a``."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected section.field=value")
    dotted, value = item.split("=", 1)
    if "." not in dotted or any(not p.strip() for p in dotted.split(".")):
        raise ConfigError(f"--set {item!r}: expected section.field=value")
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value
    node = data
    parts = dotted.strip().split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {item!r}: {part} is not a table")
    node[parts[-1]] = parsed
    return parts[0]
