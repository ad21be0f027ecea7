"""Where the power manager's states fall in the io/power stream under the simulator (pure, no bus).

The collapse detector reads two publishers: io/power (the simulator, 100 Hz) and power/state (the
power manager, 10 Hz, another process). Where a state lands among the samples must not depend on the
two processes' pace, or a lockstep run is not repeatable. :class:`Lockstep` puts a state stamped
``t`` right before the first sample stamped after ``t + apply_lag_ns``, and holds a sample back until
the states have reached its stamp − ``apply_lag_ns`` (then every state due before it has arrived:
one publisher, in order). Invariant: with the peer live and neither bound reached, every
interleaving of the two streams' arrivals gives the same sequence of steps.

Off the simulator everything passes at once, in arrival order. The bounds keep a stalled or gone
power manager from holding the detector up: past ``max_waiting`` samples the oldest is let through
(counted in ``late``), past ``max_held`` states a new one is applied at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generic, Literal, Protocol, TypeVar

# A state is applied where the io/power stream passes its stamp + this lag (the power manager answers a
# lockstep step a few steps behind the simulator on a loaded host); its SOC is taken as of its stamp
# (detect.py), so the lag costs no accuracy.
APPLY_LAG_NS = 500_000_000
MAX_HELD = 100  # states waiting for io/power (10 s at 10 Hz): more are applied at once
MAX_WAITING = 200  # samples kept back for the states (2 s at 100 Hz): past that the power manager is taken as stalled


class Stamped(Protocol):
    @property
    def stamp(self) -> int: ...


S = TypeVar("S", bound=Stamped)  # an io/power sample
P = TypeVar("P", bound=Stamped)  # a power state
Step = tuple[Literal["sample"], S] | tuple[Literal["state"], P]


@dataclass
class Lockstep(Generic[S, P]):
    """The ordering state; each call returns the steps to take now, in order:
    ``("state", s)``: apply that power state; ``("sample", x)``: handle that io/power sample."""

    simulated: bool
    apply_lag_ns: int = APPLY_LAG_NS
    max_held: int = MAX_HELD
    max_waiting: int = MAX_WAITING
    peer_alive: bool = False  # the power manager's health token is live: wait for its states
    held: list[P] = field(default_factory=list)  # states stamped ahead of the samples released so far
    waiting: list[S] = field(default_factory=list)  # samples the states have not caught up with yet
    newest_sample: int = -1  # stamp of the newest sample released
    newest_state: int = -1  # stamp of the newest state received
    late: int = 0  # samples let through without waiting (max_waiting reached)

    def sample(self, msg: S) -> list[Step[S, P]]:
        """An io/power sample arrived."""
        out: list[Step[S, P]] = []
        if self.simulated and self.peer_alive and (self.waiting or self.newest_state + self.apply_lag_ns < msg.stamp):
            self.waiting.append(msg)
            if len(self.waiting) > self.max_waiting:
                self.late += 1
                self._release(self.waiting.pop(0), out)
            return out
        self._release(msg, out)
        return out

    def state(self, msg: P) -> list[Step[S, P]]:
        """A power state arrived: held for its place in the stream, or applied now if that has passed."""
        out: list[Step[S, P]] = []
        self.newest_state = max(self.newest_state, msg.stamp)
        if self.simulated and msg.stamp + self.apply_lag_ns >= self.newest_sample and len(self.held) < self.max_held:
            self.held.append(msg)
            self.held.sort(key=lambda s: s.stamp)
        else:
            out.append(("state", msg))
        while self.waiting and self.newest_state + self.apply_lag_ns >= self.waiting[0].stamp:
            self._release(self.waiting.pop(0), out)
        return out

    def peer(self, up: bool) -> list[Step[S, P]]:
        """The power manager came or went; gone, nothing more is waited for."""
        self.peer_alive = up
        out: list[Step[S, P]] = []
        while not up and self.waiting:
            self._release(self.waiting.pop(0), out)
        return out

    def _release(self, msg: S, out: list[Step[S, P]]) -> None:
        while self.held and self.held[0].stamp + self.apply_lag_ns < msg.stamp:  # in stamp order, at a fixed place
            out.append(("state", self.held.pop(0)))
        self.newest_sample = max(self.newest_sample, msg.stamp)
        out.append(("sample", msg))
