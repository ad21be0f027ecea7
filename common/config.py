"""Robot configuration: one TOML file per robot, one section per service, pydantic-validated.

Errors are one line naming the file, the field and what is allowed, e.g.
``deploy/robot.toml: motion.gpc.lam: Input should be greater than 0 (got -1)``.
CLI flags override the file (``--set section.field=value`` or a service's own flags).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.keys import check_id

C = TypeVar("C", bound=BaseModel)


class ConfigError(Exception):
    """A configuration problem, with a one-line message for the user."""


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


def load(path: str | Path | None = None, overrides: list[str] | None = None) -> RobotConfig:
    """Load and validate the robot TOML (or defaults when no file is given)."""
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
    for item in overrides or []:
        apply_override(data, item)
    try:
        cfg = RobotConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_error(source, "", exc)) from None
    cfg.source = source
    check_id(cfg.robot.id, "robot id")
    return cfg


def apply_override(data: dict[str, Any], item: str) -> None:
    """Apply ``a.b.c=value`` (value parsed as TOML, else taken as a string)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected section.field=value")
    dotted, value = item.split("=", 1)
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
