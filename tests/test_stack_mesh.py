"""The mesh outlives the process holding the rendezvous endpoint (gossip links every pair of peers)."""

from __future__ import annotations

import signal
import time
from collections import Counter

import pytest

from common import bus, keys
from common import messages as m
from tests.conftest import spawn, stop, wait_until

pytestmark = pytest.mark.slow  # long integration test (deselect with -m "not slow")


def wheel(i: int) -> m.WheelSpeeds:
    return m.WheelSpeeds(stamp=i + 1, seq=0, left_rad_s=10.0, right_rad_s=5.0, left_counts=1, right_counts=1,
                         dt_s=0.01, step=i)


def peers(s) -> set[str]:
    """ZIDs of the peers this session has a direct link to (peers do not forward for each other)."""
    return {str(z) for z in s.info.peers_zid()}


def test_rendezvous_holder_dies_mesh_survives_and_newcomer_rejoins(rendezvous):
    holder = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous, "--robot", "h1"])
    s = None
    echo = newcomer = None
    try:
        probe = bus.open_session(None, rendezvous)
        assert bus.wait_for_liveliness(probe, keys.health_token("h1", "example"), 15)
        probe.close()
        # the holder has bound the rendezvous; these two only connect to it and listen on ephemeral ports
        echo = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous, "--robot", "t1"])
        s = bus.open_session(None, rendezvous)
        assert bus.wait_for_liveliness(s, keys.health_token("t1", "example"), 15)
        b = bus.Bus(s, "t1")
        answers: Counter[int] = Counter()  # motor commands per wheel step
        b.subscribe(keys.MOTOR_CMD, lambda msg, _k: answers.update([msg.answers_step]))
        pub = b.publisher(keys.WHEELS)
        assert wait_until(lambda: len(peers(s)) == 2, 15), "gossip never linked the two non-holders directly"
        before_kill = peers(s)
        assert answered_by(1, pub, answers, range(0, 1000)), "the echo never answered"
        holder.send_signal(signal.SIGKILL)
        holder.wait(5)
        assert wait_until(lambda: len(peers(s)) == 1, 15), "the holder's link never closed"
        after_kill = range(1000, 1020)
        for i in after_kill:
            pub.put(wheel(i))
            time.sleep(0.01)
        assert wait_until(lambda: answered(answers, after_kill) == 20, 5), \
            f"mesh lost traffic: {answered(answers, after_kill)} of 20 answered"
        # a restarted service binds the free rendezvous again and joins the mesh (under another name:
        # a second "example" of robot t1 refuses to start while the first is alive)
        newcomer = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous, "--robot", "t1",
                          "--name", "example_b"])
        # the old peers retry the rendezvous about every second: wait for the newcomer's link
        assert wait_until(lambda: len(peers(s) - before_kill) == 1, 30), "newcomer never linked"
        # both the old echo and the newcomer answer the same sample
        assert answered_by(2, pub, answers, range(2000, 3000)), f"newcomer did not rejoin: {answers.most_common(3)}"
        b.close()
    finally:
        if s is not None:
            s.close()
        for p in (holder, echo, newcomer):
            if p is not None and p.poll() is None:
                stop(p)


def answered_by(n: int, pub, answers: Counter[int], steps: range) -> bool:
    """Publish fresh wheel samples (5 Hz) until one of them has ``n`` answers (a readiness wait, 15 s)."""
    fresh = iter(steps)

    def probe() -> bool:
        pub.put(wheel(next(fresh)))
        return any(c >= n for k, c in list(answers.items()) if k in steps)

    return wait_until(probe, 15, period=0.2)


def answered(answers: Counter[int], steps: range) -> int:
    return sum(c for k, c in list(answers.items()) if k in steps)
