"""Mission summary from bus messages (pure logic; `hpr up` feeds it, tests call it directly).

Energy per source (delivered minus absorbed), SOC, lifetime and the bus voltage come from
power/state (the power manager's eq. 82 accounts, 10 Hz); cross-track error statistics from
motion/state; alarms from collapse/<pack>; switch-overs from power/events.

``min_bus_v`` is the true minimum of the bus voltage — 0 V when every source was cut — over the
power states that carry a measurement (before the first io/power sample the power manager reports
all zeros); ``brownout_s`` is the mission time the bus spent below :data:`BROWNOUT_V`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common import messages as m
from common.clock import seconds

BROWNOUT_V = 5.0  # MegaMoto minimum supply voltage (thesis Table 3): below it the motor drivers drop out


@dataclass
class MissionSummary:
    distance_m: float = 0.0
    goal_reached: bool = False
    cross_track_sq_sum: float = 0.0
    cross_track_n: int = 0
    cross_track_max_m: float = 0.0
    energy_wh: dict[str, float] = field(default_factory=lambda: {s: 0.0 for s in m.SOURCES})
    soc: dict[str, float | None] = field(default_factory=lambda: {p: None for p in m.PACKS})
    soc_start: dict[str, float | None] = field(default_factory=lambda: {p: None for p in m.PACKS})
    lifetime_h: float | None = None
    alarms: list[dict] = field(default_factory=list)
    switchovers: list[dict] = field(default_factory=list)
    min_bus_v: float | None = None
    brownout_s: float = 0.0
    _bus_low_since_ns: int | None = None  # stamp of the power state that last found the bus below BROWNOUT_V
    first_stamp_ns: int | None = None
    last_stamp_ns: int = 0
    _alarmed: set[tuple[str, str]] = field(default_factory=set)

    # --- feeding ----------------------------------------------------------------------
    def _stamp(self, ns: int) -> None:
        if self.first_stamp_ns is None:
            self.first_stamp_ns = ns
        self.last_stamp_ns = max(self.last_stamp_ns, ns)

    def on_motion(self, s: m.MotionState) -> None:
        self._stamp(s.stamp)
        self.distance_m = max(self.distance_m, s.distance_m)
        if s.mode == "driving":
            self.cross_track_sq_sum += s.cross_track_m ** 2
            self.cross_track_n += 1
            self.cross_track_max_m = max(self.cross_track_max_m, s.cross_track_m)
        self.goal_reached = self.goal_reached or s.goal_reached

    def on_power_state(self, s: m.PowerState) -> None:
        """SOC, lifetime, bus voltage and energy per source as the power manager accounts them (eq. 82)."""
        self._stamp(s.stamp)
        for name in m.SOURCES:
            src: m.SourceState = getattr(s, name)
            self.energy_wh[name] = src.energy_wh - src.energy_in_wh
        measured = s.bus_v > 0.0 or any(getattr(s, name).voltage > 0.0 for name in m.SOURCES)
        if measured or self.min_bus_v is not None:
            self.min_bus_v = s.bus_v if self.min_bus_v is None else min(self.min_bus_v, s.bus_v)
            if self._bus_low_since_ns is not None and s.stamp > self._bus_low_since_ns:
                self.brownout_s += seconds(s.stamp - self._bus_low_since_ns)  # low since the previous state
            self._bus_low_since_ns = s.stamp if s.bus_v < BROWNOUT_V else None
        for pack in m.PACKS:
            soc = getattr(s, pack).soc
            if soc is not None:
                if self.soc_start[pack] is None:
                    self.soc_start[pack] = soc
                self.soc[pack] = soc
        if s.lifetime_h is not None:
            self.lifetime_h = s.lifetime_h

    def on_collapse(self, a: m.CollapseAlarm) -> None:
        for method, raised in (("ann", a.alarm), ("vt", a.vt_alarm), ("ct", a.ct_alarm)):
            if raised and (a.pack, method) not in self._alarmed:
                self._alarmed.add((a.pack, method))
                self.alarms.append({"pack": a.pack, "method": method, "t_s": round(self.mission_time(a.stamp), 2),
                                    "soc_cc": round(a.soc_cc, 4)})

    def on_event(self, e: m.Event) -> None:
        if e.kind == "switched":  # power manager: make-before-break switch to the backup pack completed
            self.switchovers.append({"t_s": round(self.mission_time(e.stamp), 2), "text": e.text})

    # --- results ----------------------------------------------------------------------
    def mission_time(self, stamp_ns: int | None = None) -> float:
        if self.first_stamp_ns is None:
            return 0.0
        return seconds((stamp_ns if stamp_ns is not None else self.last_stamp_ns) - self.first_stamp_ns)

    @property
    def cross_track_rms_m(self) -> float:
        return math.sqrt(self.cross_track_sq_sum / self.cross_track_n) if self.cross_track_n else 0.0

    def as_dict(self, *, real_time_factor: float, restarts: dict[str, int]) -> dict:
        return {
            "mission_time_s": round(self.mission_time(), 2),
            "distance_m": round(self.distance_m, 2),
            "cross_track_rms_m": round(self.cross_track_rms_m, 4),
            "cross_track_max_m": round(self.cross_track_max_m, 4),
            "energy_wh": {k: round(v, 3) for k, v in self.energy_wh.items()},
            "soc": {k: (round(v, 4) if v is not None else None) for k, v in self.soc.items()},
            "lifetime_h": round(self.lifetime_h, 3) if self.lifetime_h is not None else None,
            "alarms": self.alarms,
            "switchovers": self.switchovers,
            "min_bus_v": round(self.min_bus_v, 3) if self.min_bus_v is not None else None,
            "brownout_s": round(self.brownout_s, 2),
            "real_time_factor": round(real_time_factor, 2),
            "restarts": dict(restarts),
            "goal_reached": self.goal_reached,
        }


def format_text(d: dict) -> str:
    """The human-readable summary `hpr up` prints."""
    soc = ", ".join(f"{k} {v * 100:.1f} %" if v is not None else f"{k} –" for k, v in d["soc"].items())
    energy = ", ".join(f"{k} {round(v, 2) + 0.0:.2f} Wh" for k, v in d["energy_wh"].items())
    alarms = ", ".join(f"{a['pack']}/{a['method']} at {a['t_s']:.0f} s" for a in d["alarms"]) or "none"
    life = "–" if d["lifetime_h"] is None else (f"{d['lifetime_h']:.2f} h (active + backup pack, eq. 83)"
                                                if d["lifetime_h"] < 1000 else "> 1000 h (the packs are barely used)")
    minv = f"{d['min_bus_v']:.2f} V" if d["min_bus_v"] is not None else "–"
    rows = [
        ("goal reached", "yes" if d["goal_reached"] else "NO"),
        ("mission time", f"{d['mission_time_s']:.1f} s"),
        ("distance", f"{d['distance_m']:.1f} m"),
        ("cross-track error", f"RMS {d['cross_track_rms_m']:.3f} m, max {d['cross_track_max_m']:.3f} m"),
        ("energy per source", energy),
        ("state of charge", soc),
        ("lifetime estimate", life),
        ("alarms", alarms),
        ("switch-overs", str(len(d["switchovers"]))),
        ("minimum bus voltage", minv),
        ("bus below 5 V", f"{d.get('brownout_s', 0.0):.1f} s"),
        ("real-time factor", f"{d['real_time_factor']:.1f}x"),
        ("restarts", ", ".join(f"{k} {v}" for k, v in d["restarts"].items() if v) or "none"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
