"""The collapse detector's lockstep ordering (services/collapse_detector/lockstep.py), without a bus: where
each power state lands in the io/power stream, and that this does not depend on the arrival interleaving."""

from __future__ import annotations

from dataclasses import dataclass

from hypothesis import given, settings
from hypothesis import strategies as st

from services.collapse_detector.lockstep import APPLY_LAG_NS, Lockstep

MS = 1_000_000


@dataclass(frozen=True)
class Msg:
    stamp: int
    name: str


def sample(t_ms: int) -> Msg:
    return Msg(t_ms * MS, f"x{t_ms}")


def state(t_ms: int) -> Msg:
    return Msg(t_ms * MS, f"s{t_ms}")


def names(steps) -> list[str]:
    return [m.name for _kind, m in steps]


def run(order: Lockstep, arrivals: list[Msg]) -> list[str]:
    out = []
    for m in arrivals:
        out += names(order.state(m) if m.name.startswith("s") else order.sample(m))
    return out


def test_off_the_simulator_everything_passes_at_once_in_arrival_order():
    order: Lockstep = Lockstep(simulated=False, peer_alive=True)
    arrivals = [sample(0), state(900), sample(10), state(20), sample(2000)]
    assert run(order, arrivals) == ["x0", "s900", "x10", "s20", "x2000"]
    assert not order.held and not order.waiting


def test_a_state_lands_before_the_first_sample_stamped_after_its_stamp_plus_the_lag():
    order: Lockstep = Lockstep(simulated=True, peer_alive=False)  # no peer to wait for: samples pass
    lag_ms = APPLY_LAG_NS // MS
    out = run(order, [sample(0), state(100), sample(100 + lag_ms), sample(101 + lag_ms)])
    assert out == ["x0", f"x{100 + lag_ms}", "s100", f"x{101 + lag_ms}"]  # at lag exactly: not yet


def test_a_state_whose_place_has_passed_is_applied_at_once():
    order: Lockstep = Lockstep(simulated=True)
    assert run(order, [sample(5000), state(1000)]) == ["x5000", "s1000"]


def test_samples_wait_for_the_states_while_the_peer_is_live():
    order: Lockstep = Lockstep(simulated=True, peer_alive=True)
    lag_ms = APPLY_LAG_NS // MS
    assert run(order, [sample(lag_ms - 1)]) == [f"x{lag_ms - 1}"]  # no state can be due before it
    assert run(order, [sample(lag_ms + 10), sample(lag_ms + 20)]) == []  # the states have not got there
    assert run(order, [state(10)]) == [f"x{lag_ms + 10}"]  # s10 is due after x(lag+10): held
    assert order.held == [state(10)] and order.waiting == [sample(lag_ms + 20)]
    assert run(order, [state(20)]) == ["s10", f"x{lag_ms + 20}"]
    assert names(order.peer(False)) == []


def test_a_peer_that_goes_releases_the_waiting_samples():
    order: Lockstep = Lockstep(simulated=True, peer_alive=True)
    assert run(order, [sample(1000), sample(1010)]) == []
    assert names(order.peer(False)) == ["x1000", "x1010"]
    assert run(order, [sample(1020)]) == ["x1020"]  # and no longer waits


def test_bounds_a_stalled_peer_cannot_hold_the_detector_up():
    order: Lockstep = Lockstep(simulated=True, peer_alive=True, max_waiting=3, max_held=2)
    assert run(order, [sample(1000 + i) for i in range(4)]) == ["x1000"]  # the 4th lets the oldest through
    assert order.late == 1 and len(order.waiting) == 3
    order2: Lockstep = Lockstep(simulated=True, max_held=2)
    assert run(order2, [state(10), state(20), state(30)]) == ["s30"]  # held is full: applied at once
    assert order2.held == [state(10), state(20)]


@st.composite
def interleavings(draw):
    """One io/power stream (100 Hz) and one power-state stream (10 Hz) and an arrival order of the two
    that keeps each stream's own order (one publisher each, in order), the states up to 1.5 s behind."""
    n = draw(st.integers(1, 150))
    samples = [sample(10 * i) for i in range(n)]
    states = [state(100 * i + draw(st.integers(0, 9))) for i in range(n // 10 + 1)]
    arrivals, i, j = [], 0, 0
    while i < len(samples) or j < len(states):
        behind = samples[i - 1].stamp - states[j].stamp if i and j < len(states) else 0
        take_sample = i < len(samples) and (j >= len(states) or (behind < 1500 * MS and draw(st.booleans())))
        if take_sample:
            arrivals.append(samples[i])
            i += 1
        else:
            arrivals.append(states[j])
            j += 1
    return samples, states, arrivals


@settings(max_examples=200, deadline=None)
@given(interleavings(), interleavings())
def test_every_interleaving_gives_the_same_steps(a, b):
    """The invariant: with the peer live and within the bounds, the steps depend on the two streams only."""
    samples, states, arrivals = a
    _s, _p, other = b
    # the other draw's pattern of "sample or state" applied to this draw's streams: a second interleaving
    pattern = [m.name.startswith("x") for m in other]
    second, i, j = [], 0, 0
    for is_sample in pattern + [True] * len(samples) + [False] * len(states):
        if is_sample and i < len(samples):
            second.append(samples[i])
            i += 1
        elif not is_sample and j < len(states):
            second.append(states[j])
            j += 1
    results = []
    for arr in (arrivals, second):
        order: Lockstep = Lockstep(simulated=True, peer_alive=True)
        out = run(order, arr) + names(order.peer(False))
        results.append((out, [m.name for m in order.held]))
        assert order.late == 0
        assert [n for n in out if n.startswith("x")] == [m.name for m in samples]  # each sample once, in order
    assert results[0] == results[1]
