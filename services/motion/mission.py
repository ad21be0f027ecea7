"""Missions: a path of ENU waypoints (or lat/lon points), a desired speed and a goal tolerance, and a
time-parameterised reference point moving along it (the (x_des, y_des) of IOSFL, eq. 68–69).

Mission file (JSON)::

    {"name": "parking-loop", "frame": "enu",               # or "lla"
     "origin": {"lat_deg": 25.31, "lon_deg": 55.49, "alt_m": 0.0},   # lla only (default: test site)
     "waypoints": [[e, n], …],                              # lla: [[lat, lon], …] or [[lat, lon, alt], …]
     "speed_m_s": 0.6, "goal_tolerance_m": 0.5, "laps": 1}

Lat/lon points go to ENU about the origin by WGS-84 (thesis eq. 70–73, ``common.geodesy``).

The reference advances at the desired speed along the arc length s(t) = v_des·t; it waits when the
robot falls more than ``max_lead_m`` behind (so a robot held back — stale inputs, a slope — does not
end up cutting corners to catch up a reference far ahead). The mission is done when the reference
has reached the end and the robot is within the goal tolerance of the last point.
"""

from __future__ import annotations

import bisect
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from common.geodesy import DEFAULT_ORIGIN, EnuFrame
from common.messages import MissionPath, Waypoint

DEFAULT_MISSION = "default.json"


class MissionError(ValueError):
    """A bad mission file or message (one line naming what and where)."""


@dataclass(frozen=True)
class Mission:
    name: str
    waypoints: np.ndarray  # (n, 2) ENU metres
    speed_m_s: float
    goal_tolerance_m: float = 0.5
    laps: int = 1

    def __post_init__(self) -> None:
        w = self.waypoints
        if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 2:
            raise MissionError(f"mission {self.name!r}: needs at least 2 waypoints [e, n]")
        if not np.all(np.isfinite(w)):
            raise MissionError(f"mission {self.name!r}: waypoints must be finite numbers")
        if not (math.isfinite(self.speed_m_s) and 0.0 < self.speed_m_s <= 5.0):
            raise MissionError(f"mission {self.name!r}: speed_m_s must be in (0, 5], got {self.speed_m_s}")
        if not (math.isfinite(self.goal_tolerance_m) and self.goal_tolerance_m > 0.0):
            raise MissionError(f"mission {self.name!r}: goal_tolerance_m must be > 0")
        if self.laps < 1:
            raise MissionError(f"mission {self.name!r}: laps must be ≥ 1")
        if float(np.sum(np.hypot(*np.diff(w, axis=0).T))) <= 0.0:
            raise MissionError(f"mission {self.name!r}: the path has zero length")

    def to_message(self) -> MissionPath:
        return MissionPath(stamp=0, seq=0, name=self.name[:100],
                           waypoints=[Waypoint(e_m=float(e), n_m=float(n)) for e, n in self.waypoints],
                           speed_m_s=self.speed_m_s, goal_tolerance_m=self.goal_tolerance_m, laps=self.laps)

    @classmethod
    def from_message(cls, msg: MissionPath) -> Mission:
        pts = np.array([[w.e_m, w.n_m] for w in msg.waypoints], dtype=float)
        return cls(msg.name, pts, msg.speed_m_s, msg.goal_tolerance_m, msg.laps)


def parse(data: object, where: str) -> Mission:
    """Mission from decoded JSON; errors name ``where`` and the field."""
    if not isinstance(data, dict):
        raise MissionError(f"{where}: a mission is a JSON object")
    unknown = set(data) - {"name", "frame", "origin", "waypoints", "speed_m_s", "goal_tolerance_m", "laps",
                           "description"}
    if unknown:
        raise MissionError(f"{where}: unknown field(s) {', '.join(sorted(unknown))}")
    frame = data.get("frame", "enu")
    raw = data.get("waypoints")
    if not isinstance(raw, list) or len(raw) < 2:
        raise MissionError(f"{where}: waypoints must be a list of at least 2 points")
    try:
        pts = [[float(v) for v in p] for p in raw]
    except (TypeError, ValueError):
        raise MissionError(f"{where}: waypoints must be lists of numbers") from None
    if frame == "enu":
        if any(len(p) != 2 for p in pts):
            raise MissionError(f"{where}: enu waypoints are [e, n]")
        enu = np.array(pts)
    elif frame == "lla":
        o = data.get("origin")
        try:
            origin = DEFAULT_ORIGIN if o is None else EnuFrame(float(o["lat_deg"]), float(o["lon_deg"]),
                                                                 float(o.get("alt_m", 0.0)))
        except (KeyError, TypeError, ValueError):
            raise MissionError(f"{where}: origin needs lat_deg, lon_deg (and optional alt_m)") from None
        out = []
        for i, p in enumerate(pts):
            if len(p) not in (2, 3) or not (-90 <= p[0] <= 90 and -180 <= p[1] <= 180):
                raise MissionError(f"{where}: waypoint {i}: lla points are [lat_deg, lon_deg(, alt_m)] in range")
            e, n, _u = origin.lla_to_enu(p[0], p[1], p[2] if len(p) == 3 else origin.alt0_m)
            out.append([e, n])
        enu = np.array(out)
    else:
        raise MissionError(f"{where}: frame must be 'enu' or 'lla', got {frame!r}")
    try:
        return Mission(str(data.get("name", "mission")), enu, float(data.get("speed_m_s", 0.6)),
                       float(data.get("goal_tolerance_m", 0.5)), int(data.get("laps", 1)))
    except (TypeError, ValueError) as exc:
        raise MissionError(f"{where}: {exc}") from None


def load(path: str | Path | None = None) -> Mission:
    """Load a mission file, or the default mission shipped in the package when ``path`` is None."""
    if path is None:
        text = resources.files("services.motion").joinpath("missions", DEFAULT_MISSION).read_text()
        where = f"services/motion/missions/{DEFAULT_MISSION}"
    else:
        p = Path(path)
        where = str(p)
        try:
            text = p.read_text()
        except FileNotFoundError:
            raise MissionError(f"{p}: no such mission file") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionError(f"{where}: invalid JSON: {exc}") from None
    return parse(data, where)


def rounded_rectangle(width: float = 40.0, height: float = 20.0, radius: float = 4.0,
                      step: float = 0.5) -> np.ndarray:
    """A closed loop like the thesis's parking-area path (Fig. 86): starts and ends at (0, 0) heading
    east along the bottom edge, counter-clockwise; corners are arcs of ``radius``."""
    hw = width / 2.0
    pts: list[tuple[float, float]] = []

    def line(x0: float, y0: float, x1: float, y1: float) -> None:
        n = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / step))
        pts.extend((x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n) for k in range(n))

    def arc(cx: float, cy: float, a0: float) -> None:
        n = max(2, math.ceil(radius * math.pi / 2 / step))
        pts.extend((cx + radius * math.cos(a0 + math.pi / 2 * k / n), cy + radius * math.sin(a0 + math.pi / 2 * k / n))
                   for k in range(n))

    line(0.0, 0.0, hw - radius, 0.0)
    arc(hw - radius, radius, -math.pi / 2)
    line(hw, radius, hw, height - radius)
    arc(hw - radius, height - radius, 0.0)
    line(hw - radius, height, -hw + radius, height)
    arc(-hw + radius, height - radius, math.pi / 2)
    line(-hw, height - radius, -hw, radius)
    arc(-hw + radius, radius, math.pi)
    line(-hw + radius, 0.0, 0.0, 0.0)
    pts.append((0.0, 0.0))
    return np.round(np.array(pts), 4)


class PathTracker:
    """The moving reference point along a mission, and the robot's cross-track error."""

    def __init__(self, mission: Mission, max_lead_m: float = 2.0, search_m: float = 2.0) -> None:
        self.mission = mission
        pts = mission.waypoints
        if mission.laps > 1:
            pts = np.vstack([pts] + [pts[1:] if np.allclose(pts[0], pts[-1]) else pts] * (mission.laps - 1))
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        keep = seg_len > 1e-9
        self._p0 = pts[:-1][keep]
        self._d = seg[keep]
        self._len = seg_len[keep]
        self._s0 = np.concatenate([[0.0], np.cumsum(self._len)[:-1]])
        # plain lists for the per-step search (numpy call overhead dominates on a few segments)
        self._s0l = [float(v) for v in self._s0]
        self._p0l = [(float(a), float(b)) for a, b in self._p0]
        self._dl = [(float(a), float(b)) for a, b in self._d]
        self._lenl = [float(v) for v in self._len]
        self.length = float(self._len.sum())
        self.goal = pts[-1].astype(float)
        self.max_lead = max_lead_m
        self.search = search_m
        self.s_ref = 0.0
        self.s_robot = 0.0
        self.cross_track = 0.0
        self.done = False

    def point(self, s: float) -> tuple[float, float, float, float]:
        """(x, y, unit tangent x, unit tangent y) at arc length s."""
        s = min(max(s, 0.0), self.length)
        i = min(max(bisect.bisect_right(self._s0l, s) - 1, 0), len(self._lenl) - 1)
        ln = self._lenl[i]
        (x0, y0), (dx, dy) = self._p0l[i], self._dl[i]
        f = (s - self._s0l[i]) / ln
        return x0 + f * dx, y0 + f * dy, dx / ln, dy / ln

    def project(self, x: float, y: float) -> tuple[float, float]:
        """(s, distance) of the closest path point within the search window around the last projection."""
        s0, p0l, dl, lenl = self._s0l, self._p0l, self._dl, self._lenl
        lo = max(bisect.bisect_right(s0, self.s_robot - self.search) - 1, 0)
        hi = bisect.bisect_right(s0, self.s_robot + self.max_lead + self.search)
        best_d2, best_s = math.inf, 0.0
        for j in range(lo, hi):
            (x0, y0), (dx, dy), ln = p0l[j], dl[j], lenl[j]
            rx, ry = x - x0, y - y0
            f = (rx * dx + ry * dy) / (ln * ln)
            f = 0.0 if f < 0.0 else 1.0 if f > 1.0 else f
            ex, ey = rx - f * dx, ry - f * dy
            d2 = ex * ex + ey * ey
            if d2 < best_d2:
                best_d2, best_s = d2, s0[j] + f * ln
        return best_s, math.sqrt(best_d2)

    def update(self, x: float, y: float, dt: float, advance: bool = True) -> tuple[float, float, float, float]:
        """Advance the reference by dt (unless ``advance`` is False) and locate the robot at (x, y).

        Returns (x_des, y_des, ẋ_des, ẏ_des) for IOSFL (velocity zero once the reference stops).
        """
        self.s_robot, self.cross_track = self.project(x, y)
        moving = False
        if advance and not self.done and self.s_ref < self.length:
            if self.s_ref - self.s_robot < self.max_lead:
                self.s_ref = min(self.s_ref + self.mission.speed_m_s * dt, self.length)
                moving = self.s_ref < self.length
        at_goal = math.hypot(x - self.goal[0], y - self.goal[1]) <= self.mission.goal_tolerance_m
        if self.s_ref >= self.length and at_goal:
            self.done = True
        px, py, tx, ty = self.point(self.s_ref)
        v = self.mission.speed_m_s if moving else 0.0
        return px, py, v * tx, v * ty

    @property
    def progress(self) -> float:
        return min(max(self.s_ref / self.length, 0.0), 1.0)
