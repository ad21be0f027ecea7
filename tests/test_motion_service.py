"""The motion service over a real loopback Zenoh session: this test plays the simulator."""

from __future__ import annotations

import threading
import time

import pytest

from common import bus, keys
from common import messages as m
from tests.conftest import spawn, stop, wait_linked, wait_until


class Peer:
    """Publishes what the simulator would and collects what motion says."""

    def __init__(self, session):
        self.b = bus.Bus(session, "t1")
        self.lock = threading.Lock()
        self.cmds: list[m.MotorCommand] = []
        self.states: list[m.MotionState] = []
        self.diags: list[m.Diagnostics] = []
        self.b.subscribe(keys.MOTOR_CMD, lambda msg, _k: self._add(self.cmds, msg))
        self.b.subscribe(keys.MOTION_STATE, lambda msg, _k: self._add(self.states, msg))
        self.b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: self._add(self.diags, msg), service="motion")
        self.events: list[m.Event] = []
        self.b.subscribe(keys.EVENTS, lambda msg, _k: self._add(self.events, msg), service="motion")
        self.wheels = self.b.publisher(keys.WHEELS)
        self.enu = self.b.publisher(keys.GPS_ENU)
        self.mission = self.b.publisher(keys.MISSION)
        self.power = self.b.publisher(keys.POWER)
        self.raw = session.declare_publisher(keys.WHEELS.key("t1"))
        self.step = 0
        self.power_sample: m.PowerSample | None = None  # sent with every wheel sample, as io_bridge does

    def _add(self, box, msg):
        with self.lock:
            box.append(msg)

    def send(self, seconds: float, gps: bool = True, e: float = 0.0, n: float = 0.0) -> list[int]:
        """100 Hz wheel samples (and power samples, 10 Hz ENU fixes); returns the seqs sent."""
        seqs = []
        for k in range(int(seconds * 100)):
            if self.power_sample is not None:
                self.power.put(self.power_sample.model_copy(update={"stamp": 0, "seq": 0}))
            if gps and k % 10 == 0:
                self.enu.put(m.EnuPosition(stamp=0, seq=0, e_m=e, n_m=n, u_m=0.0, valid=True, origin_lat_deg=25.31,
                                           origin_lon_deg=55.49, origin_alt_m=0.0))
            msg = self.wheels.put(m.WheelSpeeds(stamp=0, seq=0, left_rad_s=0.0, right_rad_s=0.0, left_counts=0,
                                                right_counts=0, dt_s=0.01, step=self.step))
            seqs.append(msg.seq)
            self.step += 1
            time.sleep(0.01)
        return seqs

    def cmds_for(self, seqs):
        with self.lock:
            return [c for c in self.cmds if c.answers_seq in set(seqs)]

    def last_state(self):
        with self.lock:
            return self.states[-1] if self.states else None


@pytest.fixture
def motion(rendezvous, session):
    proc = spawn(["-m", "common.cli", "run", "motion", "--rendezvous", rendezvous, "--robot", "t1",
                  "--set", "motion.gps_timeout_s=0.5"])
    try:
        assert bus.wait_for_liveliness(session, keys.health_token("t1", "motion"), 30), "motion never came up"
        peer = Peer(session)
        assert wait_linked(session, "t1", "motion", [t.key("t1") for t in (keys.WHEELS, keys.GPS_ENU, keys.MISSION,
                                                                          keys.POWER)])
        yield peer, proc
        peer.b.close()
    finally:
        stop(proc)


def test_answers_every_sample_goes_stale_and_resumes(motion):
    peer, proc = motion
    reading = m.SourceReading(voltage=12.0, current=1.0)
    peer.power_sample = m.PowerSample(stamp=0, seq=0, bus_v=12.0, load_a=1.0, battery1=reading,
                                      battery2=m.SourceReading(voltage=24.0, current=0.0),
                                      supercap=m.SourceReading(voltage=0.0, current=0.0),
                                      fuel_cell=m.SourceReading(voltage=0.0, current=0.0),
                                      motor_left_a=0.5, motor_right_a=0.5)
    seqs = peer.send(1.0)
    assert wait_until(lambda: len(peer.cmds_for(seqs)) == len(seqs), 5)
    cmds = peer.cmds_for(seqs)
    assert sorted(c.answers_seq for c in cmds) == seqs  # exactly one answer per sample
    assert {c.answers_step for c in cmds} == set(range(len(seqs)))
    driving = cmds[-1]
    assert driving.enable and driving.left_v > 0.5 and driving.right_v > 0.5  # start moving along the loop
    assert max(max(abs(c.left_v), abs(c.right_v)) for c in cmds) <= 12.0 + 1e-9  # limited by the io/power bus_v
    assert peer.last_state().mode == "driving"

    # GPS goes quiet: zero volts, "stale" with the reason, still one answer per sample.
    seqs = peer.send(1.0, gps=False)
    assert wait_until(lambda: len(peer.cmds_for(seqs)) == len(seqs), 5)
    tail = peer.cmds_for(seqs)[-20:]
    assert all(c.left_v == 0.0 and c.right_v == 0.0 and not c.enable for c in tail)
    st = peer.last_state()
    assert st.mode == "stale" and "gps/enu" in st.stale_reason

    # GPS back: driving again.
    seqs = peer.send(0.5)
    assert wait_until(lambda: len(peer.cmds_for(seqs)) == len(seqs), 5)
    assert peer.cmds_for(seqs)[-1].left_v > 0.0
    assert peer.last_state().mode == "driving"

    # No wheel samples: one zero command of its own, and the stale reason names io/wheels.
    n_before = len(peer.cmds)
    assert wait_until(lambda: len(peer.cmds) > n_before, 2), "no zero command of motion's own"
    with peer.lock:
        extra = peer.cmds[n_before:]
    assert extra and all(c.answers_seq == -1 and c.left_v == 0.0 and not c.enable for c in extra)
    assert wait_until(lambda: peer.last_state().mode == "stale" and "io/wheels" in peer.last_state().stale_reason, 2)

    # A malformed wheel sample is rejected and counted; the service keeps answering.
    peer.raw.put(b'{"stamp": 1, "seq": 1, "left_rad_s": "fast"}')
    seqs = peer.send(0.3)
    assert wait_until(lambda: len(peer.cmds_for(seqs)) == len(seqs), 5)
    assert wait_until(lambda: any(d.counters.get("rejected", 0) >= 1 for d in peer.diags), 3)
    assert proc.poll() is None


def test_new_mission_runs_to_done(motion):
    peer, _proc = motion
    peer.send(0.2)
    peer.mission.put(m.MissionPath(stamp=0, seq=0, name="short", speed_m_s=1.0, goal_tolerance_m=0.5,
                                   waypoints=[m.Waypoint(e_m=0.0, n_m=0.0), m.Waypoint(e_m=0.3, n_m=0.0)]))
    assert wait_until(lambda: any(e.kind == "mission" and "'short'" in e.text for e in peer.events), 5), peer.events
    seqs = peer.send(1.0)
    assert wait_until(lambda: len(peer.cmds_for(seqs)) == len(seqs), 5)
    assert wait_until(lambda: peer.last_state().mode == "done", 2)
    st = peer.last_state()
    assert st.goal_reached and st.progress == 1.0
    assert all(c.left_v == 0.0 and c.right_v == 0.0 for c in peer.cmds_for(seqs)[-10:])


def test_bad_mission_file_is_one_line_error(tmp_path):
    bad = tmp_path / "m.json"
    bad.write_text('{"waypoints": [[0, 0]]}')
    proc = spawn(["-m", "common.cli", "run", "motion", "--rendezvous", "tcp/127.0.0.1:1", "--mission", str(bad)])
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 2
    assert out.strip().splitlines()[-1].startswith("hpr run motion: error:") and str(bad) in out


def test_lockstep_on_the_sim_clock(rendezvous, session):
    """As the simulator drives it: sim/clock then io/wheels each 10 ms step, waiting for each answer;
    GPS silence is measured in simulated time (faster than real time here)."""
    proc = spawn(["-m", "common.cli", "run", "motion", "--rendezvous", rendezvous, "--robot", "t1", "--clock", "sim"])
    try:
        assert bus.wait_for_liveliness(session, keys.health_token("t1", "motion"), 30)
        b = bus.Bus(session, "t1")
        got: dict[int, m.MotorCommand] = {}
        states: list[m.MotionState] = []
        ev = threading.Event()

        def on_cmd(msg, _k):
            if msg.answers_step >= 0:
                got[msg.answers_step] = msg
                ev.set()

        b.subscribe(keys.MOTOR_CMD, on_cmd)
        b.subscribe(keys.MOTION_STATE, lambda msg, _k: states.append(msg))
        clock, wheels, enu = b.publisher(keys.SIM_CLOCK), b.publisher(keys.WHEELS), b.publisher(keys.GPS_ENU)
        assert wait_linked(session, "t1", "motion", [clock.key, wheels.key, enu.key])
        for k in range(1, 301):
            stamp = k * 10_000_000
            ev.clear()
            clock.put(m.Clock(stamp=stamp, seq=0, step=k, dt_s=0.01, lockstep=True))
            if k <= 100 and k % 10 == 0:  # GPS for the first simulated second only
                enu.put(m.EnuPosition(stamp=stamp, seq=0, e_m=0.0, n_m=0.0, u_m=0.0, valid=True, origin_lat_deg=25.31,
                                      origin_lon_deg=55.49, origin_alt_m=0.0))
            wheels.put(m.WheelSpeeds(stamp=stamp, seq=0, left_rad_s=0.0, right_rad_s=0.0, left_counts=0,
                                     right_counts=0, dt_s=0.01, step=k))
            assert ev.wait(2.0), f"no answer to step {k}"
        assert sorted(got) == list(range(1, 301))
        assert got[150].left_v > 0.0  # 0.5 s of simulated GPS silence: still driving
        assert got[300].left_v == 0.0 and not got[300].enable  # > 1 s simulated: stale
        assert wait_until(lambda: states and states[-1].mode == "stale", 2)
        assert 0 < states[-1].stamp <= 300 * 10_000_000 and states[-1].stamp % 10_000_000 == 0  # sim time
        b.close()
    finally:
        stop(proc)
