"""Mission summary from bus messages (pure logic; `hpr up` feeds it, tests call it directly).

Energy per source (delivered minus absorbed), SOC, lifetime and the bus voltage come from
power/state (the power manager's eq. 82 accounts, 10 Hz); cross-track error statistics from
motion/state; alarms from collapse/<pack>; switch-overs from power/events.

``min_bus_v`` is the true minimum of the bus voltage — 0 V when every source was cut — over the
power states that carry a measurement (before the first io/power sample the power manager reports
all zeros); ``brownout_s`` is the mission time the bus spent below :data:`BROWNOUT_V`.

From io/power (100 Hz): which source carried the load when (``carriers``: the source that delivered
most of the charge in each :data:`CARRIER_BLOCK_S` block, runs of equal blocks merged), and the bus
voltage around each switch-over: its mean over the :data:`SWITCH_WINDOW_S` before the power manager
began the make-before-break sequence, the minimum from then until :data:`SWITCH_WINDOW_S` after
the switch completed, and the mean over that last second (``bus_before_v``, ``bus_min_v``,
``bus_after_v``; ``dip_v`` = before − min). Each alarm carries the power manager's SOC of the pack
when it arrived (the Coulomb count the robot itself holds, eq. 1).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from common import messages as m
from common.clock import seconds
from common.formatting import LIFETIME_SHOWN_MAX_H, lifetime
from models.supercap import RATED_V as SUPERCAP_RATED_V  # thesis Table 6: 24 V

BROWNOUT_V = 5.0  # MegaMoto minimum supply voltage (thesis Table 3): below it the motor drivers drop out
# Around a switch-over: 1 s is ≥ 100 power samples (100 Hz, docs/bus.md) on either side, far longer than
# the relay sequence (relay feedback within 200 ms, services/power_manager/switchover.py)
SWITCH_WINDOW_S = 1.0
CARRIER_BLOCK_S = 1.0  # who carried the load, decided per second of mission time
CARRIER_MIN_A = 0.05  # a block in which no source delivered this much on average: the robot stood still
CARRIER_MIN_S = 5.0  # a shorter run (a supercapacitor's acceleration burst, a pause) joins the run before it
NAMES = {"battery1": "battery 1", "battery2": "battery 2", "supercap": "the supercapacitor",
         "fuel_cell": "the fuel cell"}
# A run whose mission progress (motion/state ``progress``, the reference's arc length) has not grown for this
# much mission time ends (`hpr up`): the reference waits when the robot falls [motion] max_lead_m = 2 m
# behind, so a robot that moves at all at the 0.6 m/s of a mission catches up within seconds; the longest
# standstill of a healthy run, the fuel cell's 30 s start-up, is carried by the battery while driving.
STALL_S = 60.0
OVERVOLTAGE_GAP_S = 1.0  # supercapacitor over-voltage samples this close together are one episode
METHODS = {"ann": "ANN (FFT + neural network, Algorithm 1)", "vt": "VT baseline (terminal voltage < 22 V)",
           "ct": "CT baseline (Coulomb-counted SOC ≤ 10 %)"}


def _shares(q: dict[str, float]) -> dict[str, float]:
    """Each source's share of the charge delivered in a carrier segment, in %."""
    total = sum(q.values())
    return {k: round(100.0 * v / total, 1) if total > 0 else 0.0 for k, v in q.items()}


@dataclass
class _Switch:
    """Bus voltage around one switch-over while it is being observed."""

    start_ns: int
    before_v: float | None
    min_v: float | None
    end_ns: int | None = None
    after: list[float] = field(default_factory=list)
    record: dict | None = None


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
    min_bus_ns: int | None = None  # stamp of the power state that holds it
    brownout_s: float = 0.0
    _bus_low_since_ns: int | None = None  # stamp of the power state that last found the bus below BROWNOUT_V
    first_stamp_ns: int | None = None
    last_stamp_ns: int = 0
    _alarmed: set[tuple[str, str]] = field(default_factory=set)
    carriers: list[dict] = field(default_factory=list)
    _block: int | None = None
    _block_q: dict[str, float] = field(default_factory=dict)
    _recent: deque = field(default_factory=deque)  # (stamp ns, bus V) of the last 2·SWITCH_WINDOW_S
    _switch: _Switch | None = None
    progress: float = -1.0  # motion/state progress (0…1 along the mission), the largest seen
    progress_ns: int | None = None  # stamp of the motion/state that last moved it on
    motion_mode: str = ""
    motion_reason: str = ""  # motion's stale_reason while idle or stale
    _connected: dict[str, bool] = field(default_factory=dict)  # relay closed, per source (power/state)
    operator: list[dict] = field(default_factory=list)  # operator commands the power manager carried out
    overvoltage: list[dict] = field(default_factory=list)  # supercapacitor above its rating: from, to, max V

    # --- feeding ----------------------------------------------------------------------
    def set_origin(self, ns: int) -> None:
        """Mission time counts from ``ns`` (the simulator's step 0), not from the first message folded."""
        if self.first_stamp_ns is None or ns < self.first_stamp_ns:
            self.first_stamp_ns = ns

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
        if s.progress > self.progress or self.progress_ns is None:
            self.progress, self.progress_ns = max(self.progress, s.progress), s.stamp
        self.motion_mode, self.motion_reason = s.mode, s.stale_reason

    def stalled_s(self) -> float:
        """Mission time since the mission last progressed (0 once the goal is reached or before motion/state)."""
        if self.goal_reached or self.progress_ns is None:
            return 0.0
        return seconds(self.last_stamp_ns - self.progress_ns)

    def stall(self) -> dict:
        """Where the run stopped progressing and what motion said then (summary key ``stall``)."""
        return {"since_s": round(self.mission_time(self.progress_ns), 2), "mode": self.motion_mode,
                "reason": self.motion_reason, "progress": round(max(self.progress, 0.0), 4)}

    def on_power_state(self, s: m.PowerState) -> None:
        """SOC, lifetime, bus voltage and energy per source as the power manager accounts them (eq. 82)."""
        self._stamp(s.stamp)
        for name in m.SOURCES:
            src: m.SourceState = getattr(s, name)
            self.energy_wh[name] = src.energy_wh - src.energy_in_wh
            self._connected[name] = src.connected
        measured = s.bus_v > 0.0 or any(getattr(s, name).voltage > 0.0 for name in m.SOURCES)
        if measured or self.min_bus_v is not None:
            if self.min_bus_v is None or s.bus_v < self.min_bus_v:
                self.min_bus_v, self.min_bus_ns = s.bus_v, s.stamp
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

    def on_power_sample(self, s: m.PowerSample) -> None:
        """io/power at 100 Hz: who carries the load, and the bus voltage around a switch-over."""
        self._stamp(s.stamp)
        block = int(self.mission_time(s.stamp) // CARRIER_BLOCK_S)
        if block != self._block:
            self._close_block()
            self._block = block
        for name in m.SOURCES:  # a source behind an open relay carries nothing: its reading is sensor noise
            amps = max(getattr(s, name).current, 0.0) if self._connected.get(name, True) else 0.0
            self._block_q[name] = self._block_q.get(name, 0.0) + amps
        self._block_q["_n"] = self._block_q.get("_n", 0.0) + 1.0
        self._recent.append((s.stamp, s.bus_v))
        while self._recent and s.stamp - self._recent[0][0] > 2 * SWITCH_WINDOW_S * 1e9:
            self._recent.popleft()
        v_sc = s.supercap.voltage
        if v_sc > SUPERCAP_RATED_V and self._connected.get("supercap", True):
            t = self.mission_time(s.stamp)
            ov = self.overvoltage[-1] if self.overvoltage else None
            if ov is None or t - ov["to_s"] > OVERVOLTAGE_GAP_S:
                self.overvoltage.append({"from_s": round(t, 2), "to_s": round(t, 2), "max_v": round(v_sc, 2)})
            else:
                ov["to_s"], ov["max_v"] = round(t, 2), max(ov["max_v"], round(v_sc, 2))
        sw = self._switch
        if sw is not None and s.stamp >= sw.start_ns:
            sw.min_v = s.bus_v if sw.min_v is None else min(sw.min_v, s.bus_v)
            if sw.end_ns is not None and s.stamp > sw.end_ns:
                sw.after.append(s.bus_v)
                if s.stamp - sw.end_ns >= SWITCH_WINDOW_S * 1e9:
                    self._close_switch()

    def _close_block(self) -> None:
        n = self._block_q.pop("_n", 0.0)
        if self._block is None or n == 0.0:
            self._block_q.clear()
            return
        total = sum(self._block_q.values())
        name = max(self._block_q, key=lambda k: self._block_q[k]) if total / n >= CARRIER_MIN_A else "none"
        t0, t1 = self._block * CARRIER_BLOCK_S, min((self._block + 1) * CARRIER_BLOCK_S, self.mission_time())
        last = self.carriers[-1] if self.carriers else None
        if last is None or last["source"] != name:
            last = {"source": name, "from_s": t0, "to_s": t1, "_q": dict.fromkeys(m.SOURCES, 0.0)}
            self.carriers.append(last)
        last["to_s"] = t1
        for k in m.SOURCES:
            last["_q"][k] += self._block_q.get(k, 0.0)
        self._block_q.clear()

    def on_collapse(self, a: m.CollapseAlarm) -> None:
        for method, raised in (("ann", a.alarm), ("vt", a.vt_alarm), ("ct", a.ct_alarm)):
            if raised and (a.pack, method) not in self._alarmed:
                self._alarmed.add((a.pack, method))
                soc = self.soc.get(a.pack)
                self.alarms.append({"pack": a.pack, "method": method, "t_s": round(self.mission_time(a.stamp), 2),
                                    "soc_cc": round(a.soc_cc, 4), "soc": None if soc is None else round(soc, 4),
                                    "voltage": round(a.voltage, 3)})

    def on_event(self, e: m.Event) -> None:
        if (e.kind == "transition" and e.data.get("kind") == "configure") or e.kind == "soc_reset":
            self.operator.append({"t_s": round(self.mission_time(e.stamp), 2), "kind": e.kind, "text": e.text})
        if e.kind == "transition" and e.data.get("kind") == "switch":  # make-before-break begins
            self._close_switch()
            before = [v for t, v in self._recent if e.stamp - SWITCH_WINDOW_S * 1e9 <= t < e.stamp]
            during = [v for t, v in self._recent if t >= e.stamp]
            self._switch = _Switch(e.stamp, sum(before) / len(before) if before else None,
                                   min(during) if during else None)
        elif e.kind == "switched":  # power manager: make-before-break switch to the backup pack completed
            rec = {"t_s": round(self.mission_time(e.stamp), 2), "text": e.text,
                   "from": str(e.data.get("from", "")), "to": str(e.data.get("to", "")),
                   "bus_before_v": None, "bus_min_v": None, "bus_after_v": None, "dip_v": None, "duration_s": None}
            self.switchovers.append(rec)
            sw = self._switch
            if sw is None or sw.end_ns is not None:  # the beginning went unseen: watch from here
                sw = self._switch = _Switch(e.stamp, None, None)
            sw.end_ns, sw.record = e.stamp, rec
            sw.after = [v for t, v in self._recent if t > e.stamp]
            for t, v in self._recent:
                if t >= sw.start_ns:
                    sw.min_v = v if sw.min_v is None else min(sw.min_v, v)

    def _close_switch(self) -> None:
        sw, self._switch = self._switch, None
        if sw is None or sw.record is None:
            return
        r = sw.record
        r["duration_s"] = round(seconds(sw.end_ns - sw.start_ns), 3) if sw.end_ns is not None else None
        r["bus_before_v"] = None if sw.before_v is None else round(sw.before_v, 3)
        r["bus_min_v"] = None if sw.min_v is None else round(sw.min_v, 3)
        r["bus_after_v"] = round(sum(sw.after) / len(sw.after), 3) if sw.after else None
        if sw.before_v is not None and sw.min_v is not None:
            r["dip_v"] = round(max(sw.before_v - sw.min_v, 0.0), 3)

    # --- results ----------------------------------------------------------------------
    def mission_time(self, stamp_ns: int | None = None) -> float:
        if self.first_stamp_ns is None:
            return 0.0
        return seconds((stamp_ns if stamp_ns is not None else self.last_stamp_ns) - self.first_stamp_ns)

    @property
    def cross_track_rms_m(self) -> float:
        return math.sqrt(self.cross_track_sq_sum / self.cross_track_n) if self.cross_track_n else 0.0

    def finish(self) -> None:
        """Fold what is still open (the last carrier block, a switch-over seen less than a window ago)."""
        self._close_block()
        self._block = None
        self._close_switch()

    def carrier_runs(self) -> list[dict]:
        """The carrier segments with runs shorter than :data:`CARRIER_MIN_S` folded into a neighbour, the
        shortest first: into both neighbours when they are the same source (a burst inside a run), else into
        the longer one; then equal neighbours merged."""
        runs = [{**c, "_q": dict(c["_q"])} for c in self.carriers]

        def dur(r: dict) -> float:
            return r["to_s"] - r["from_s"]

        def fold(into: int, lo: int, hi: int) -> None:
            keep = runs[into]
            keep["from_s"], keep["to_s"] = runs[lo]["from_s"], runs[hi]["to_s"]
            for r in runs[lo : hi + 1]:
                if r is not keep:
                    for k, v in r["_q"].items():
                        keep["_q"][k] += v
            runs[lo : hi + 1] = [keep]

        while len(runs) > 1:
            k = min(range(len(runs)), key=lambda n: dur(runs[n]))
            if dur(runs[k]) >= CARRIER_MIN_S:
                break
            left, right = k - 1, k + 1
            if left >= 0 and right < len(runs) and runs[left]["source"] == runs[right]["source"]:
                fold(left, left, right)
            elif right >= len(runs) or (left >= 0 and dur(runs[left]) >= dur(runs[right])):
                fold(left, left, k)
            else:
                fold(right, k, right)
        k = 1
        while k < len(runs):
            if runs[k]["source"] == runs[k - 1]["source"]:
                fold(k - 1, k - 1, k)
            else:
                k += 1
        return runs

    def energy_share(self) -> dict[str, float]:
        """Each source's share of the energy delivered to the bus (net of what it absorbed), in %."""
        out = {k: max(v, 0.0) for k, v in self.energy_wh.items()}
        total = sum(out.values())
        return {k: (100.0 * v / total if total > 0 else 0.0) for k, v in out.items()}

    def as_dict(self, *, real_time_factor: float, restarts: dict[str, int]) -> dict:
        self.finish()
        return {
            "mission_time_s": round(self.mission_time(), 2),
            "distance_m": round(self.distance_m, 2),
            "cross_track_rms_m": round(self.cross_track_rms_m, 4),
            "cross_track_max_m": round(self.cross_track_max_m, 4),
            "energy_wh": {k: round(v, 3) for k, v in self.energy_wh.items()},
            "energy_share_pct": {k: round(v, 1) for k, v in self.energy_share().items()},
            "soc": {k: (round(v, 4) if v is not None else None) for k, v in self.soc.items()},
            "soc_start": {k: (round(v, 4) if v is not None else None) for k, v in self.soc_start.items()},
            "carriers": [{"source": c["source"], "from_s": round(c["from_s"], 1), "to_s": round(c["to_s"], 1),
                          "share_pct": _shares(c["_q"])} for c in self.carrier_runs()],
            "lifetime_h": round(self.lifetime_h, 3) if self.lifetime_h is not None else None,
            "alarms": self.alarms,
            "switchovers": self.switchovers,
            "min_bus_v": round(self.min_bus_v, 3) if self.min_bus_v is not None else None,
            "min_bus_t_s": None if self.min_bus_ns is None else round(self.mission_time(self.min_bus_ns), 2),
            "brownout_s": round(self.brownout_s, 2),
            "real_time_factor": round(real_time_factor, 2),
            "restarts": dict(restarts),
            "goal_reached": self.goal_reached,
            "operator": self.operator,
            "supercap_overvoltage": self.overvoltage,
        }


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100.0 * x:.1f} %"


def _span(a: float, b: float) -> str:
    return f"{a:.0f}–{b:.0f} s"


def _at(a: dict) -> str:
    return f"at {a['t_s']:.0f} s" + (f" (SOC {_pct(a['soc'])})" if a.get("soc") is not None else "")


def _verdict(a: dict) -> str:
    """The thesis's verdict on an alarm by the SOC it came at: true (10 % down to 7 %), false, late."""
    if a.get("soc") is None:
        return ""
    from services.collapse_detector.detect import alarm_class  # thesis §4.1 bands, docs/models.md

    return {"TA": "a true alarm, in the 10–7 % band", "FA": "a false alarm, above 10 %",
            "LA": "a late alarm, below 7 %"}[alarm_class(a["soc"])]


def _alarm_text(d: dict) -> str:
    by_pack: dict[str, list[dict]] = {}
    for a in d["alarms"]:
        by_pack.setdefault(a["pack"], []).append(a)
    parts = []
    for pack, items in by_pack.items():
        cells = [f"{a['method'].upper()} {_at(a)}" for a in items]
        parts.append(f"{pack}: " + ", ".join(cells))
    return "; ".join(parts) or "none"


def _switch_text(w: dict) -> str:
    where = f"{w.get('from') or '?'} → {w.get('to') or '?'} at {w['t_s']:.0f} s"
    if w.get("bus_before_v") is None or w.get("bus_min_v") is None:
        return where
    dip = w.get("dip_v") or 0.0
    return (f"{where}, bus {w['bus_before_v']:.2f} V before, minimum {w['bus_min_v']:.2f} V, "
            f"{w['bus_after_v']:.2f} V after" if w.get("bus_after_v") is not None else
            f"{where}, bus {w['bus_before_v']:.2f} V before, minimum {w['bus_min_v']:.2f} V") + (
            f" (dip {dip:.2f} V)" if dip >= 0.01 else " (no dip)")


def story(d: dict) -> list[str]:
    """What happened, in plain words and in time order, from the summary dict."""
    timed: list[tuple[float, int, str]] = []  # (mission time, order among equal whole seconds, text)
    start = d.get("soc_start", {})
    alarms = d["alarms"]
    from services.sim.faults import describe, parse_fault

    faults = [parse_fault(spec) for spec in d.get("faults", [])]  # checked before the run started
    for f in faults:
        timed.append((f.start_s, 0, f"{f.start_s:.0f} s: injected {describe(f, start=False)}."))
    if d.get("stopped") == "stalled" and d.get("stall"):
        st = d["stall"]
        said = f"; motion {st['mode']}: {st['reason']}" if st.get("reason") else f"; motion {st['mode']}"
        from services.sim.faults import blocks_mission

        active = [f for f in faults if f.start_s <= st["since_s"] + STALL_S and f.permanent]
        why = [f"{describe(f)} — {blocks_mission(f)}" for f in active if blocks_mission(f)] or [
            describe(f) for f in active]
        timed.append((d["mission_time_s"], 4, f"{d['mission_time_s']:.0f} s: the run ended: no progress along the "
                      f"mission since {st['since_s']:.0f} s ({100 * st['progress']:.1f} % done{said})."
                      + (f" Cause: {'; '.join(why)}; the fault was given no duration." if why else "")))
    seen: set[str] = set()
    for c in d.get("carriers", []):
        name = c["source"]
        span = _span(c["from_s"], c["to_s"])
        if name == "none":
            timed.append((c["from_s"], 3, f"{span}: no source delivered current (the robot stood still)."))
            continue
        share = c.get("share_pct", {})
        rest = [f"{NAMES.get(k, k)} {v:.0f} %" for k, v in sorted(share.items(), key=lambda kv: -kv[1])
                if k != name and v >= 5.0]
        text = (f"{span}: {NAMES.get(name, name)} carried the load ({share.get(name, 0.0):.0f} % of the current"
                + (", " + ", ".join(rest) if rest else "") + ")")
        if start.get(name) is not None and name not in seen:
            text += f", starting at {_pct(start[name])} SOC"
        seen.add(name)
        timed.append((c["from_s"], 3, text + "."))
    for pack in dict.fromkeys(a["pack"] for a in alarms):
        own = {a["method"]: a for a in alarms if a["pack"] == pack}
        ann = own.get("ann")
        others = [f"the {METHODS[k]} alarmed {_at(a)}" + (f": {_verdict(a)}" if _verdict(a) else "")
                  for k, a in own.items() if k != "ann"]
        if ann is not None:
            who = NAMES.get(pack, pack)
            verdict = f": {_verdict(ann)}" if _verdict(ann) else ""
            timed.append((ann["t_s"], 1, f"{ann['t_s']:.0f} s: the collapse detector's ANN saw {who}'s terminal "
                          f"voltage start to collapse ({ann['voltage']:.2f} V, SOC {_pct(ann.get('soc'))}) and "
                          f"raised the alarm{verdict}." + (f" For comparison, {'; '.join(others)}." if others else "")))
        elif others:
            first = min(a["t_s"] for a in own.values())
            timed.append((first, 1, f"{NAMES.get(pack, pack)}: no ANN alarm; {'; '.join(others)} (baselines only: "
                          "the power manager switches on the ANN's alarm)."))
    for w in d["switchovers"]:
        line = (f"{w['t_s']:.0f} s: the power manager switched from {NAMES.get(w.get('from', ''), w.get('from'))} to "
                f"{NAMES.get(w.get('to', ''), w.get('to'))} make-before-break (the backup's relay closed before the "
                "primary's opened")
        if w.get("duration_s") is not None:
            line += f", {1000 * w['duration_s']:.0f} ms from the first relay command to done"
        line += ")"
        if w.get("bus_before_v") is not None and w.get("bus_min_v") is not None:
            dip = w.get("dip_v") or 0.0
            line += (f"; the bus went from {w['bus_before_v']:.2f} V to a minimum of {w['bus_min_v']:.2f} V"
                     + (f" and {w['bus_after_v']:.2f} V after" if w.get("bus_after_v") is not None else "")
                     + (f": a {dip:.2f} V dip" if dip >= 0.01 else ": no dip"))
            if w["bus_min_v"] >= BROWNOUT_V:
                line += ", the wheels never lost power"
        timed.append((w["t_s"], 2, line + "."))
    for op in d.get("operator", []):  # power manager events: "configure: set-sources A → B: target …"
        what = op["text"].split(": target ")[0].removeprefix("configure: ")
        said = f"the operator commanded {what}" if op["kind"] != "soc_reset" else f"the operator reset {what}"
        timed.append((op["t_s"], 2, f"{op['t_s']:.0f} s: {said}."))
    for ov in d.get("supercap_overvoltage", []):
        timed.append((ov["from_s"], 3, f"{_span(ov['from_s'], ov['to_s'])}: the supercapacitor's terminal voltage "
                      f"rose to {ov['max_v']:.1f} V, above its {SUPERCAP_RATED_V:.0f} V rating (thesis Table 6): "
                      "over-voltage ages it."))
    lines = [text for _, _, text in sorted(timed, key=lambda x: (math.floor(x[0]), x[1]))]
    share = d.get("energy_share_pct", {})
    used = [(k, v) for k, v in d["energy_wh"].items() if abs(v) >= 0.005]
    if used:
        total = sum(max(v, 0.0) for v in d["energy_wh"].values())
        lines.append("Energy delivered to the bus: " + ", ".join(
            f"{NAMES.get(k, k)} {v:.2f} Wh " + ("(absorbed)" if v < 0 else f"({share.get(k, 0.0):.0f} %)")
            for k, v in used) + f"; {total:.2f} Wh in all.")
    if d["lifetime_h"] is not None:
        lines.append(f"Lifetime estimate {d['lifetime_h']:.2f} h: what is left in the pack in use and in the backup, "
                     "at the rate the pack in use has been losing SOC since it took over (eq. 83)."
                     if d["lifetime_h"] < LIFETIME_SHOWN_MAX_H else f"Lifetime estimate {lifetime(d['lifetime_h'])}.")
    return lines


def table_rows(d: dict) -> list[tuple[str, str, str]]:
    """The summary's table: (figure, value, where it comes from), for `hpr up` and `hpr report` alike."""
    soc = ", ".join(f"{k} {v * 100:.1f} %" if v is not None else f"{k} –" for k, v in d["soc"].items())
    share = d.get("energy_share_pct", {})
    energy = ", ".join(f"{k} {round(v, 2) + 0.0:.2f} Wh" + (" (absorbed)" if round(v, 2) < 0 else
                                                           f" ({share[k]:.0f} %)" if k in share else "")
                       for k, v in d["energy_wh"].items())
    life = lifetime(d["lifetime_h"]) + (" (active + backup pack, eq. 83)" if d["lifetime_h"] is not None
                                        and d["lifetime_h"] < LIFETIME_SHOWN_MAX_H else "")
    minv = "–" if d["min_bus_v"] is None else f"{d['min_bus_v']:.2f} V" + (
        f" at {d['min_bus_t_s']:.1f} s" if d.get("min_bus_t_s") is not None else "")
    stopped = {"duration": " (stopped at --duration)", "wall-timeout": " (stopped at --wall-timeout)",
               "interrupted": " (interrupted)",
               "stalled": f" (stopped: no progress for {STALL_S:.0f} s)"}.get(d.get("stopped", ""), "")
    switches = "; ".join(_switch_text(w) for w in d["switchovers"])
    return [
        ("goal reached", "yes" if d["goal_reached"] else
         "not yet (the run ended at --duration)" if d.get("stopped") == "duration" else
         "NO (no progress: see what happened)" if d.get("stopped") == "stalled" else "NO", "motion/state goal_reached"),
        ("mission time", f"{d['mission_time_s']:.1f} s{stopped}",
         "first to last stamp folded, up to the mission's end"),
        ("distance", f"{d['distance_m']:.1f} m", "motion/state distance_m (the robot's odometry)"),
        ("cross-track error", f"RMS {d['cross_track_rms_m']:.3f} m, max {d['cross_track_max_m']:.3f} m",
         "motion/state cross_track_m while driving"),
        ("energy per source", energy, "power/state: the power manager's eq. 82 account, delivered − absorbed"),
        ("state of charge", soc, "power/state: the power manager's Coulomb count (eq. 1), at the end"),
        ("lifetime estimate", life, "power/state lifetime_h (eq. 83), the last one"),
        ("alarms", _alarm_text(d), "collapse/<pack>: each method's first alarm, SOC from power/state"),
        ("switch-overs", f"{len(d['switchovers'])}" + (f": {switches}" if switches else ""),
         "power/events 'switched'; the bus from io/power around it"),
        ("minimum bus voltage", minv, "power/state bus_v (10 Hz) over the whole run"),
        ("bus below 5 V", f"{d.get('brownout_s', 0.0):.1f} s", "power/state bus_v < 5 V (thesis Table 3)"),
        ("real-time factor", f"{d['real_time_factor']:.1f}x", "simulated s per wall s (sim/clock)"),
        ("restarts", ", ".join(f"{k} {v}" for k, v in d["restarts"].items() if v) or "none", "hpr up's supervisor"),
    ]


def format_text(d: dict) -> str:
    """The human-readable summary `hpr up` prints: a table, then what happened in plain words."""
    rows = [(k, v) for k, v, _src in table_rows(d)]
    width = max(len(k) for k, _ in rows)
    table = "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
    told = story(d)
    return table + ("\n\nwhat happened\n" + "\n".join(f"  - {x}" for x in told) if told else "")


def progress_text(mission_s: float, soc: dict[str, float | None], distance_m: float, real_time_factor: float) -> str:
    """`hpr up`'s progress line, each figure named: mission time, SOC per pack, distance, pace."""
    packs = ", ".join(f"{NAMES.get(k, k)} {v * 100:.1f} %" for k, v in soc.items() if v is not None)
    return (f"mission time {mission_s:7.1f} s | SOC {packs or '–'} | distance {distance_m:6.1f} m"
            f" | {real_time_factor:5.1f}× real time")
