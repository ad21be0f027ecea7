"""`hpr up --duration` longer than the mission: the mission is driven again, lap after lap, until the
duration ends the run (a duration shorter than the mission ends it early).

The mission's time is estimated from its path length at its cruise speed (``speed_m_s``); the robot
never drives faster than that (the motion service's speed reference), so the laps chosen cover at
least the duration. The extended mission is the same file with ``laps`` multiplied, written into the
run folder and handed to the motion service.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from common.runner import ServiceError
from services.motion import mission as missions


@dataclass(frozen=True)
class Extended:
    path: Path  # the mission file to give the motion service
    laps: int  # laps of the original file's path in it
    mission_s: float  # estimated time of the original mission (all its own laps)
    note: str  # one line for the operator


def mission_seconds(m: missions.Mission) -> float:
    """Path length of all the mission's laps at its cruise speed (a lower bound on the driving time)."""
    seg = np.hypot(*np.diff(m.waypoints, axis=0).T)
    lap_m = float(seg[seg > missions.MIN_SEGMENT_M].sum())
    return lap_m * m.laps / m.speed_m_s


def extend_for_duration(mission_file: str | None, duration_s: float | None, run_dir: Path) -> Extended | None:
    """A mission file whose laps cover ``duration_s`` (None: the mission as it is already covers it).

    Raises :class:`common.runner.ServiceError` (one line) for an unreadable mission."""
    if duration_s is None:
        return None
    try:
        return _extend(mission_file, duration_s, run_dir)
    except (missions.MissionError, OSError, ValueError) as exc:
        raise ServiceError(f"--mission: {exc}") from None


def _extend(mission_file: str | None, duration_s: float, run_dir: Path) -> Extended | None:
    m = missions.load(mission_file)
    t = mission_seconds(m)
    if t >= duration_s:
        return None
    repeat = math.ceil(duration_s / t)
    laps = min(m.laps * repeat, missions.MAX_LAPS)
    text = (resources.files("services.motion").joinpath("missions", missions.DEFAULT_MISSION).read_text()
            if mission_file is None else Path(mission_file).read_text())
    data = json.loads(text)
    data["laps"] = laps
    out = run_dir / "mission.json"
    out.write_text(json.dumps(data))
    missions.load(out)  # the bounds on laps × waypoints and path length hold for the extended one too
    note = (f"hpr up: mission {m.name!r} takes about {t:.0f} s ({m.laps} lap{'s' if m.laps > 1 else ''} at "
            f"{m.speed_m_s:g} m/s); --duration {duration_s:g} s drives it {laps // m.laps} times ({laps} laps)")
    return Extended(out, laps, t, note)
