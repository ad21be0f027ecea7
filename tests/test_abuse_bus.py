"""Bus-level abuse against a running `hpr up --sim` over real Zenoh (trust boundaries, docs/security.md).

Two kinds of attacker: anyone at the documented rendezvous without credentials (a plain client and a
plain peer), and an authorised identity that misbehaves (the simulator's own certificate from the run
folder sending forged stamps and malformed payloads). Each case asserts what must hold while it
runs: the robot keeps driving, the power manager keeps counting charge, nothing unauthorised takes
effect, and the rejects are counted and reported as ``degraded``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from common import bus, keys
from common import messages as m
from tests.conftest import ROOT, free_port, plain_client, wait_until
from tests.power_helpers import sample as power_sample

FUTURE = 2**62  # the forged stamp of the abuse report (year 2116)


def hpr_up(rendezvous: str, robot: str, run_dir: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "common.cli", "up", "--sim", "--sources", "battery", "--speed",
                             "2.0", "--rendezvous", rendezvous, "--robot", robot, "--json", "--quiet",
                             "--wall-timeout", "900", "--run-dir", str(run_dir), *extra], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


@dataclass
class Stack:
    robot: str
    rendezvous: str
    run_dir: Path
    proc: subprocess.Popen
    observer: zenoh.Session
    lock: threading.Lock = field(default_factory=threading.Lock)
    motion: list[m.MotionState] = field(default_factory=list)
    power: list[m.PowerState] = field(default_factory=list)
    relays: list[m.RelayState] = field(default_factory=list)
    samples: list[m.PowerSample] = field(default_factory=list)
    missions: list[str] = field(default_factory=list)
    diags: dict[str, m.Diagnostics] = field(default_factory=dict)
    diag_states: dict[str, list[str]] = field(default_factory=dict)

    def on(self, name: str):
        def handler(msg, _key):
            with self.lock:
                if name == "diag":
                    self.diags[msg.service] = msg
                    self.diag_states.setdefault(msg.service, []).append(msg.state)
                elif name == "mission":
                    self.missions.append(msg.name)
                else:
                    getattr(self, name).append(msg)
        return handler

    def identity(self, name: str) -> zenoh.Session:
        """A session with one of the run's own identities (an authorised but misbehaving publisher)."""
        return bus.open_session(self.run_dir / "zenoh.json5", identity=name)

    def charge(self) -> float:
        with self.lock:
            return self.power[-1].battery1.charge_ah

    def distance(self) -> float:
        with self.lock:
            return self.motion[-1].distance_m

    def assert_alive(self, window_s: float = 3.0) -> None:
        """Over ``window_s`` the robot drives on, charge keeps counting and no service restarted."""
        d0, q0, n0 = self.distance(), self.charge(), len(self.motion)
        assert wait_until(lambda: self.distance() > d0 + 0.1 and self.charge() > q0, window_s + 10), \
            (self.distance() - d0, self.charge() - q0)
        with self.lock:
            recent = self.motion[n0:]
        assert recent and all(st.mode == "driving" for st in recent[-5:]), {st.mode for st in recent}
        assert self.proc.poll() is None, "hpr up ended"


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("abuse")
    rendezvous = f"tcp/127.0.0.1:{free_port()}"
    robot = f"ab{os.getpid()}"
    # the default loop, 20 laps (about 30 min at --speed 2): the stack outlives every case of this module
    mission = json.loads((ROOT / "services" / "motion" / "missions" / "default.json").read_text())
    mission["laps"] = 20
    mission_file = run_dir / "mission.json"
    mission_file.write_text(json.dumps(mission))
    proc = hpr_up(rendezvous, robot, run_dir / "run", "--mission", str(mission_file))
    opened: list[zenoh.Session] = []  # the operator's router holds the rendezvous once it is up

    def connect() -> bool:
        if proc.poll() is None and (s := bus.observer_session(rendezvous)) is not None:
            opened.append(s)
        return bool(opened) or proc.poll() is not None
    assert wait_until(connect, 60, period=0.2)
    observer = opened[0] if opened else None
    st = Stack(robot, rendezvous, run_dir / "run", proc, observer) if observer else None
    try:
        assert st is not None, proc.communicate()[1][-2000:]
        b = bus.Bus(observer, robot)
        b.subscribe(keys.MOTION_STATE, st.on("motion"))
        b.subscribe(keys.POWER_STATE, st.on("power"))
        b.subscribe(keys.RELAYS, st.on("relays"))
        b.subscribe(keys.POWER, st.on("samples"))
        b.subscribe(keys.MISSION, st.on("mission"))
        b.subscribe(keys.DIAGNOSTICS, st.on("diag"))
        assert wait_until(lambda: st.motion and st.motion[-1].mode == "driving" and st.power, 90), \
            "the stack never started driving"
        yield st
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
        if observer is not None:
            observer.close()


def anonymous_peer(rendezvous: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([rendezvous]))
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def test_unauthenticated_commands_take_no_effect(stack):
    """relay_cmd all-open at 20 Hz, ±28 V motor commands, a foreign mission, reset-soc and collapse reset."""
    attackers = [plain_client(stack.rendezvous), anonymous_peer(stack.rendezvous)]
    r = stack.robot
    open_all = bus.encode(m.RelayCommand(stamp=0, seq=0, battery1=False, battery2=False, supercap=False,
                                         fuel_cell=False, reason="attack"))
    foreign = bus.encode(m.MissionPath(stamp=0, seq=0, name="foreign", speed_m_s=1.0,
                                       waypoints=[m.Waypoint(e_m=0.0, n_m=0.0), m.Waypoint(e_m=500.0, n_m=500.0)]))
    try:
        for a in attackers:
            assert bus.wait_for_liveliness(a, keys.health_token(r, "power_manager"), 20), "attacker not linked"
        with stack.lock:
            soc2 = stack.power[-1].battery2.soc
            n_relays, n_samples = len(stack.relays), len(stack.samples)
        t_end = time.monotonic() + 4.0
        i = 0
        while time.monotonic() < t_end:
            for a in attackers:
                a.put(keys.RELAY_CMD.key(r), open_all)
                for sign in (1, -1):
                    cmd = m.MotorCommand(stamp=time.time_ns(), seq=i, left_v=28.0 * sign, right_v=-28.0 * sign)
                    a.put(keys.MOTOR_CMD.key(r), bus.encode(cmd))
                if i % 10 == 0:
                    a.put(keys.MISSION.key(r), foreign)
            i += 1
            time.sleep(0.05)  # 20 Hz, as in the report
        for a in attackers:
            reset = json.dumps({"op": "reset-soc", "pack": "battery2", "soc": 0.0}).encode()
            got = [x for x in a.get(keys.query_key(r, "power_manager", "cmd"), payload=reset, timeout=2.0)]
            assert not any(x.ok is not None for x in got), "power_manager answered an anonymous reset-soc"
            got = [x for x in a.get(keys.query_key(r, "collapse_detector", "reset"), payload=b"", timeout=2.0)]
            assert not any(x.ok is not None for x in got), "collapse_detector answered an anonymous reset"
        stack.assert_alive()
        with stack.lock:
            relays, samples = stack.relays[n_relays:], stack.samples[n_samples:]
            power, missions, motion = stack.power[-1], list(stack.missions), stack.motion[-20:]
        assert relays and all(x.battery1 for x in relays), "an anonymous relay command opened battery1"
        assert samples and min(x.bus_v for x in samples) > 20.0
        assert power.battery2.soc == soc2, "an anonymous reset-soc took effect"
        assert "foreign" not in missions and max(st.cross_track_m for st in motion) < 1.0
    finally:
        for a in attackers:
            a.close()
    # the operator's identity is answered on the same queryable (the path exists: the denial above is ACL)
    op = stack.identity("operator")
    try:
        assert bus.wait_for_liveliness(op, keys.health_token(r, "power_manager"), 20)
        got = [json.loads(x.ok.payload.to_bytes()) for x in op.get(keys.query_key(r, "power_manager", "cmd"),
                                                                    payload=b'{"op": "status"}', timeout=5.0)
               if x.ok is not None]
        assert got and got[0]["ok"] is True
    finally:
        op.close()


@pytest.mark.parametrize("topic", [keys.POWER, keys.WHEELS, keys.SIM_CLOCK])
def test_one_future_stamp_from_an_authorised_source_changes_nothing(stack, topic):
    """A valid sample stamped 2^62 on io/power, io/wheels or sim/clock, sent with the simulator's own identity."""
    r = stack.robot
    if topic is keys.POWER:
        msg: m.Message = power_sample(0, b1=(24.0, 2.0))
    elif topic is keys.WHEELS:
        msg = m.WheelSpeeds(stamp=0, seq=0, left_rad_s=1.0, right_rad_s=1.0, left_counts=1, right_counts=1, dt_s=0.01)
    else:
        msg = m.Clock(stamp=0, seq=0, step=10**9, dt_s=0.01)
    msg.stamp = FUTURE
    reader = {keys.POWER: "power_manager", keys.WHEELS: "motion", keys.SIM_CLOCK: "power_manager"}[topic]
    forger = stack.identity("sim")
    try:
        assert bus.wait_for_liveliness(forger, keys.health_token(r, reader), 20)
        time.sleep(0.5)  # gossip links the forger to every service directly
        before = stack.diags[reader].counters.get("rejected", 0)
        n_states = len(stack.diag_states.get(reader, []))
        forger.put(topic.key(r), bus.encode(msg), encoding=bus.encoding_for(topic.model))
        assert wait_until(lambda: stack.diags[reader].counters.get("rejected", 0) > before, 10), \
            f"{reader} did not count the forged {topic.suffix}"
        # degraded while it rejects (or worse: a service already stale for its own reasons stays stale)
        assert wait_until(lambda: {"degraded", "stale"} & set(stack.diag_states[reader][n_states:]), 10), \
            stack.diag_states[reader][n_states:]
        stack.assert_alive()
        # the stack's time did not jump: power/state stamps are still sim time, not 2^62
        with stack.lock:
            assert stack.power[-1].stamp < FUTURE // 2 and stack.motion[-1].stamp < FUTURE // 2
        assert wait_until(lambda: stack.diags[reader].state == "ok", 10), "never recovered to ok"
    finally:
        forger.close()


def test_bracket_bomb_and_oversize_payloads_are_counted(stack):
    r = stack.robot
    forger = stack.identity("sim")
    try:
        assert bus.wait_for_liveliness(forger, keys.health_token(r, "power_manager"), 20)
        time.sleep(0.5)
        before = stack.diags["power_manager"].counters.get("rejected", 0)
        enc = bus.encoding_for(m.PowerSample)
        # BLOCK: a 4 MB message travels as ~64 fragments, and under the default DROP a loaded host's full
        # transmit queue drops some, so the message never arrives — this test is about the receiver's bounds
        block = zenoh.CongestionControl.BLOCK
        forger.put(keys.POWER.key(r), b"[" * 200_000, encoding=enc, congestion_control=block)
        forger.put(keys.POWER.key(r), b"{" + b" " * (bus.MAX_PAYLOAD_BYTES + 10) + b"}", encoding=enc,
                   congestion_control=block)
        assert wait_until(lambda: stack.diags["power_manager"].counters.get("rejected", 0) >= before + 2, 15)
        stack.assert_alive()
    finally:
        forger.close()


def flood_distinct_keys(stack: Stack, n: int) -> None:
    """``n`` garbage payloads on as many distinct keys under collapse/, sent as the collapse detector."""
    r = stack.robot
    forger = stack.identity("collapse_detector")
    pid = int(subprocess.run(["pgrep", "-f", f"common.cli run power_manager --robot {r} "], capture_output=True,
                             text=True).stdout.split()[0])

    def rss_kb() -> int:
        return next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                    if line.startswith("VmRSS:"))
    log = stack.run_dir / "logs" / "power_manager.log"
    try:
        assert bus.wait_for_liveliness(forger, keys.health_token(r, "power_manager"), 20)
        time.sleep(0.5)
        before, rss0, log0 = stack.diags["power_manager"].counters.get("rejected", 0), rss_kb(), log.stat().st_size
        enc = bus.encoding_for(m.CollapseAlarm)
        for i in range(n):
            forger.put(f"hpr/{r}/collapse/k{i}", b"{", encoding=enc)
        # The power manager subscribes to the known packs' keys only, so the flood never reaches its
        # decoder; two fresh diagnostics later it must still be bounded, quiet and counting.
        seen = stack.diags["power_manager"].uptime_s
        assert wait_until(lambda: stack.diags["power_manager"].uptime_s >= seen + 2.0, 60)
        assert stack.diags["power_manager"].counters.get("rejected", 0) >= before
        counters = stack.diags["power_manager"].counters
        assert sum(1 for k in counters if k.startswith("rejected:")) <= bus.MAX_TRACKED_KEYS + 1
        assert rss_kb() - rss0 < 30_000, f"power_manager RSS grew by {rss_kb() - rss0} kB"
        assert log.stat().st_size - log0 < 200_000, "the reject log is not rate-limited"
        stack.assert_alive()
    finally:
        try:
            forger.close()
        except zenoh.ZError:  # zenoh may time out closing a session that just queued a million puts
            pass


def test_distinct_key_flood_stays_bounded(stack):
    flood_distinct_keys(stack, 50_000)


@pytest.mark.slow
def test_a_million_distinct_keys_stay_bounded(stack):
    flood_distinct_keys(stack, 1_000_000)


def test_a_second_stack_for_the_same_robot_refuses(stack, tmp_path):
    t0 = time.monotonic()
    second = hpr_up(stack.rendezvous, stack.robot, tmp_path / "second")
    out, err = second.communicate(timeout=60)
    elapsed = time.monotonic() - t0
    assert second.returncode == 2, (out, err[-2000:])
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"robot {stack.robot} already has a running stack" in lines[0], err
    assert not (tmp_path / "second" / "logs").exists(), "the second stack started services"
    assert elapsed < 30, elapsed
    stack.assert_alive()


def test_hpr_power_commands_with_the_operator_identity_only(stack):
    """`hpr power` as documented: with the run's config it is the operator; without, it is refused."""
    base = [sys.executable, "-m", "common.cli", "power", "set-sources", "battery+sc", "--robot", stack.robot,
            "--rendezvous", stack.rendezvous, "--json", "--timeout", "5"]
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_CONFIG"}
    anon = subprocess.run(base, cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)
    assert anon.returncode == 2 and "no power_manager answered" in anon.stderr, (anon.stdout, anon.stderr)
    with stack.lock:
        assert stack.power[-1].configuration == "battery"
    status = [sys.executable, "-m", "common.cli", "power", "status", *base[6:]]
    op = subprocess.run(status, cwd=ROOT, capture_output=True, text=True, timeout=60,
                        env=dict(env, ZENOH_CONFIG=str(stack.run_dir / "zenoh.json5")))
    assert op.returncode == 0 and json.loads(op.stdout)["ok"] is True, (op.stdout, op.stderr)
