"""Mission progress that survives a restart of the motion service.

The robot does not go back to the start of its mission because its motion process crashed: the
reference point's arc length, the robot's projection on the path and the odometry pose are saved
atomically (temp file + rename) a few times a second and restored when the same mission (name,
waypoints, speed) is loaded again. Odometry heading (eq. 54) is only relative, so without this a
restarted service would steer with a wrong heading.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from services.motion.mission import Mission

FILE = "motion-progress.json"


def mission_id(m: Mission) -> str:
    h = hashlib.sha256()
    h.update(f"{m.name}|{m.speed_m_s}|{m.goal_tolerance_m}|{m.laps}|".encode())
    h.update(m.waypoints.round(6).tobytes())
    return h.hexdigest()[:16]


@dataclass
class Progress:
    mission: str
    s_ref: float
    s_robot: float
    x: float
    y: float
    theta: float
    distance: float
    done: bool
    stamp: int


def save(state_dir: Path, p: Progress) -> None:
    state_dir.mkdir(parents=True, exist_ok=True)
    path = state_dir / FILE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(asdict(p)))
    os.replace(tmp, path)


def load(state_dir: Path, mission: Mission) -> Progress | None:
    """Saved progress of ``mission`` (None when absent, for another mission, or unreadable)."""
    path = state_dir / FILE
    try:
        p = Progress(**json.loads(path.read_text()))
    except (FileNotFoundError, json.JSONDecodeError, TypeError, ValueError):
        return None
    return p if p.mission == mission_id(mission) else None
