"""The power manager's logic, with no bus and no I/O: feed it samples, get actions back.

Inputs (service.py wires them to the bus): io/power PowerSample, io/relays RelayState,
collapse/<pack> CollapseAlarm, operator commands (set-sources, reset-soc), and the time.
Outputs: :class:`~services.power_manager.switchover.Command` (→ power/relay_cmd),
:class:`~services.power_manager.switchover.Note` (→ power/events) and :meth:`PowerManager.state`
(→ power/state), plus :meth:`PowerManager.stored` for the state file.

- SOC per pack by Coulomb counting, thesis eq. 82 with C_c of eq. 1 (``models.coulomb``); the real Δ between
  accepted samples, capped at ``max_dt_s``. A pack whose relay the feedback reports open carries no
  current (blocking diodes D1/D2 and an open contact, §4.4), so its sensor offset is not integrated.
- Per-source charge and energy delivered/absorbed, fuel-cell hydrogen (Faraday).
- Lifetime by the eq. 83 fit (``models.lifetime``) of the active pack's SOC.
- Switch-over to the backup pack on a debounced collapse alarm of the active pack (§5.3.2), through
  the make-before-break sequencer (switchover.py), with a minimum dwell and bounded retries.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from common.messages import PACKS, SOURCES, CollapseAlarm, PowerSample, PowerState, RelayState, SourceState
from models import coulomb
from models.battery import PackParams, soc_from_voltage
from models.fuel_cell_system import system_hydrogen_g
from models.lifetime import LifetimeEstimator
from models.supercap import energy_fraction
from services.power_manager.config import PowerManagerConfig
from services.power_manager.configurations import Pattern, backup_of, parse_configuration, pattern_for
from services.power_manager.state_store import AccountRecord, FuelCellRecord, PackRecord, StoredState
from services.power_manager.switchover import Action, Command, Finished, Note, Refused, Sequencer

NS = 1_000_000_000
_HEALTH_CAP = 1e4


class CommandError(Exception):
    """An operator command that cannot be carried out (one-line reason, replied to the caller)."""


@dataclass
class PackState:
    name: str
    counter: coulomb.CoulombCounter | None = None  # None until the SOC is known
    account: coulomb.Account = field(default_factory=coulomb.Account)
    soc_source: str = "initial"
    collapsed: bool = False
    alarm_count: int = 0

    @property
    def soc(self) -> float | None:
        return None if self.counter is None else self.counter.soc


class PowerManager:
    def __init__(self, cfg: PowerManagerConfig, restored: StoredState | None = None,
                 counters: Counter | None = None) -> None:
        self.cfg = cfg
        self.counters: Counter = counters if counters is not None else Counter()
        self.capacity_c = coulomb.capacity_coulombs(cfg.capacity_ah, cfg.f1, cfg.f2)  # eq. 1
        self.pack_params = PackParams(capacity_ah=cfg.capacity_ah)  # the voltage model behind an SOC estimate
        self.packs = {p: PackState(p) for p in PACKS}
        self.supercap = coulomb.Account()
        self.fuel_cell = coulomb.Account()
        self.hydrogen_g = 0.0
        self.configuration = cfg.configuration
        self.active_pack = cfg.active_pack
        self.seq = Sequencer(cfg.switch_settings())
        self.lifetime = LifetimeEstimator(cfg.lifetime_window_s, 1.0, cfg.lifetime_min_span_s)
        self.last: PowerSample | None = None
        self._last_stamp: int | None = None
        self.pending_switch = False
        self.switch_failures = 0
        self._last_failure_ns: int | None = None
        self._last_transition_ns: int | None = None
        self._no_backup_noted = False
        self.save_now = False  # set after a change that must reach the disk at once
        self.faults = 0
        self._sc_over = False
        self.notes_at_start: list[Note] = []
        if restored is not None:
            self._restore(restored)
        for name, p in self.packs.items():  # packs with no saved record: configured SOC, else measured later
            soc = cfg.initial_socs.get(name, cfg.initial_soc)
            if p.counter is None and soc is not None:
                p.counter = coulomb.CoulombCounter(self.capacity_c, soc)
                p.soc_source = "initial"

    # --- persistence --------------------------------------------------------------------
    def _restore(self, st: StoredState) -> None:
        self.active_pack = st.active_pack
        if not self.cfg.override_saved_configuration:
            self.configuration = st.configuration  # the operator's last set-sources survives a restart
        for name, rec in st.packs.items():
            p = self.packs[name]
            p.counter = coulomb.CoulombCounter(self.capacity_c, rec.soc)
            p.account = coulomb.Account(rec.charge_ah, rec.energy_out_wh, rec.energy_in_wh)
            p.soc_source = rec.soc_source
            p.collapsed = rec.collapsed
            if abs(rec.capacity_ah - self.cfg.capacity_ah) > 1e-9:
                self.notes_at_start.append(Note(
                    "capacity_changed", "warning",
                    f"{name}: saved with capacity {rec.capacity_ah:g} Ah, configured {self.cfg.capacity_ah:g} Ah; "
                    f"keeping the saved SOC {rec.soc:.4f}"))
        self.supercap = coulomb.Account(st.supercap.charge_ah, st.supercap.energy_out_wh, st.supercap.energy_in_wh)
        self.fuel_cell = coulomb.Account(st.fuel_cell.charge_ah, st.fuel_cell.energy_out_wh,
                                         st.fuel_cell.energy_in_wh)
        self.hydrogen_g = st.fuel_cell.hydrogen_g

    def stored(self, wall_ns: int, clock_ns: int) -> StoredState | None:
        """What goes to the state file (None while no pack's SOC is known yet)."""
        packs = {}
        for name, p in self.packs.items():
            if p.counter is None:
                continue
            packs[name] = PackRecord(soc=p.counter.soc, soc_source=p.soc_source, collapsed=p.collapsed,
                                     capacity_ah=self.cfg.capacity_ah, charge_ah=_cap(p.account.charge_ah),
                                     energy_out_wh=p.account.out_wh, energy_in_wh=p.account.in_wh)
        if not packs:
            return None
        return StoredState(
            saved_wall_ns=wall_ns, saved_clock_ns=max(clock_ns, 0), active_pack=self.active_pack,
            configuration=self.configuration, packs=packs,
            supercap=AccountRecord(charge_ah=_cap(self.supercap.charge_ah), energy_out_wh=self.supercap.out_wh,
                                   energy_in_wh=self.supercap.in_wh),
            fuel_cell=FuelCellRecord(charge_ah=_cap(self.fuel_cell.charge_ah), energy_out_wh=self.fuel_cell.out_wh,
                                     energy_in_wh=self.fuel_cell.in_wh, hydrogen_g=self.hydrogen_g))

    def socs(self) -> dict[str, float | None]:
        return {n: p.soc for n, p in self.packs.items()}

    # --- start --------------------------------------------------------------------------
    def target_pattern(self) -> Pattern:
        return pattern_for(self.configuration, self.active_pack)

    def start(self, now_ns: int) -> list[Action]:
        """Command the configured pattern (make-before-break once the relay feedback is known)."""
        actions: list[Action] = list(self.notes_at_start)
        self.notes_at_start = []
        target = self.target_pattern()
        reason = f"startup: configuration {self.configuration} on {self.active_pack}"
        backup = backup_of(self.active_pack)
        if self.packs[self.active_pack].collapsed and not self.packs[backup].collapsed:
            # restarted mid-switch (or before it): keep the backup connected too and finish the switch
            target = target | Pattern.of({backup})
            reason += f" ({self.active_pack} collapsed before the restart: {backup} kept connected)"
            self.pending_switch = True
        actions += self._request(target, "startup", reason, now_ns)
        return actions

    # --- inputs -------------------------------------------------------------------------
    def _reject(self, why: str) -> list[Action]:
        self.counters["power_rejected"] += 1
        self.counters[f"power_rejected_{why}"] += 1
        return []

    def plausible(self, s: PowerSample) -> str | None:
        """Why a (schema-valid) sample is implausible, or None."""
        if s.bus_v < 0.0:
            return "bus_v"
        for name in SOURCES:
            r = getattr(s, name)
            if r.voltage < 0.0:
                return "voltage"
            if abs(r.current) > self.cfg.fuse_a:
                return "current"
        if abs(s.load_a) > 2 * self.cfg.fuse_a:
            return "current"
        return None

    def on_power(self, s: PowerSample, now_ns: int | None = None) -> list[Action]:
        now_ns = s.stamp if now_ns is None else now_ns
        why = self.plausible(s)
        if why is not None:
            return self._reject(why)
        if self._last_stamp is not None and s.stamp <= self._last_stamp:
            return self._reject("stale")
        self.counters["power_accepted"] += 1
        prev = self.last
        if prev is not None and self._last_stamp is not None:
            dt = (s.stamp - self._last_stamp) / NS
            if dt > self.cfg.max_dt_s:
                self.counters["power_gaps"] += 1
                dt = self.cfg.max_dt_s
            self._integrate(prev, dt)
        self._init_unknown_socs(s)
        self.last, self._last_stamp = s, s.stamp
        active = self.packs[self.active_pack].soc
        if active is not None and not self.seq.busy:
            self.lifetime.add(s.stamp / NS, active)
        actions: list[Action] = self._supercap_check(s)
        actions += self.seq.on_power(s, now_ns)
        return self._handle(actions, now_ns)

    def sc_overvoltage(self, v: float) -> bool:
        """Above the 24 V rating (Table 6) by 5 %: e.g. the fuel cell's 32 V open circuit (Table 5) on the bus."""
        return v > 1.05 * self.cfg.sc_rated_v

    def _supercap_check(self, s: PowerSample) -> list[Action]:
        connected = self.seq.reported is not None and "supercap" in self.seq.reported.closed
        over = connected and self.sc_overvoltage(s.supercap.voltage)
        if over == self._sc_over:
            return []
        self._sc_over = over
        if over:
            return [Note("supercap_overvoltage", "warning",
                         f"supercap at {s.supercap.voltage:.2f} V, above its {self.cfg.sc_rated_v:g} V rating "
                         f"(bus {s.bus_v:.2f} V)", {"voltage": s.supercap.voltage})]
        return [Note("supercap_overvoltage", "info", f"supercap back to {s.supercap.voltage:.2f} V")]

    def _integrate(self, s: PowerSample, dt: float) -> None:
        """Eq. 82 with i_k of the previous accepted sample over the real Δ to this one."""
        reported = self.seq.reported
        for name, p in self.packs.items():
            r = getattr(s, name)
            if reported is not None and name not in reported.closed:
                continue  # contact open: no current can flow, do not integrate the sensor offset
            if p.counter is not None:
                p.counter.step(r.current, dt)
            p.account.add(r.voltage, r.current, dt)
        self.supercap.add(s.supercap.voltage, s.supercap.current, dt)
        self.fuel_cell.add(s.fuel_cell.voltage, s.fuel_cell.current, dt)
        # eq. M14: Faraday on the stack current the bus-side sensor implies, plus shorts and purges
        self.hydrogen_g += system_hydrogen_g(s.fuel_cell.current, s.fuel_cell.voltage, dt, self.cfg.fc_system,
                                             self.cfg.fc_cells)

    def _init_unknown_socs(self, s: PowerSample) -> None:
        for name, p in self.packs.items():
            if p.counter is not None:
                continue
            r = getattr(s, name)
            if r.voltage < self.cfg.present_min_v:
                continue  # no pack there to estimate from
            soc = soc_from_voltage(r.voltage, max(r.current, 0.0), self.pack_params)
            p.counter = coulomb.CoulombCounter(self.capacity_c, soc)
            p.soc_source = "voltage"
            self.save_now = True
            self.notes_at_start.append(Note(
                "soc_estimated", "warning",
                f"{name}: no saved SOC; estimated {soc:.3f} from {r.voltage:.2f} V at {r.current:.2f} A "
                f"(use 'hpr power reset-soc {name} --soc 1.0' after a full charge)",
                {"pack": name, "soc": soc}))

    def take_notes(self) -> list[Note]:
        """Notes raised outside an input handler (SOC estimates, restore warnings)."""
        notes, self.notes_at_start = self.notes_at_start, []
        return notes

    def on_relays(self, msg: RelayState, now_ns: int | None = None) -> list[Action]:
        now_ns = msg.stamp if now_ns is None else now_ns
        actions: list[Action] = []
        if msg.faults != self.faults:
            actions.append(Note("relay_faults", "warning" if msg.faults else "info",
                                f"device fault flags 0x{self.faults:04x} → 0x{msg.faults:04x}", {"faults": msg.faults}))
            self.faults = msg.faults
        new = Pattern.from_message(msg)
        old = self.seq.reported
        if new != old:
            t = self.seq.transition
            why = t.reason if t is not None else ("as commanded" if new == self.seq.commanded else "not commanded")
            actions.append(Note("relay_change", "info" if new == self.seq.commanded or t else "warning",
                                f"relays now {new.describe()} (was {old.describe() if old else 'unknown'}): {why}",
                                {**{k: v for k, v in new.as_dict().items()}, "reason": why[:200]}))
        return self._handle(actions + self.seq.on_relays(new, now_ns), now_ns)

    def trigger_of(self, msg: CollapseAlarm) -> bool:
        return {"ann": msg.alarm, "vt": msg.vt_alarm, "ct": msg.ct_alarm}[self.cfg.trigger]

    def on_alarm(self, msg: CollapseAlarm, now_ns: int | None = None) -> list[Action]:
        now_ns = msg.stamp if now_ns is None else now_ns
        p = self.packs[msg.pack]
        p.alarm_count = p.alarm_count + 1 if self.trigger_of(msg) else 0
        actions: list[Action] = []
        if p.alarm_count >= self.cfg.debounce_count and not p.collapsed:
            p.collapsed = True
            self.save_now = True
            actions.append(Note("collapse", "warning",
                                f"{msg.pack}: {self.cfg.trigger} collapse alarm for {p.alarm_count} windows "
                                f"(window {msg.window}, {msg.voltage:.2f} V, gamma {msg.gamma:g})",
                                {"pack": msg.pack, "window": msg.window, "voltage": msg.voltage}))
        if msg.pack == self.active_pack and p.collapsed and not self.pending_switch:
            self.pending_switch = True
            self.switch_failures = 0
            self._no_backup_noted = False
        return self._handle(actions, now_ns) + self._maybe_switch(now_ns)

    def tick(self, now_ns: int) -> list[Action]:
        return self._handle(self.seq.tick(now_ns), now_ns) + self._maybe_switch(now_ns)

    # --- switching ----------------------------------------------------------------------
    def backup_usable(self) -> tuple[bool, str]:
        b = backup_of(self.active_pack)
        p = self.packs[b]
        if p.collapsed:
            return False, f"{b} has collapsed too (reset-soc it after a charge)"
        if self.last is not None and getattr(self.last, b).voltage < self.cfg.present_min_v:
            return False, f"{b} is absent ({getattr(self.last, b).voltage:.1f} V)"
        if p.soc is not None and p.soc < self.cfg.backup_min_soc:
            return False, f"{b} is at SOC {p.soc:.3f} < {self.cfg.backup_min_soc:g}"
        return True, ""

    def _maybe_switch(self, now_ns: int) -> list[Action]:
        if not self.pending_switch or self.seq.busy:
            return []
        if self.switch_failures >= self.cfg.max_retries:
            return []
        if self._last_transition_ns is not None and now_ns - self._last_transition_ns < self.cfg.min_dwell_s * NS:
            return []
        if self._last_failure_ns is not None and now_ns - self._last_failure_ns < self.cfg.retry_holdoff_s * NS:
            return []
        ok, why = self.backup_usable()
        if not ok:
            if self._no_backup_noted:
                return []
            self._no_backup_noted = True
            return [Note("no_backup", "error", f"{self.active_pack} is collapsing but {why}: staying connected")]
        backup = backup_of(self.active_pack)
        target = pattern_for(self.configuration, backup)
        reason = f"{self.cfg.trigger} collapse alarm on {self.active_pack}: switching to {backup}"
        return self._request(target, "switch", reason, now_ns, confirm=backup)

    def _request(self, target: Pattern, kind: str, reason: str, now_ns: int, confirm: str | None = None,
                 ) -> list[Action]:
        try:
            actions = self.seq.request(target, kind, reason, now_ns, confirm)
        except Refused as exc:
            return [Note("refused", "error", f"{kind}: {exc}")]
        return [Note("transition", "info", f"{kind}: {reason}: target {target.describe()}",
                     {"kind": kind, **target.as_dict()})] + self._handle(actions, now_ns)

    def _handle(self, actions: list[Action], now_ns: int) -> list[Action]:
        """React to finished transitions; pass everything on."""
        out: list[Action] = []
        for a in actions:
            out.append(a)
            if not isinstance(a, Finished):
                continue
            self._last_transition_ns = now_ns
            self.save_now = True
            if a.kind == "switch":
                if a.ok and a.confirm is not None:
                    old, self.active_pack = self.active_pack, a.confirm
                    self.pending_switch = False
                    self.lifetime.reset()
                    out.append(Note("switched", "warning", f"switched from {old} to {self.active_pack}: {a.reason}",
                                    {"from": old, "to": self.active_pack}))
                else:
                    self.switch_failures += 1
                    self._last_failure_ns = now_ns
                    left = self.cfg.max_retries - self.switch_failures
                    out.append(Note("switch_failed", "error",
                                    f"switch to {a.confirm} failed ({a.reason}); "
                                    + (f"retrying in {self.cfg.retry_holdoff_s:g} s ({left} left)" if left > 0
                                       else "giving up: staying on " + self.active_pack),
                                    {"failures": self.switch_failures}))
            elif a.kind == "configure":
                if a.ok:
                    self.lifetime.reset()
                out.append(Note("configured" if a.ok else "configure_failed", "info" if a.ok else "error",
                                a.reason, a.target.as_dict()))
        return out

    # --- operator commands --------------------------------------------------------------
    def set_sources(self, configuration: str, now_ns: int) -> list[Action]:
        try:
            conf = parse_configuration(configuration)
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        if self.seq.busy:
            t = self.seq.transition
            raise CommandError(f"busy: {t.kind} in phase {t.phase.value}; try again")
        if self._last_transition_ns is not None and now_ns - self._last_transition_ns < self.cfg.min_dwell_s * NS:
            left = self.cfg.min_dwell_s - (now_ns - self._last_transition_ns) / NS
            raise CommandError(f"minimum dwell: next change allowed in {left:.1f} s")
        target = pattern_for(conf, self.active_pack)
        try:
            actions = self.seq.request(target, "configure", f"set-sources {conf}", now_ns)
        except Refused as exc:
            raise CommandError(str(exc)) from None
        old, self.configuration = self.configuration, conf
        self.save_now = True
        return [Note("transition", "info", f"configure: set-sources {old} → {conf}: target {target.describe()}",
                     {"kind": "configure", **target.as_dict()})] + self._handle(actions, now_ns)

    def reset_soc(self, pack: str, soc: float) -> list[Action]:
        if pack not in self.packs:
            raise CommandError(f"unknown pack {pack!r} (battery1 or battery2)")
        if not 0.0 <= soc <= 1.0:
            raise CommandError(f"SOC {soc} must lie in [0, 1]")
        p = self.packs[pack]
        old = p.soc
        p.counter = coulomb.CoulombCounter(self.capacity_c, soc)
        p.account.reset()
        p.soc_source = "reset"
        p.collapsed = False
        p.alarm_count = 0
        if pack == self.active_pack:
            self.lifetime.reset()
            self.pending_switch = False
        self.save_now = True
        was = "unknown" if old is None else f"{old:.4f}"
        return [Note("soc_reset", "warning", f"{pack}: SOC reset to {soc:.4f} by operator (was {was})",
                     {"pack": pack, "soc": soc})]

    # --- outputs ------------------------------------------------------------------------
    def lifetime_h(self) -> float | None:
        """Eq. 83: hours to SOC 0 of the active pack, plus the backup's charge at the same rate."""
        a = self.lifetime.slope_per_h()
        soc = self.packs[self.active_pack].soc
        if a is None or a >= 0.0 or soc is None:
            return None
        hours = soc / -a
        backup = self.packs[backup_of(self.active_pack)]
        if self.cfg.lifetime_includes_backup and backup.soc is not None and self.backup_usable()[0]:
            hours += backup.soc / -a
        return min(hours, 1e5)

    def source_state(self, name: str) -> SourceState:
        r = getattr(self.last, name) if self.last is not None else None
        v = r.voltage if r else 0.0
        i = r.current if r else 0.0
        present = r is not None and v >= self.cfg.present_min_v
        connected = self.seq.reported is not None and name in self.seq.reported.closed
        soc: float | None = None
        if name in self.packs:
            p = self.packs[name]
            acc = p.account
            soc = p.soc
        elif name == "supercap":
            acc = self.supercap
            soc = energy_fraction(v, self.cfg.sc_rated_v) if r else None
        else:
            acc = self.fuel_cell
        if r is None or not present:
            health = "absent"
        elif name in self.seq.mismatched:
            health = "fault"
        elif name in self.packs and self.packs[name].collapsed:
            health = "collapse"
        elif name in self.packs and (self.packs[name].soc_source == "voltage" or (soc is not None and soc < 0.1)):
            health = "degraded"
        elif name == "fuel_cell" and connected and v < self.cfg.fc_min_v:
            health = "degraded"
        elif name == "supercap" and connected and self.sc_overvoltage(v):
            health = "degraded"
        else:
            health = "ok"
        return SourceState(present=present, connected=connected, voltage=v, current=i, soc=soc,
                           charge_ah=_cap(acc.charge_ah), energy_wh=min(acc.out_wh, 1e6),
                           energy_in_wh=min(acc.in_wh, 1e6), health=health)

    def state(self, stamp_ns: int) -> PowerState:
        return PowerState(stamp=stamp_ns, seq=0, configuration=self.configuration, active_pack=self.active_pack,
                          **{n: self.source_state(n) for n in SOURCES},
                          bus_v=self.last.bus_v if self.last else 0.0, lifetime_h=self.lifetime_h(),
                          hydrogen_used_g=min(self.hydrogen_g, 1e5), switching=self.seq.busy)

    def status(self) -> dict[str, Any]:
        t = self.seq.transition
        return {
            "configuration": self.configuration,
            "active_pack": self.active_pack,
            "backup_pack": backup_of(self.active_pack),
            "phase": self.seq.phase.value,
            "transition": None if t is None else {"kind": t.kind, "reason": t.reason, "target": t.target.as_dict()},
            "commanded": None if self.seq.commanded is None else self.seq.commanded.as_dict(),
            "reported": None if self.seq.reported is None else self.seq.reported.as_dict(),
            "pending_switch": self.pending_switch,
            "switch_failures": self.switch_failures,
            "soc": self.socs(),
            "soc_source": {n: p.soc_source for n, p in self.packs.items()},
            "lifetime_slope_per_h": self.lifetime.slope_per_h(),
            "trigger": self.cfg.trigger,
        }


def _cap(x: float) -> float:
    return max(-_HEALTH_CAP, min(_HEALTH_CAP, x))


__all__ = ["PowerManager", "CommandError", "Command", "Note", "Finished"]
