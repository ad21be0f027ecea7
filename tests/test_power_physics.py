"""power_manager against the simulator's plant (services/sim, run in-process and fast, no bus).

The plant (Chen & Rincón-Mora packs, supercapacitor, fuel cell, passive-parallel bus with blocking
diodes, H-bridges, PMDC motors, 10-bit ADC sensors with noise) provides the truth; the manager only
sees what io_bridge would report (services/sim/bus_io.py MessageFactory: the sensed, quantised
currents and voltages), exactly as over the bus. Relay commands reach the plant one step later.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.messages import SOURCES, CollapseAlarm, PowerSample, SourceReading
from models.coulomb import hydrogen_grams
from services.power_manager.config import PowerManagerConfig
from services.power_manager.manager import PowerManager
from services.power_manager.switchover import Command, Note
from services.sim.bus_io import MessageFactory
from services.sim.faults import parse_fault
from services.sim.plant import Plant, PlantConfig

# ECE-15 urban cycle (docs/models.md "NEDC drive cycle"), (s, km/h); scaled to the motor: 50 km/h → 20 V
ECE15 = [(0, 0), (11, 0), (15, 15), (23, 15), (25, 10), (28, 0), (49, 0), (54, 15), (56, 15), (61, 32), (85, 32),
         (93, 10), (96, 0), (117, 0), (122, 15), (124, 15), (133, 35), (135, 35), (143, 50), (155, 50), (163, 35),
         (176, 35), (178, 35), (185, 10), (188, 0), (195, 0)]


def drive_v(t: float) -> tuple[float, float]:
    """Armature voltages following the ECE-15 speed shape, with a gentle turn every other cycle."""
    tc = t % 195.0
    for (t0, v0), (t1, v1) in zip(ECE15, ECE15[1:], strict=False):
        if t0 <= tc <= t1:
            kmh = v0 + (v1 - v0) * (tc - t0) / (t1 - t0)
            break
    v = kmh / 50.0 * 20.0
    turn = 0.1 * v * math.sin(2 * math.pi * t / 390.0)
    return v - turn, v + turn


class Rig:
    """Plant + manager wired like sim + power_manager over the bus (relay command applied next step)."""

    def __init__(self, plant: Plant, mgr: PowerManager) -> None:
        self.plant = plant
        self.mgr = mgr
        self.msgs = MessageFactory(plant.dt, (0.0, 0.0, 0.0), lockstep=True)
        self.actions: list = []
        self.pending: Command | None = None
        self.relay_history: list[tuple[bool, ...]] = [tuple(plant.relays)]
        self.min_bus_v = math.inf
        self.last = None
        self.actions += mgr.start(0)
        self._take()

    def _take(self) -> None:
        for a in self.actions[-50:]:
            if isinstance(a, Command):
                self.pending = a

    def step(self) -> None:
        if self.pending is not None:
            self.plant.set_relays(**self.pending.pattern.as_dict())
            self.pending = None
        out = self.plant.step(*drive_v(self.plant.t))
        self.last = out
        self.min_bus_v = min(self.min_bus_v, out.bus_v)
        if tuple(out.relays) != self.relay_history[-1]:
            self.relay_history.append(tuple(out.relays))
        now = self.msgs.stamp(out)
        new: list = []
        rel = self.msgs.relays(out, force=out.step % 10 == 0)
        if rel is not None:
            new += self.mgr.on_relays(rel, now)
        new += self.mgr.on_power(self.power(out), now)
        if out.step % 2 == 0:  # the service's 20 ms timer
            new += self.mgr.tick(now)
        for a in new:
            if isinstance(a, Command):
                self.pending = a
        self.actions += new

    def power(self, out) -> PowerSample:
        """The sim's PowerSample for this step; built unvalidated for speed, checked against the sim's
        own (validated) MessageFactory every 1000 steps so the two cannot drift apart."""
        v, i = out.sensed_v, out.sensed_i
        load = getattr(out, "sensed_load_a", None)  # newer plants sense the load; older ones sum the sources
        msg = PowerSample.model_construct(
            stamp=self.msgs.stamp(out), seq=0, bus_v=out.sensed_bus_v,
            load_a=i[0] + i[1] + i[2] + i[3] if load is None else load,
            motor_left_a=out.sensed_motor_a[0], motor_right_a=out.sensed_motor_a[1],
            **{name: SourceReading.model_construct(voltage=v[j], current=i[j]) for j, name in enumerate(SOURCES)})
        if out.step % 1000 == 0:
            assert msg.model_dump() == self.msgs.power(out).model_dump()
        return msg

    def run(self, seconds: float, each=None) -> None:
        for _ in range(int(round(seconds / self.plant.dt))):
            self.step()
            if each is not None:
                each(self)

    def alarm(self, pack: str = "battery1", window: int = 0) -> None:
        out = self.last
        msg = CollapseAlarm(stamp=self.msgs.stamp(out), seq=0, pack=pack, window=window, feature=3.0, output1=0.7,
                            output2=0.3, gamma=0.3, alarm=True, vt_alarm=False, ct_alarm=False, soc_cc=0.08,
                            voltage=out.pack_v[0])
        for a in self.mgr.on_alarm(msg, msg.stamp):
            self.actions.append(a)
            if isinstance(a, Command):
                self.pending = a

    def kinds(self) -> list[str]:
        return [a.kind for a in self.actions if isinstance(a, Note)]


@pytest.mark.long
@pytest.mark.slow
def test_coulomb_counting_tracks_true_soc_over_an_hour_of_driving():
    plant = Plant(PlantConfig(sources="battery", soc_battery1=1.0, soc_battery2=1.0, seed=7))
    mgr = PowerManager(PowerManagerConfig(initial_soc=1.0))  # thesis §5.2.5: the initial SOC is set to one
    rig = Rig(plant, mgr)
    worst = [0.0]
    truth: list[tuple[float, float]] = []

    def check(r: Rig) -> None:
        if r.plant.k % 100 == 0:
            worst[0] = max(worst[0], abs(r.mgr.packs["battery1"].soc - r.last.soc[0]))
            truth.append((r.plant.t, r.last.soc[0]))

    rig.run(3600.0, check)
    true_soc = rig.last.soc[0]
    assert true_soc < 0.85, f"the hour of driving hardly discharged the pack ({true_soc:.3f})"
    err = abs(mgr.packs["battery1"].soc - true_soc)
    assert err <= 0.01 and worst[0] <= 0.01, (err, worst[0])
    assert mgr.packs["battery2"].soc == 1.0  # the backup (S2 open) was not drained by sensor offsets
    assert mgr.counters["power_rejected"] == 0
    # eq. 83 online: the fitted slope vs the plant's own true SOC slope over the same last 10 min
    tail = [(t, y) for t, y in truth if t >= truth[-1][0] - mgr.cfg.lifetime_window_s]
    a_true = float(np.polyfit([t for t, _ in tail], [y for _, y in tail], 1)[0]) * 3600.0
    assert mgr.lifetime.slope_per_h() == pytest.approx(a_true, rel=0.03)
    expected_h = (mgr.packs["battery1"].soc + mgr.packs["battery2"].soc) / -a_true  # active + backup
    assert mgr.lifetime_h() == pytest.approx(expected_h, rel=0.03)
    print(f"1 h ECE-15 driving: true SOC {true_soc:.4f}, counted {mgr.packs['battery1'].soc:.4f}, "
          f"worst error {worst[0]:.4f}, lifetime {mgr.lifetime_h():.2f} h")


def test_switchover_on_alarm_is_make_before_break_and_bus_stays_up():
    plant = Plant(PlantConfig(sources="battery+sc", soc_battery1=0.09, soc_battery2=1.0, seed=3))
    mgr = PowerManager(PowerManagerConfig(configuration="battery+sc", initial_socs={"battery1": 0.09,
                                                                                       "battery2": 1.0}))
    rig = Rig(plant, mgr)
    rig.run(20.0)
    assert mgr.active_pack == "battery1" and rig.relay_history == [(True, False, True, False)]
    bus_before = rig.min_bus_v
    rig.alarm(window=10)
    rig.run(2.0)
    assert mgr.active_pack == "battery1"  # debounce: one window is not enough
    rig.alarm(window=11)
    switching_min = [math.inf]

    def watch(r: Rig) -> None:
        if r.mgr.seq.busy:
            switching_min[0] = min(switching_min[0], r.last.bus_v)

    rig.run(3.0, watch)
    assert mgr.active_pack == "battery2", rig.kinds()
    # S2 closed before S1 opened; S3 (supercap) stayed closed throughout
    assert rig.relay_history == [(True, False, True, False), (True, True, True, False), (False, True, True, False)]
    assert switching_min[0] >= 18.0 and rig.min_bus_v >= 18.0, (switching_min[0], rig.min_bus_v, bus_before)
    rig.run(10.0)
    out = rig.last
    assert out.pack_i[1] > 0.3 and abs(out.pack_i[0]) < 1e-6  # the backup carries the load now
    assert abs(mgr.packs["battery2"].soc - out.soc[1]) <= 0.01
    assert "switched" in rig.kinds() and mgr.packs["battery1"].collapsed


def test_stuck_backup_relay_times_out_and_rolls_back_on_the_plant():
    faults = [parse_fault("stuck_relay:start=0,relay=battery2,state=open")]
    plant = Plant(PlantConfig(sources="battery", soc_battery1=0.2, soc_battery2=1.0, seed=5), faults)
    mgr = PowerManager(PowerManagerConfig(initial_socs={"battery1": 0.2, "battery2": 1.0}, debounce_count=1,
                                          retry_holdoff_s=100.0))
    rig = Rig(plant, mgr)
    rig.run(5.0)
    rig.alarm()
    t_alarm = plant.t
    rig.run(1.0)
    kinds = rig.kinds()
    assert kinds.index("relay_timeout") < kinds.index("rollback") < kinds.index("switch_failed"), kinds
    timeout_at = next(a for a in rig.actions if isinstance(a, Note) and a.kind == "relay_timeout")
    assert timeout_at is not None
    assert mgr.active_pack == "battery1" and mgr.seq.commanded.closed == {"battery1"}
    assert rig.relay_history == [(True, False, False, False)]  # S1 never opened
    assert rig.min_bus_v >= 18.0
    assert plant.t - t_alarm >= 0.2


def test_stuck_primary_relay_keeps_both_packs_connected():
    faults = [parse_fault("stuck_relay:start=0,relay=battery1,state=closed")]
    plant = Plant(PlantConfig(sources="battery", soc_battery1=0.2, soc_battery2=1.0, seed=5), faults)
    mgr = PowerManager(PowerManagerConfig(initial_socs={"battery1": 0.2, "battery2": 1.0}, debounce_count=1,
                                          retry_holdoff_s=100.0))
    rig = Rig(plant, mgr)
    rig.run(5.0)
    rig.alarm()
    rig.run(2.0)
    assert "relay_timeout" in rig.kinds() and "switch_failed" in rig.kinds()
    assert mgr.seq.commanded.closed == {"battery1", "battery2"}  # rolled back to the confirmed make pattern
    assert rig.last.relays == (True, True, False, False) and rig.min_bus_v >= 18.0
    assert rig.last.pack_i[1] > 0.3  # the fresh backup carries the load through its diode anyway


def test_hydrogen_and_supercap_energy_against_the_plant():
    """battery+sc+fc over 100 s of ECE-15 (with braking): H2 and SC energy in/out vs the plant's truth."""
    plant = Plant(PlantConfig(sources="battery+sc+fc", soc_battery1=0.8, soc_battery2=1.0, seed=11))
    mgr = PowerManager(PowerManagerConfig(configuration="battery+sc+fc", initial_soc=0.8))
    rig = Rig(plant, mgr)
    h2_0 = plant.fuel_cell.hydrogen_used_g
    e_sc0 = plant.supercap.stored_energy_j
    true = {"in": 0.0, "out": 0.0, "fc_ah": 0.0}

    def acc(r: Rig) -> None:
        p = r.last.sc_v * r.last.sc_i * r.plant.dt / 3600.0
        true["out" if p > 0 else "in"] += abs(p)
        true["fc_ah"] += r.last.fc_i * r.plant.dt / 3600.0

    rig.run(100.0, acc)  # the first three ECE-15 hills, each ending in a braking phase
    sc = mgr.source_state("supercap")
    fc = mgr.source_state("fuel_cell")
    assert true["in"] > 1e-3 and true["out"] > 1e-3, true  # the cycle both recharges and drains the supercap
    # the net is unbiased; the split rectifies the sensor noise (σ ≈ 0.05 A) around zero current: 5 %
    assert sc.energy_wh - sc.energy_in_wh == pytest.approx(true["out"] - true["in"], abs=0.02 * true["in"])
    assert sc.energy_in_wh == pytest.approx(true["in"], rel=0.05)
    assert sc.energy_wh == pytest.approx(true["out"], rel=0.05)
    # terminal energy out − in cannot exceed what the capacitor lost (ESR and leakage dissipate the rest)
    d_stored_wh = (e_sc0 - plant.supercap.stored_energy_j) / 3600.0
    assert sc.energy_wh - sc.energy_in_wh <= d_stored_wh + 0.03 * (true["in"] + true["out"])
    assert fc.charge_ah == pytest.approx(true["fc_ah"], rel=0.01)
    # the manager counts what the system burns from its bus-side sensor (eq. M14: Faraday on the stack current
    # with the controller and fan and the short circuits' mean, plus the purges): the supply's true draw within
    # 3 % (the 30 s start-up's aux current is M14's stated blind spot, ≈ 1 % here), and ≥ 3 % above Faraday on the
    # bus current alone
    used = plant.fuel_cell.hydrogen_used_g - h2_0
    assert mgr.hydrogen_g == pytest.approx(used, rel=0.03)
    assert mgr.hydrogen_g > 1.03 * hydrogen_grams(true["fc_ah"] * 3600.0, 1.0, 35)
    assert mgr.state(rig.msgs.stamp(rig.last)).hydrogen_used_g > 0.0
