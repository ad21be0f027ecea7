"""The mesh outlives the process holding the rendezvous endpoint (issue 9, "Under load and faults")."""

from __future__ import annotations

import signal
import time

from common import bus, keys
from common import messages as m
from tests.conftest import spawn, stop, wait_until


def wheel(i: int) -> m.WheelSpeeds:
    return m.WheelSpeeds(stamp=i + 1, seq=0, left_rad_s=10.0, right_rad_s=5.0, left_counts=1, right_counts=1,
                         dt_s=0.01, step=i)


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
        cmds: list[m.MotorCommand] = []
        b.subscribe(keys.MOTOR_CMD, lambda msg, _k: cmds.append(msg))
        pub = b.publisher(keys.WHEELS)
        time.sleep(1.0)  # gossip links the two non-holders directly
        pub.put(wheel(0))
        assert wait_until(lambda: len(cmds) == 1, 5)
        holder.send_signal(signal.SIGKILL)
        holder.wait(5)
        time.sleep(0.5)
        for i in range(1, 21):
            pub.put(wheel(i))
            time.sleep(0.01)
        assert wait_until(lambda: len(cmds) == 21, 5), f"mesh lost traffic: {len(cmds)} of 21 answered"
        # a restarted service binds the free rendezvous again and joins the mesh (under another name:
        # a second "example" of robot t1 refuses to start while the first is alive)
        newcomer = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous, "--robot", "t1",
                          "--name", "example_b"])
        assert bus.wait_for_liveliness(s, keys.health_token("t1", "example_b"), 15)
        time.sleep(2.5)  # the old peers retry the rendezvous about every second
        n0 = len(cmds)
        pub.put(wheel(100))
        # both the old echo and the newcomer answer
        assert wait_until(lambda: len(cmds) - n0 == 2, 10), f"newcomer did not rejoin: {len(cmds) - n0} answers"
        b.close()
    finally:
        if s is not None:
            s.close()
        for p in (holder, echo, newcomer):
            if p is not None and p.poll() is None:
                stop(p)
