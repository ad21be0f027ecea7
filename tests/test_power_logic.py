"""power_manager pure logic: configurations, state file, sequencing, the manager fed samples."""

from __future__ import annotations

import csv
import json
import os

import pytest
from pydantic import ValidationError

from common.messages import PowerSample
from models import coulomb
from services.power_manager.config import PowerManagerConfig
from services.power_manager.configurations import Pattern, backup_of, parse_configuration, pattern_for
from services.power_manager.manager import CommandError, PowerManager
from services.power_manager.state_store import StateStore, StoredState
from services.power_manager.switchover import Command, Finished, Note, Refused, Sequencer, SwitchSettings
from tests.conftest import REFERENCE
from tests.power_helpers import MS, alarm, relays, sample

B1, B2, SC, FC = "battery1", "battery2", "supercap", "fuel_cell"
REF = REFERENCE


def commands(actions) -> list[frozenset[str]]:
    return [a.pattern.closed for a in actions if isinstance(a, Command)]


def kinds(actions) -> list[str]:
    return [a.kind for a in actions if isinstance(a, Note)]


# --- configurations (thesis §4.4, Fig. 43; §5.2) --------------------------------------------
def test_configuration_patterns_follow_relay_mapping():
    assert pattern_for("battery", B1).closed == {B1}
    assert pattern_for("battery+sc", B1).closed == {B1, SC}
    assert pattern_for("battery+fc", B2).closed == {B2, FC}
    assert pattern_for("battery+sc+fc", B2).closed == {B2, SC, FC}
    # S1..S4 order of Fig. 43
    assert Pattern.of({B1, FC}).describe() == "S1 battery1 + S4 fuel_cell"
    assert backup_of(B1) == B2 and backup_of(B2) == B1
    # Table 10 CSV spellings are accepted
    with open(REF / "thesis-table10-lifetime.csv") as f:
        names = [row["configuration"] for row in csv.DictReader(f)]
    assert [parse_configuration(n) for n in names] == ["battery", "battery+sc", "battery+fc", "battery+sc+fc"]
    with pytest.raises(ValueError, match="unknown source configuration 'sc'"):
        parse_configuration("sc")


# --- state file -------------------------------------------------------------------------------
def _state(soc1=0.73, soc2=0.99) -> StoredState:
    return StoredState.model_validate({
        "saved_wall_ns": 1, "active_pack": "battery2", "configuration": "battery+fc",
        "packs": {"battery1": {"soc": soc1, "capacity_ah": 6.6, "collapsed": True},
                  "battery2": {"soc": soc2, "capacity_ah": 6.6, "charge_ah": 0.1}},
        "fuel_cell": {"hydrogen_g": 1.5}})


def test_state_store_roundtrip_is_atomic(tmp_path, monkeypatch):
    store = StateStore(tmp_path / "st")
    store.ensure_dir()
    assert store.load().status == "missing"
    store.save(_state())
    got = store.load()
    assert got.status == "ok" and got.state == _state()
    assert sorted(p.name for p in store.dir.iterdir()) == ["power_manager.json"]  # no temp file left

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError):
        store.save(_state(soc1=0.1))
    monkeypatch.undo()
    assert store.load().state.packs["battery1"].soc == 0.73  # the old file is intact
    assert sorted(p.name for p in store.dir.iterdir()) == ["power_manager.json"]


@pytest.mark.parametrize("content", [
    b'{"version": 1, "saved_wall_ns": 1, "active_pack": "batt',  # truncated by a crash mid-write elsewhere
    b"\x00\x00\x00\x00",
    json.dumps({**json.loads(_state().model_dump_json()), "packs": {"battery1": {"soc": 1.7, "capacity_ah": 6.6}}})
    .encode(),
    _state().model_dump_json().replace("0.73", "NaN").encode(),
    b"[]",
])
def test_corrupt_state_file_is_set_aside_and_reported(tmp_path, content):
    store = StateStore(tmp_path)
    store.path.write_bytes(content)
    got = store.load()
    assert got.status == "corrupt" and got.state is None
    assert "\n" not in got.message and str(store.path) in got.message and "moved aside" in got.message
    assert not store.path.exists()
    assert got.aside is not None and got.aside.read_bytes() == content  # kept for inspection
    # a manager given no state does not invent a full pack: SOC unknown until measured
    mgr = PowerManager(PowerManagerConfig(), got.state)
    assert mgr.socs() == {"battery1": None, "battery2": None}
    mgr.on_power(sample(10, b1=(22.8, 0.0), b2=(0.0, 0.0)))
    assert mgr.socs()["battery1"] == pytest.approx(0.5, abs=0.03) and mgr.socs()["battery2"] is None
    assert mgr.packs["battery1"].soc_source == "voltage"
    assert "soc_estimated" in kinds(mgr.take_notes())


# --- sequencer: make-before-break, timeouts, rollback, interlock ----------------------------
def started_manager(**over) -> PowerManager:
    cfg = PowerManagerConfig(initial_soc=1.0, min_dwell_s=0.0, retry_holdoff_s=1.0, **over)
    mgr = PowerManager(cfg)
    assert commands(mgr.start(0)) == [{B1}]
    acts = mgr.on_relays(relays(5, {B1}))
    assert any(isinstance(a, Finished) and a.ok for a in acts)
    mgr.on_power(sample(10, b1=(23.0, 2.0)))
    return mgr


def test_switchover_is_make_before_break():
    mgr = started_manager(debounce_count=2)
    assert commands(mgr.on_alarm(alarm(1000))) == []  # debounce: one window is not enough
    acts = mgr.on_alarm(alarm(3000))
    assert commands(acts) == [{B1, B2}]  # make: close the backup first
    assert mgr.seq.busy and mgr.state(3000 * MS).switching
    mgr.on_relays(relays(3010, {B1, B2}))
    assert mgr.seq.phase.value == "confirm"
    # the backup takes the load: bus healthy for confirm_samples (3) samples → break
    out = []
    for k in range(3):
        out += mgr.on_power(sample(3020 + 10 * k, b1=(21.0, 0.0), b2=(24.3, 2.5), bus_v=23.6))
    assert commands(out) == [{B2}]
    acts = mgr.on_relays(relays(3060, {B2}))
    assert "switched" in kinds(acts) and mgr.active_pack == B2 and not mgr.seq.busy
    assert mgr.packs[B1].collapsed and mgr.source_state(B1).health == "collapse"
    assert [set(p.closed) for p in mgr.seq.history] == [{B1}, {B1, B2}, {B2}]
    assert mgr.save_now


def test_switch_waits_for_bus_health_and_backup_current():
    mgr = started_manager(debounce_count=1)
    mgr.on_alarm(alarm(1000))
    mgr.on_relays(relays(1010, {B1, B2}))
    out = []
    for k in range(5):  # backup closed but the bus sags below 20 V: not confirmed
        out += mgr.on_power(sample(1020 + 10 * k, b1=(19.0, 1.0), b2=(19.5, 1.5), bus_v=19.0))
    for k in range(2):  # healthy but only 2 samples
        out += mgr.on_power(sample(1100 + 10 * k, b2=(24.0, 2.5), bus_v=23.5))
    out += mgr.on_power(sample(1130, b2=(24.0, 0.0), b1=(21.0, 2.0), bus_v=21.0))  # backup carries nothing
    assert commands(out) == []
    for k in range(3):
        out += mgr.on_power(sample(1140 + 10 * k, b2=(24.0, 2.5), bus_v=23.5))
    assert commands(out) == [{B2}]


def test_relay_feedback_timeout_rolls_back_and_retries():
    mgr = started_manager(debounce_count=1, max_retries=2)
    assert commands(mgr.on_alarm(alarm(1000))) == [{B1, B2}]
    mgr.on_relays(relays(1100, {B1}))  # S2 does not close
    assert mgr.tick(1150 * MS) == []  # 150 ms: still within 200 ms
    acts = mgr.tick(1201 * MS)
    assert kinds(acts)[:2] == ["relay_timeout", "rollback"]
    assert commands(acts) == [{B1}]  # back to the last confirmed pattern: primary only, never opened
    assert "switch_failed" in kinds(acts) and mgr.active_pack == B1 and not mgr.seq.busy
    assert mgr.tick(1500 * MS) == []  # retry hold-off (1 s)
    assert commands(mgr.tick(2300 * MS)) == [{B1, B2}]  # retry
    mgr.tick(2600 * MS)
    assert commands(mgr.tick(5000 * MS)) == []  # max_retries = 2 reached: stay
    assert all(B1 in p.closed for p in mgr.seq.history)  # the primary was never opened


def test_primary_that_does_not_open_rolls_back_to_both_connected():
    mgr = started_manager(debounce_count=1)
    mgr.on_alarm(alarm(1000))
    mgr.on_relays(relays(1010, {B1, B2}))
    out = []
    for k in range(3):
        out += mgr.on_power(sample(1020 + 10 * k, b2=(24.3, 2.5), bus_v=23.6))
    assert commands(out) == [{B2}]
    mgr.on_relays(relays(1060, {B1, B2}))  # S1 stuck closed
    acts = mgr.tick(1300 * MS)
    assert "relay_timeout" in kinds(acts) and commands(acts) == [{B1, B2}]
    assert mgr.seq.commanded.closed == {B1, B2} and mgr.active_pack == B1


def test_backup_that_never_takes_the_load_is_rolled_back():
    mgr = started_manager(debounce_count=1, confirm_timeout_s=0.5)
    mgr.on_alarm(alarm(1000))
    mgr.on_relays(relays(1010, {B1, B2}))
    out = []
    for k in range(60):  # the backup is dead (0 V): it never carries current
        out += mgr.on_power(sample(1020 + 10 * k, b1=(21.0, 2.0), b2=(0.0, 0.0), bus_v=21.0))
        out += mgr.tick((1020 + 10 * k) * MS)
    assert "switch_unconfirmed" in kinds(out) and commands(out) == [{B1}]


def test_interlock_never_opens_last_live_source():
    seq = Sequencer(SwitchSettings())
    with pytest.raises(Refused, match="interlock"):
        seq.request(Pattern(), "configure", "all off", 0)
    seq.request(Pattern.of({B1, FC}), "configure", "start", 0)
    seq.on_relays(Pattern.of({B1, FC}), 10)
    seq.on_power(sample(20, b1=(23.0, 1.0), fc=(0.0, 0.0)), 20)  # the fuel cell is dead (0 V)
    assert seq.allowed(Pattern.of({FC}))[0] is False  # would leave only a dead source
    assert seq.allowed(Pattern.of({B1}))[0] is True
    assert seq.allowed(Pattern.of({B1, B2, FC}))[0] is True  # closing only
    # a transition whose break step would leave only a dead source stops at the make step
    seq2 = Sequencer(SwitchSettings())
    seq2.on_relays(Pattern.of({B1}), 0)
    seq2.on_power(sample(5, b1=(23.0, 1.0), b2=(0.0, 0.0)), 5)
    acts = seq2.request(Pattern.of({B2}), "configure", "to a dead pack", 10)
    assert commands(acts) == [{B1, B2}]
    acts = seq2.on_relays(Pattern.of({B1, B2}), 20)
    assert "interlock" in kinds(acts) and commands(acts) == []
    assert seq2.commanded.closed == {B1, B2} and not seq2.busy


def test_no_healthy_backup_keeps_the_active_pack():
    mgr = started_manager(debounce_count=1)
    mgr.on_power(sample(20, b1=(21.5, 2.0), b2=(0.0, 0.0)))  # backup absent
    acts = mgr.on_alarm(alarm(1000))
    assert commands(acts) == [] and "no_backup" in kinds(acts)
    assert mgr.on_alarm(alarm(3000)) == []  # said once
    mgr.on_power(sample(3100, b1=(21.4, 2.0), b2=(24.6, 0.0)))  # a charged pack is plugged in
    assert commands(mgr.tick(3200 * MS)) == [{B1, B2}]


def test_trigger_selects_alarm_flag():
    mgr = started_manager(debounce_count=1, trigger="vt")
    assert commands(mgr.on_alarm(alarm(1000, ann=True, vt=False))) == []
    assert commands(mgr.on_alarm(alarm(3000, ann=False, vt=True))) == [{B1, B2}]
    mgr2 = started_manager(debounce_count=1)
    assert commands(mgr2.on_alarm(alarm(1000, pack=B2))) == []  # an alarm on the backup: no switch
    assert mgr2.packs[B2].collapsed and not mgr2.backup_usable()[0]


def test_set_sources_closes_before_opening_and_respects_dwell():
    mgr = started_manager()
    mgr.cfg.min_dwell_s = 2.0
    mgr._last_transition_ns = 0
    with pytest.raises(CommandError, match="minimum dwell"):
        mgr.set_sources("battery+fc", 1000 * MS)
    assert commands(mgr.set_sources("battery+fc", 2500 * MS)) == [{B1, FC}]
    with pytest.raises(CommandError, match="busy"):
        mgr.set_sources("battery", 2510 * MS)
    mgr.on_relays(relays(2520, {B1, FC}))
    assert mgr.configuration == "battery+fc" and not mgr.seq.busy
    with pytest.raises(CommandError, match="unknown source configuration"):
        mgr.set_sources("fc", 9000 * MS)
    # battery+fc → battery+sc: S3 closes, then S4 opens
    acts = mgr.set_sources("battery+sc", 9000 * MS)
    assert commands(acts) == [{B1, SC, FC}]
    assert commands(mgr.on_relays(relays(9010, {B1, SC, FC}))) == [{B1, SC}]


# --- manager: rejection, dt, bookkeeping, restore --------------------------------------------
def test_implausible_samples_are_rejected_not_integrated():
    mgr = started_manager()
    soc0 = mgr.packs[B1].soc
    bad = [
        sample(20, b1=(23.0, 2.0), bus_v=-1.0),  # negative bus voltage
        sample(30, b1=(23.0, 75.0)),  # beyond the 60 A fuse
        sample(40, b1=(-3.0, 2.0), bus_v=23.0),  # negative source voltage
        sample(10, b1=(23.0, 2.0)),  # not newer than the last accepted one
    ]
    for s in bad:
        assert mgr.on_power(s) == []
    assert mgr.packs[B1].soc == soc0
    assert mgr.counters["power_rejected"] == 4
    assert mgr.counters["power_rejected_bus_v"] == 1 and mgr.counters["power_rejected_current"] == 1
    assert mgr.counters["power_rejected_voltage"] == 1 and mgr.counters["power_rejected_stale"] == 1
    with pytest.raises(ValidationError):  # NaN never gets this far: the message layer refuses it
        PowerSample.model_validate_json(sample(50).model_dump_json().replace('"bus_v":24.0', '"bus_v":NaN'))


def test_real_dt_with_gap_capped():
    mgr = started_manager()
    cc = mgr.capacity_c
    soc0 = mgr.packs[B1].soc
    # 10 A for 10 samples at 10 ms (last sample was at 10 ms), then a 5 s gap
    for k in range(1, 11):
        mgr.on_power(sample(10 + 10 * k, b1=(23.0, 10.0), b2=(24.6, 0.3)))
    mgr.on_power(sample(5110, b1=(23.0, 10.0)))
    # 10 steps × 10 ms at 10 A (the first step carries i_k = 2 A of the sample at 10 ms) + gap capped at 0.1 s
    expected = (2.0 * 0.01 + 9 * 10.0 * 0.01 + 10.0 * 0.1) / cc
    assert soc0 - mgr.packs[B1].soc == pytest.approx(expected, rel=1e-9)
    assert mgr.counters["power_gaps"] == 1
    assert mgr.packs[B2].soc == 1.0  # S2 open: its 0.3 A sensor offset is not integrated


def test_supercap_energy_in_out_and_fuel_cell_hydrogen():
    mgr = started_manager()
    mgr.on_relays(relays(15, {B1, SC, FC}))
    t = 10
    for _ in range(100):  # 1 s: supercap absorbs 2 A at 24 V, fuel cell delivers 5 A at 25 V
        t += 10
        mgr.on_power(sample(t, b1=(24.0, 1.0), sc=(24.0, -2.0), fc=(25.0, 5.0), bus_v=24.0, load_a=4.0))
    for _ in range(100):  # 1 s: supercap delivers 3 A at 23 V
        t += 10
        mgr.on_power(sample(t, b1=(23.0, 1.0), sc=(23.0, 3.0), fc=(25.0, 5.0), bus_v=23.0, load_a=9.0))
    sc = mgr.source_state(SC)
    # eq. 82 rectangles carry each sample's value to the next: 100 intervals at −2 A, 99 at +3 A (net exact);
    # in/out are split per 0.5 s window (50 intervals): the window holding both signs counts its net once
    assert sc.energy_wh - sc.energy_in_wh == pytest.approx((23.0 * 3.0 * 0.99 - 24.0 * 2.0 * 1.00) / 3600, rel=1e-9)
    assert sc.energy_in_wh == pytest.approx(24.0 * 2.0 * 0.99 / 3600, rel=1e-6)
    assert sc.energy_wh == pytest.approx((23.0 * 3.0 * 0.99 - 24.0 * 2.0 * 0.01) / 3600, rel=1e-6)
    assert sc.charge_ah == pytest.approx((-2.0 * 1.00 + 3.0 * 0.99) / 3600, rel=1e-6)
    # eq. M14: Faraday on the stack current the 5 A at 25 V implies — plus the controller and fan (3.5 W / 25 V)
    # and the short circuits' mean (14 A · 0.1 s / 10 s) — and the purges' 3 % (docs/models.md "Fuel-cell system")
    i_stack = 5.0 + 3.5 / 25.0 + 14.0 * 0.1 / 10.0
    assert mgr.hydrogen_g == pytest.approx(coulomb.hydrogen_grams(i_stack, 1.99, 35) * 1.03, rel=1e-6)
    st = mgr.state(t * MS)
    assert st.supercap.soc == pytest.approx((23.0 / 24.0) ** 2) and st.supercap.health == "ok"
    assert st.hydrogen_used_g == pytest.approx(mgr.hydrogen_g)
    # the fuel cell's open circuit (32 V, Table 5) lifts the bus past the supercap's 24 V rating (Table 6)
    acts = mgr.on_power(sample(t + 10, b1=(24.0, 0.0), sc=(30.5, -0.3), fc=(30.5, 1.0), bus_v=30.5))
    assert "supercap_overvoltage" in kinds(acts) and mgr.source_state(SC).health == "degraded"
    assert mgr.on_power(sample(t + 20, b1=(24.0, 0.0), sc=(30.4, -0.3), fc=(30.4, 1.0), bus_v=30.4)) == []


def test_restore_continues_counting_and_reset_soc():
    mgr = started_manager()
    for k in range(1, 200):
        mgr.on_power(sample(10 + 10 * k, b1=(23.0, 5.0)))
    mgr.packs[B1].collapsed = True
    st = mgr.stored(1, 2)
    st = StoredState.model_validate_json(st.model_dump_json())
    again = PowerManager(PowerManagerConfig(initial_soc=1.0), st)
    assert again.socs() == mgr.socs() and again.packs[B1].collapsed and again.active_pack == B1
    notes = again.reset_soc(B1, 1.0)
    assert kinds(notes) == ["soc_reset"] and again.packs[B1].soc == 1.0 and not again.packs[B1].collapsed
    with pytest.raises(CommandError):
        again.reset_soc("battery3", 1.0)
    with pytest.raises(CommandError):
        again.reset_soc(B1, 1.5)


def test_restart_after_collapse_keeps_backup_and_finishes_the_switch():
    st = _state()  # battery1 collapsed, battery2 active, battery+fc
    st = st.model_copy(update={"active_pack": "battery1", "packs": {
        "battery1": st.packs["battery1"], "battery2": st.packs["battery2"]}})
    mgr = PowerManager(PowerManagerConfig(min_dwell_s=0.0), st)
    assert mgr.configuration == "battery+fc"  # the saved configuration survives the restart
    assert commands(mgr.start(0)) == [{B1, B2, FC}]  # never drops the backup it was switching to
    mgr.on_relays(relays(10, {B1, B2, FC}))
    assert mgr.pending_switch
    acts = mgr.tick(20 * MS)
    out = []
    for k in range(3):
        out += mgr.on_power(sample(30 + 10 * k, b1=(21.0, 0.0), b2=(24.3, 2.0), fc=(26.0, 3.0), bus_v=24.2))
    assert commands(acts + out) == [{B2, FC}] and mgr.seq.transition.kind == "switch"
    mgr.on_relays(relays(70, {B2, FC}))
    assert mgr.active_pack == B2 and not mgr.pending_switch
    forced = PowerManager(PowerManagerConfig(configuration="battery", override_saved_configuration=True), _state())
    assert forced.configuration == "battery" and forced.active_pack == B2
