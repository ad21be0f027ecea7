"""Key-expression layout ``hpr/<robot>/<producer>/<topic>`` — the only place key strings live.

A :class:`Topic` pairs a key suffix with the message model carried on it. Suffixes may hold
``{pack}`` or ``{service}`` placeholders (``collapse/{pack}``, ``{service}/diagnostics``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from common import messages as m

ROOT = "hpr"
_ID = re.compile(r"^[A-Za-z0-9_\-]+$")


@dataclass(frozen=True)
class Topic:
    suffix: str
    model: type[m.Message]

    def key(self, robot: str, **params: str) -> str:
        """Concrete key for ``robot`` (placeholders filled from ``params``)."""
        check_id(robot, "robot id")
        for name, value in params.items():
            check_id(value, name)
        return f"{ROOT}/{robot}/{self.suffix.format(**params)}"

    def pattern(self, robot: str = "*") -> str:
        """Key expression matching every instance of this topic (placeholders → ``*``)."""
        return f"{ROOT}/{robot}/" + re.sub(r"\{[a-z_]+\}", "*", self.suffix)


def check_id(value: str, what: str) -> str:
    if not _ID.match(value):
        raise ValueError(f"{what} {value!r} must match [A-Za-z0-9_-]+ (it is part of a Zenoh key)")
    return value


# Hardware side: published by io_bridge/gps on the robot, by sim on one host.
WHEELS = Topic("io/wheels", m.WheelSpeeds)
POWER = Topic("io/power", m.PowerSample)
RELAYS = Topic("io/relays", m.RelayState)
GPS_FIX = Topic("gps/fix", m.GpsFix)
GPS_ENU = Topic("gps/enu", m.EnuPosition)
GPS_HEADING = Topic("gps/heading", m.Heading)
# Commands and state.
MOTOR_CMD = Topic("motion/cmd", m.MotorCommand)
MOTION_STATE = Topic("motion/state", m.MotionState)
MISSION = Topic("motion/mission", m.MissionPath)
RELAY_CMD = Topic("power/relay_cmd", m.RelayCommand)
POWER_STATE = Topic("power/state", m.PowerState)
POWER_EVENTS = Topic("power/events", m.Event)
COLLAPSE = Topic("collapse/{pack}", m.CollapseAlarm)
SIM_CLOCK = Topic("sim/clock", m.Clock)
# Per-service health.
DIAGNOSTICS = Topic("{service}/diagnostics", m.Diagnostics)
EVENTS = Topic("{service}/events", m.Event)

ALL_TOPICS: tuple[Topic, ...] = (
    WHEELS, POWER, RELAYS, GPS_FIX, GPS_ENU, GPS_HEADING, MOTOR_CMD, MOTION_STATE, MISSION,
    RELAY_CMD, POWER_STATE, POWER_EVENTS, COLLAPSE, SIM_CLOCK, DIAGNOSTICS, EVENTS,
)


def health_token(robot: str, service: str) -> str:
    """Liveliness token key of a running service."""
    return f"{ROOT}/{check_id(robot, 'robot id')}/health/{check_id(service, 'service')}"


def health_pattern(robot: str = "*") -> str:
    return f"{ROOT}/{robot}/health/*"


def everything(robot: str = "*") -> str:
    return f"{ROOT}/{robot}/**"


def query_key(robot: str, service: str, name: str) -> str:
    """Key of a service's queryable (e.g. ``power_manager/cmd``)."""
    return f"{ROOT}/{check_id(robot, 'robot id')}/{check_id(service, 'service')}/{name}"


def topic_for_key(key: str) -> Topic | None:
    """The topic a concrete key belongs to (None for keys outside the layout)."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        return None
    rest = parts[2:]
    for topic in ALL_TOPICS:
        sp = topic.suffix.split("/")
        if len(sp) == len(rest) and all(a.startswith("{") or a == b for a, b in zip(sp, rest, strict=True)):
            return topic
    return None
