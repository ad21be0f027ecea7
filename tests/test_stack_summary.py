"""The mission summary folds bus messages as documented (pure logic, no bus)."""

from __future__ import annotations

import pytest

from common import messages as m
from services.stack.summary import MissionSummary, format_text
from tests.examples import SOURCE_STATE, examples


def test_summary_from_messages():
    ex = {type(x): x for x in examples()}
    s = MissionSummary()
    ms = ex[m.MotionState]
    for i, ct in enumerate([0.1, 0.3, 0.2]):
        s.on_motion(ms.model_copy(update={"stamp": (i + 1) * 10**9, "cross_track_m": ct, "distance_m": 5.0 * i}))
    s.on_motion(ms.model_copy(update={"stamp": 4 * 10**9, "mode": "done", "goal_reached": True, "cross_track_m": 9}))
    ps = ex[m.PowerState]
    b1 = SOURCE_STATE.model_copy(update={"soc": 0.9, "energy_wh": 12.0, "energy_in_wh": 2.0})
    s.on_power_state(ps.model_copy(update={"stamp": 2 * 10**9, "battery1": b1, "bus_v": 23.1, "lifetime_h": 2.5}))
    s.on_power_state(ps.model_copy(update={"stamp": 3 * 10**9, "battery1": b1.model_copy(update={"soc": 0.8}),
                                           "bus_v": 24.0, "lifetime_h": None}))
    alarm = ex[m.CollapseAlarm].model_copy(update={"stamp": 3 * 10**9, "vt_alarm": True})
    s.on_collapse(alarm)
    s.on_collapse(alarm)  # latched: counted once
    s.on_event(ex[m.Event].model_copy(update={"kind": "switched", "stamp": 4 * 10**9}))
    d = s.as_dict(real_time_factor=20.0, restarts={"motion": 1})
    assert d["goal_reached"] and d["distance_m"] == 10.0 and d["mission_time_s"] == 3.0
    assert abs(d["cross_track_rms_m"] - ((0.01 + 0.09 + 0.04) / 3) ** 0.5) < 1e-4  # "done" samples excluded
    assert d["cross_track_max_m"] == 0.3
    assert d["energy_wh"]["battery1"] == 10.0 and d["soc"]["battery1"] == 0.8 and d["lifetime_h"] == 2.5
    assert d["min_bus_v"] == 23.1 and len(d["alarms"]) == 1 and d["alarms"][0]["method"] == "vt"
    assert len(d["switchovers"]) == 1
    text = format_text(d)
    assert "goal reached" in text and "motion 1" in text and "2.50 h" in text


def test_min_bus_v_is_the_true_minimum_and_brownout_time_is_counted():
    ex = {type(x): x for x in examples()}
    ps = ex[m.PowerState]
    zero = SOURCE_STATE.model_copy(update={"voltage": 0.0, "current": 0.0})
    s = MissionSummary()
    # before any io/power the power manager reports all zeros: no measurement yet
    s.on_power_state(ps.model_copy(update={"stamp": 10**9, "bus_v": 0.0, "battery1": zero, "battery2": zero,
                                           "supercap": zero, "fuel_cell": zero}))
    assert s.min_bus_v is None
    volts = [24.0, 23.5, 0.0, 0.0, 0.4, 23.0, 4.9, 24.0]  # every relay cut for 3 states, then a dip under 5 V
    for i, v in enumerate(volts):
        s.on_power_state(ps.model_copy(update={"stamp": (2 + i) * 10**9, "bus_v": v}))
    d = s.as_dict(real_time_factor=1.0, restarts={})
    assert d["min_bus_v"] == 0.0
    assert d["brownout_s"] == 3.0 + 1.0  # 0.0 V at 4 s until 23.0 V at 7 s, 4.9 V at 8 s until 24 V at 9 s
    assert "bus below 5 V" in format_text(d) and "4.0 s" in format_text(d)


def _sample(t_s: float, bus_v: float, **currents: float) -> m.PowerSample:
    r = {s: m.SourceReading(voltage=bus_v, current=currents.get(s, 0.0)) for s in m.SOURCES}
    return m.PowerSample(stamp=int(round(t_s * 1e9)), seq=0, bus_v=bus_v, load_a=sum(currents.values()), **r)


def test_carriers_switch_over_dip_and_the_story():
    """Who carried the load per second, the bus around a make-before-break switch, the plain-words story."""
    ex = {type(x): x for x in examples()}
    s = MissionSummary()
    ps = ex[m.PowerState]
    s.on_power_state(ps.model_copy(update={"stamp": 10**7, "battery1": SOURCE_STATE.model_copy(update={"soc": 0.11}),
                                           "battery2": SOURCE_STATE.model_copy(update={"soc": 1.0})}))
    k = 1
    for _ in range(600):  # 0.01–6 s: the fuel cell, with the primary delivering a little
        s.on_power_sample(_sample(k / 100, 28.0, fuel_cell=2.0, battery1=0.2))
        k += 1
    for j in range(800):  # 6–14 s: the primary, with a 1 s burst from the supercapacitor (folded into its run)
        burst = 300 <= j < 400
        s.on_power_sample(_sample(k / 100, 21.4, battery1=0.5 if burst else 2.2, supercap=3.0 if burst else 0.0))
        k += 1
    t_begin = k / 100
    s.on_power_state(ps.model_copy(update={"stamp": int(t_begin * 1e9),
                                           "battery1": SOURCE_STATE.model_copy(update={"soc": 0.076})}))
    s.on_collapse(ex[m.CollapseAlarm].model_copy(update={"stamp": int(t_begin * 1e9), "pack": "battery1",
                                                         "alarm": True, "vt_alarm": False, "ct_alarm": False,
                                                         "voltage": 21.37}))
    s.on_event(ex[m.Event].model_copy(update={"stamp": int(t_begin * 1e9), "kind": "transition",
                                              "data": {"kind": "switch"}}))
    for v in (21.4, 19.0, 21.0, 24.0):  # during the make-before-break: a dip to 19 V
        s.on_power_sample(_sample(k / 100, v, battery1=1.1, battery2=1.1))
        k += 1
    s.on_event(ex[m.Event].model_copy(update={"stamp": int(k / 100 * 1e9), "kind": "switched",
                                              "data": {"from": "battery1", "to": "battery2"}}))
    for _ in range(600):  # the backup alone, 24.5 V
        s.on_power_sample(_sample(k / 100, 24.5, battery2=2.2))
        k += 1
    d = s.as_dict(real_time_factor=1.0, restarts={})
    assert [c["source"] for c in d["carriers"]] == ["fuel_cell", "battery1", "battery2"]
    fc = d["carriers"][0]
    assert (fc["from_s"], fc["to_s"]) == (0.0, 6.0) and d["carriers"][1]["share_pct"]["supercap"] > 0
    assert fc["share_pct"]["fuel_cell"] == pytest.approx(100 * 2 / 2.2, abs=0.05)
    w = d["switchovers"][0]
    assert (w["from"], w["to"]) == ("battery1", "battery2")
    assert w["bus_before_v"] == pytest.approx(21.4) and w["bus_min_v"] == 19.0 and w["dip_v"] == pytest.approx(2.4)
    assert w["bus_after_v"] == pytest.approx(24.5) and w["duration_s"] == pytest.approx(0.04)
    assert d["alarms"][0]["soc"] == 0.076
    text = format_text(d)
    lines = text.split("what happened\n", 1)[1].splitlines()
    # the sample's every source reads the bus voltage: the supercapacitor's 28 V is over its 24 V rating
    over = lines.pop(1)
    assert over == ("  - 0–6 s: the supercapacitor's terminal voltage rose to 28.0 V, above its 24 V rating "
                    "(thesis Table 6): over-voltage ages it.")
    assert lines[0].startswith("  - 0–6 s: the fuel cell carried the load (91 % of the current, battery 1 9 %)")
    assert "starting at 11.0 % SOC" in lines[1]
    assert "ANN saw battery 1's terminal voltage start to collapse (21.37 V, SOC 7.6 %)" in lines[2]
    assert "a true alarm, in the 10–7 % band" in lines[2]
    assert "switched from battery 1 to battery 2 make-before-break" in lines[3] and "a 2.40 V dip" in lines[3]
    assert "battery 2 carried the load" in lines[4]


def test_operator_commands_are_in_what_happened():
    ex = {type(x): x for x in examples()}
    s = MissionSummary()
    s.on_motion(ex[m.MotionState].model_copy(update={"stamp": 10**9}))
    s.on_event(ex[m.Event].model_copy(update={
        "stamp": 17 * 10**9, "kind": "transition", "data": {"kind": "configure"},
        "text": "configure: set-sources battery+sc+fc → battery+fc: target S1 battery1 + S4 fuel_cell"}))
    s.on_event(ex[m.Event].model_copy(update={"stamp": 21 * 10**9, "kind": "soc_reset",
                                              "text": "battery2: SOC reset to 1.0000 by operator (was 0.9000)"}))
    told = [x for x in format_text(s.as_dict(real_time_factor=1.0, restarts={})).splitlines() if "operator" in x]
    assert told == ["  - 16 s: the operator commanded set-sources battery+sc+fc → battery+fc.",
                    "  - 20 s: the operator reset battery2: SOC reset to 1.0000 by operator (was 0.9000)."]
