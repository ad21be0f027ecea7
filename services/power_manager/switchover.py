"""Make-before-break relay sequencing with relay-feedback confirmation, interlock and rollback.

Every change of the relay pattern S1–S4 (thesis §4.4, Fig. 43) goes through one
:class:`Sequencer` so the bus never goes dark (thesis §5.3.2: the dying battery is replaced by the
backup "in real time" while the wheel-speed control carries on):

1. MAKE: close every source the target needs while keeping the present ones closed
   (pattern = present ∪ target) and wait until the relay feedback (io/relays) reports it.
2. CONFIRM (pack switch only): on the power samples, the new source must carry current (or, with
   no load, sit at the bus voltage) and the bus must be healthy (≥ ``bus_min_v``) for
   ``confirm_samples`` consecutive samples.
3. BREAK: open what the target does not need, wait for the feedback.

A relay that does not report the commanded state within ``relay_timeout_s`` (200 ms by default), or
a backup that never carries the load within ``confirm_timeout_s``, raises an event and rolls back to
the last pattern the feedback confirmed. The interlock refuses any command that would leave the bus
without a live source: a command either only closes contacts, or keeps closed at least one source
that the feedback reports closed and whose voltage is live.

Pure logic: time is passed in (ns on the service clock); outputs are :class:`Command`,
:class:`Note` and :class:`Finished` actions for the caller to publish.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from common.messages import SOURCES, PowerSample
from services.power_manager.configurations import Pattern

NS = 1_000_000_000


@dataclass(frozen=True)
class SwitchSettings:
    relay_timeout_s: float = 0.2  # requirement: relay feedback within 200 ms
    confirm_timeout_s: float = 1.0
    confirm_samples: int = 3  # consecutive 100 Hz power samples (30 ms)
    confirm_current_a: float = 0.2
    voltage_match_v: float = 1.5  # blocking-diode drop (D1, D2) + sensor tolerance
    bus_min_v: float = 20.0
    live_min_v: float = 5.0


@dataclass(frozen=True)
class Command:
    pattern: Pattern
    reason: str


@dataclass(frozen=True)
class Note:
    kind: str
    level: str
    text: str
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Finished:
    kind: str
    ok: bool
    reason: str
    target: Pattern
    confirm: str | None


class Phase(StrEnum):
    IDLE = "idle"
    MAKE = "make"
    CONFIRM = "confirm"
    BREAK = "break"
    ROLLBACK = "rollback"


class Refused(Exception):
    """A request the sequencer will not carry out (busy, interlock); one-line reason."""


@dataclass
class Transition:
    kind: str
    reason: str
    origin: Pattern | None
    make: Pattern
    target: Pattern
    confirm: str | None
    phase: Phase
    phase_ns: int
    good_samples: int = 0
    rollback_to: Pattern | None = None
    failure: str = ""


Action = Command | Note | Finished


class Sequencer:
    def __init__(self, settings: SwitchSettings | None = None) -> None:
        self.s = settings or SwitchSettings()
        self.commanded: Pattern | None = None
        self.reported: Pattern | None = None
        self.confirmed: Pattern | None = None
        self.live: frozenset[str] | None = None
        self.transition: Transition | None = None
        self._mismatch_since: int | None = None
        self._mismatch_noted = False
        self.mismatched: frozenset[str] = frozenset()
        self.history: list[Pattern] = []  # every pattern commanded, in order (tests, status)

    # --- queries ------------------------------------------------------------------------
    @property
    def busy(self) -> bool:
        return self.transition is not None

    @property
    def phase(self) -> Phase:
        return self.transition.phase if self.transition else Phase.IDLE

    def allowed(self, cmd: Pattern) -> tuple[bool, str]:
        """The interlock: never open the last connected live source."""
        if not cmd.closed:
            return False, "interlock: refusing to open every source"
        if self.reported is None or cmd.closed >= self.reported.closed:
            return True, ""
        live = self.live if self.live is not None else self.reported.closed
        keep = cmd.closed & self.reported.closed & live
        if not keep:
            return False, (f"interlock: {cmd.describe()} would open the last connected live source "
                           f"(connected: {self.reported.describe()})")
        return True, ""

    # --- inputs -------------------------------------------------------------------------
    def request(self, target: Pattern, kind: str, reason: str, now_ns: int, confirm: str | None = None) -> list[Action]:
        """Start a make-before-break transition to ``target``; raises :class:`Refused`."""
        if self.transition is not None and self.reported is None and self.transition.phase is Phase.MAKE:
            self.transition = None  # never confirmed (no relay feedback yet): the new request supersedes it
        if self.transition is not None:
            raise Refused(f"busy: {self.transition.kind} to {self.transition.target.describe()} "
                          f"in phase {self.transition.phase.value}")
        if not target.closed:
            raise Refused("interlock: refusing to open every source")
        base = self.reported if self.reported is not None else self.commanded
        make = (base | target) if base is not None else target
        ok, why = self.allowed(make)
        if not ok:
            raise Refused(why)
        self.transition = Transition(kind=kind, reason=reason, origin=self.confirmed or base, make=make,
                                     target=target, confirm=confirm, phase=Phase.MAKE, phase_ns=now_ns)
        actions: list[Action] = []
        if make != self.commanded:
            actions.append(self._command(make, f"{reason} (make)" if make != target else reason))
        actions += self._advance(now_ns)
        return actions

    def on_relays(self, reported: Pattern, now_ns: int) -> list[Action]:
        first = self.reported is None
        self.reported = reported
        t = self.transition
        if first and t is not None:
            t.phase_ns = now_ns  # the feedback link just appeared: start the timeout now
        if reported == self.commanded:
            self.confirmed = reported
            self._mismatch_since = None
            self._mismatch_noted = False
            self.mismatched = frozenset()
        elif self._mismatch_since is None:
            self._mismatch_since = now_ns
        return self._advance(now_ns)

    def on_power(self, sample: PowerSample, now_ns: int) -> list[Action]:
        self.live = frozenset(s for s in SOURCES if getattr(sample, s).voltage >= self.s.live_min_v)
        t = self.transition
        if t is None or t.phase is not Phase.CONFIRM or t.confirm is None:
            return []
        src = getattr(sample, t.confirm)
        carries = src.current >= self.s.confirm_current_a or (
            sample.load_a < self.s.confirm_current_a and abs(src.voltage - sample.bus_v) <= self.s.voltage_match_v)
        closed = self.reported is not None and t.confirm in self.reported.closed
        if closed and carries and sample.bus_v >= self.s.bus_min_v:
            t.good_samples += 1
        else:
            t.good_samples = 0
        if t.good_samples >= self.s.confirm_samples:
            return self._break(now_ns)
        return []

    def tick(self, now_ns: int) -> list[Action]:
        actions: list[Action] = []
        t = self.transition
        timeout = int(self.s.relay_timeout_s * NS)
        if t is not None and self.reported is not None:
            age = now_ns - t.phase_ns
            if t.phase is Phase.MAKE and age > timeout:
                actions.append(self._timeout_note(t.make))
                actions += self._rollback(t.origin, now_ns, "relay feedback timeout while closing")
            elif t.phase is Phase.CONFIRM and age > int(self.s.confirm_timeout_s * NS):
                actions.append(Note("switch_unconfirmed", "warning",
                                    f"{t.confirm} did not take the load with the bus ≥ {self.s.bus_min_v:g} V "
                                    f"within {self.s.confirm_timeout_s:g} s; rolling back", {"source": t.confirm}))
                actions += self._rollback(t.origin, now_ns, f"{t.confirm} did not take the load")
            elif t.phase is Phase.BREAK and age > timeout:
                actions.append(self._timeout_note(t.target))
                actions += self._rollback(t.make, now_ns, "relay feedback timeout while opening")
            elif t.phase is Phase.ROLLBACK and age > timeout:
                actions.append(self._timeout_note(t.rollback_to or t.make))
                actions.append(Note("rollback_failed", "error",
                                    f"rollback to {(t.rollback_to or t.make).describe()} not confirmed by the relays"))
                actions += self._finish(ok=False, why=t.failure + "; rollback not confirmed")
        elif t is None and self._mismatch_since is not None and self.commanded is not None \
                and self.reported is not None and now_ns - self._mismatch_since > timeout:
            self.mismatched = self.reported.closed ^ self.commanded.closed
            if not self._mismatch_noted:
                self._mismatch_noted = True
                actions.append(Note("relay_mismatch", "error",
                                    f"relays report {self.reported.describe()} but {self.commanded.describe()} "
                                    f"is commanded ({', '.join(sorted(self.mismatched))} disagree)",
                                    {"sources": ",".join(sorted(self.mismatched))}))
        return actions

    # --- internals ----------------------------------------------------------------------
    def _command(self, pattern: Pattern, reason: str) -> Command:
        self.commanded = pattern
        self.history.append(pattern)
        self._mismatch_since, self._mismatch_noted, self.mismatched = None, False, frozenset()
        if self.reported == pattern:
            self.confirmed = pattern
        return Command(pattern, reason)

    def _timeout_note(self, expected: Pattern) -> Note:
        bad = sorted(expected.closed ^ (self.reported.closed if self.reported else frozenset()))
        self.mismatched = frozenset(bad)
        return Note("relay_timeout", "warning",
                    f"relay feedback did not report {expected.describe()} within "
                    f"{self.s.relay_timeout_s * 1000:.0f} ms "
                    f"(reported {self.reported.describe() if self.reported else 'nothing'}; {', '.join(bad)} disagree)",
                    {"sources": ",".join(bad)})

    def _advance(self, now_ns: int) -> list[Action]:
        t = self.transition
        if t is None or self.reported is None:
            return []
        if t.phase is Phase.MAKE and self.reported == t.make:
            if t.confirm is not None and t.make != t.target:
                t.phase, t.phase_ns, t.good_samples = Phase.CONFIRM, now_ns, 0
                return []
            return self._break(now_ns)
        if t.phase is Phase.BREAK and self.reported == t.target:
            return self._finish(ok=True)
        if t.phase is Phase.ROLLBACK and self.reported == t.rollback_to:
            return self._finish(ok=False, why=t.failure)
        return []

    def _break(self, now_ns: int) -> list[Action]:
        t = self.transition
        assert t is not None
        if t.target == t.make:
            return self._finish(ok=True)
        ok, why = self.allowed(t.target)
        if not ok:
            t.failure = why
            note = Note("interlock", "error", f"{why}; staying at {t.make.describe()}")
            return [note] + self._finish(ok=False, why=why)
        t.phase, t.phase_ns = Phase.BREAK, now_ns
        actions: list[Action] = [self._command(t.target, f"{t.reason} (break)")]
        return actions + self._advance(now_ns)

    def _rollback(self, to: Pattern | None, now_ns: int, why: str) -> list[Action]:
        t = self.transition
        assert t is not None
        t.failure = why
        if to is None:
            return [Note("rollback", "error", f"{why}; no confirmed pattern to roll back to")] + \
                self._finish(ok=False, why=why)
        ok, iwhy = self.allowed(to)
        if not ok:
            return [Note("interlock", "error", f"{why}; cannot roll back: {iwhy}")] + self._finish(ok=False, why=why)
        t.phase, t.phase_ns, t.rollback_to = Phase.ROLLBACK, now_ns, to
        actions: list[Action] = [Note("rollback", "warning", f"{why}: rolling back to {to.describe()}")]
        if to != self.commanded:
            actions.append(self._command(to, f"rollback: {why}"))
        return actions + self._advance(now_ns)

    def _finish(self, ok: bool, why: str = "") -> list[Action]:
        t = self.transition
        assert t is not None
        self.transition = None
        return [Finished(kind=t.kind, ok=ok, reason=t.reason if ok else why, target=t.target, confirm=t.confirm)]
