"""power_manager as a real process over a loopback Zenoh network: restart continuity, switch-over, CLI.

The test plays the hardware side: a relay board that follows power/relay_cmd (or sticks), and a
100 Hz io/power stream whose currents follow the relays (the pack connected carries the load).
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

from common import bus, keys
from common import messages as m
from tests.conftest import spawn, stop, wait_linked, wait_until

ROBOT = "t1"
SOURCES = ("battery1", "battery2", "supercap", "fuel_cell")


class Hardware:
    """Relay board + power sensors on the bus (test side)."""

    def __init__(self, b: bus.Bus, load_a: float = 3.0) -> None:
        self.bus = b
        self.closed: set[str] = set()
        self.stuck: set[str] = set()  # relays that ignore commands
        self.load_a = load_a
        self.cmds: list[m.RelayCommand] = []
        self.states: list[m.PowerState] = []
        self.events: list[m.Event] = []
        self.diags: list[m.Diagnostics] = []
        self.min_bus_v = 1e9
        self.powered = False
        self._lock = threading.Lock()
        self.relay_pub = b.publisher(keys.RELAYS)
        self.power_pub = b.publisher(keys.POWER)
        self.alarm_pub = {p: b.publisher(keys.COLLAPSE, pack=p) for p in ("battery1", "battery2")}
        b.subscribe(keys.RELAY_CMD, self._on_cmd)
        b.subscribe(keys.POWER_STATE, lambda msg, _k: self.states.append(msg))
        b.subscribe(keys.POWER_EVENTS, lambda msg, _k: self.events.append(msg))
        b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: self.diags.append(msg), service="power_manager")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _on_cmd(self, msg: m.RelayCommand, _key: str) -> None:
        with self._lock:
            self.cmds.append(msg)
            want = {s for s in SOURCES if getattr(msg, s)}
            self.closed = (want - self.stuck) | (self.closed & self.stuck)
        self.publish_relays()

    def publish_relays(self) -> None:
        with self._lock:
            closed = set(self.closed)
        self.relay_pub.put(m.RelayState(stamp=time.time_ns(), seq=0, **{s: s in closed for s in SOURCES}))

    def sample(self) -> m.PowerSample:
        with self._lock:
            closed = set(self.closed)
        v = {"battery1": 21.6, "battery2": 24.4, "supercap": 0.0, "fuel_cell": 0.0}
        i = dict.fromkeys(SOURCES, 0.0)
        live = [s for s in ("battery2", "battery1") if s in closed]  # the higher pack carries (diodes)
        bus_v = 0.0
        if live:
            i[live[0]] = self.load_a
            bus_v = v[live[0]] - 0.02 * self.load_a
        if live:
            self.powered = True
        if self.powered:  # from the first relay closing on, the bus must never go dark
            self.min_bus_v = min(self.min_bus_v, bus_v)
        return m.PowerSample(stamp=time.time_ns(), seq=0, bus_v=bus_v, load_a=self.load_a if live else 0.0,
                             **{s: m.SourceReading(voltage=v[s], current=i[s]) for s in SOURCES})

    def _run(self) -> None:
        k = 0
        while not self._stop.is_set():
            self.power_pub.put(self.sample())
            if k % 10 == 0:
                self.publish_relays()
            k += 1
            time.sleep(0.01)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)

    def event_kinds(self) -> list[str]:
        return [e.kind for e in list(self.events)]


def service(rendezvous: str, state_dir, *settings: str):
    sets = []
    for s in settings:
        sets += ["--set", f"power_manager.{s}"]
    return spawn(["-m", "common.cli", "run", "power_manager", "--rendezvous", rendezvous, "--robot", ROBOT,
                  "--state-dir", str(state_dir), *sets])


def up(session, proc) -> None:
    assert bus.wait_for_liveliness(session, keys.health_token(ROBOT, "power_manager"), 15), "service never came up"


def test_kill9_restart_keeps_soc(session, rendezvous, tmp_path):
    # 0.1 Ah pack so that 3 A moves the SOC by 0.83 %/s (250 × a 6.6 Ah pack's rate): a restart that
    # lost more than a second of counting, or went back to 100 %, fails the 1 % continuity bound.
    settings = ("capacity_ah=0.1", "initial_soc=1.0")
    b = bus.Bus(session, ROBOT)
    hw = Hardware(b, load_a=3.0)
    hw.start()
    proc = service(rendezvous, tmp_path, *settings)
    proc2 = None
    try:
        up(session, proc)
        assert wait_until(lambda: hw.states and hw.states[-1].battery1.soc is not None
                          and hw.states[-1].battery1.soc < 0.97, 15), hw.states[-1:]
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        last = hw.states[-1].battery1.soc
        hw.close()  # no more discharge while the service is down
        n_before = len(hw.states)
        proc2 = service(rendezvous, tmp_path, *settings)
        up(session, proc2)
        assert wait_until(lambda: len(hw.states) > n_before, 10)
        restored = hw.states[n_before].battery1.soc
        assert restored < 0.98, "restarted from a full pack"
        assert abs(restored - last) <= 0.01, (last, restored)
        assert "state_restored" in hw.event_kinds() or wait_until(lambda: "state_restored" in hw.event_kinds(), 2)
        print(f"SOC before kill -9 {last:.4f}, after restart {restored:.4f}")
    finally:
        hw.close()
        for p in (proc, proc2):
            if p is not None and p.poll() is None:
                stop(p)
        b.close()


def test_switchover_rollback_corrupt_state_and_cli(session, rendezvous, tmp_path):
    (tmp_path / "power_manager.json").write_text('{"version": 1, "packs": {"battery1": {"soc": ')  # torn file
    b = bus.Bus(session, ROBOT)
    hw = Hardware(b, load_a=3.0)
    hw.stuck = {"battery2"}  # first attempt: S2 does not close
    proc = service(rendezvous, tmp_path, "debounce_count=1", "min_dwell_s=0.0", "retry_holdoff_s=1.0")
    try:
        hw.start()
        up(session, proc)
        # corrupt file: set aside, reported, and the SOC is NOT 100 % (estimated from 21.6 V instead)
        asides = [p for p in tmp_path.iterdir() if p.name.startswith("power_manager.json.corrupt-")]
        assert len(asides) == 1
        assert wait_until(lambda: any(d.state == "degraded" for d in hw.diags), 5)
        assert wait_until(lambda: hw.states and hw.states[-1].battery1.soc is not None, 5)
        assert hw.states[-1].battery1.soc < 0.3 and hw.states[-1].battery1.health == "degraded"
        assert wait_until(lambda: hw.closed == {"battery1"}, 5)

        hw.alarm_pub["battery1"].put(m.CollapseAlarm(
            stamp=time.time_ns(), seq=0, pack="battery1", window=3, feature=2.0, output1=0.8, output2=0.2,
            gamma=0.3, alarm=True, vt_alarm=True, ct_alarm=False, soc_cc=0.08, voltage=21.6))
        assert wait_until(lambda: "switch_failed" in hw.event_kinds(), 5), hw.event_kinds()
        kinds = hw.event_kinds()
        assert kinds.index("relay_timeout") < kinds.index("rollback") < kinds.index("switch_failed")
        hw.stuck = set()  # relay freed: the retry after 1 s succeeds
        assert wait_until(lambda: "switched" in hw.event_kinds(), 8), hw.event_kinds()
        assert wait_until(lambda: hw.states and hw.states[-1].active_pack == "battery2", 3)
        pats = []
        for c in hw.cmds:
            p = frozenset(s for s in SOURCES if getattr(c, s))
            if c.reason != "periodic re-send" and (not pats or pats[-1] != p):
                pats.append(p)
        assert pats == [{"battery1"}, {"battery1", "battery2"}, {"battery1"}, {"battery1", "battery2"},
                        {"battery2"}], pats
        assert all(c.reason for c in hw.cmds)
        assert hw.states[-1].battery1.health == "collapse"
        assert hw.min_bus_v >= 21.0  # the bus never went dark

        env = {"HPR_RENDEZVOUS": rendezvous}
        cli = spawn(["-m", "common.cli", "power", "status", "--json", "--robot", ROBOT, "--rendezvous", rendezvous],
                    env=env)
        out, _ = cli.communicate(timeout=20)
        assert cli.returncode == 0, out
        reply = json.loads(out[out.index("{"):])
        assert reply["ok"] and reply["status"]["active_pack"] == "battery2"
        assert reply["state"]["battery1"]["health"] == "collapse"
        cli = spawn(["-m", "common.cli", "power", "set-sources", "battery+sc", "--robot", ROBOT,
                     "--rendezvous", rendezvous], env=env)
        out, _ = cli.communicate(timeout=20)
        assert cli.returncode == 0, out
        assert wait_until(lambda: hw.closed == {"battery2", "supercap"}, 5), hw.closed
        cli = spawn(["-m", "common.cli", "power", "reset-soc", "battery1", "--soc", "1.0", "--robot", ROBOT,
                     "--rendezvous", rendezvous], env=env)
        out, _ = cli.communicate(timeout=20)
        assert cli.returncode == 0 and "battery1: SOC set to 1.0000" in out, out
        cli = spawn(["-m", "common.cli", "power", "set-sources", "nonsense", "--robot", ROBOT,
                     "--rendezvous", rendezvous], env=env)
        out, _ = cli.communicate(timeout=20)
        assert cli.returncode == 1 and "unknown source configuration" in out, out
        assert wait_until(lambda: hw.states[-1].battery1.soc == 1.0 and hw.states[-1].battery1.health == "ok", 3)
        assert proc.poll() is None
    finally:
        hw.close()
        stop(proc)
        b.close()
    log = proc.stdout.read()
    reports = [ln for ln in log.splitlines() if "state_corrupt" in ln]
    assert len(reports) == 1 and "is corrupt" in reports[0] and "moved aside to" in reports[0], log
    saved = json.loads((tmp_path / "power_manager.json").read_text())
    assert saved["active_pack"] == "battery2" and saved["configuration"] == "battery+sc"
    assert saved["packs"]["battery1"]["soc"] == 1.0


def test_unwritable_state_dir_is_a_one_line_error(tmp_path, rendezvous):
    blocker = tmp_path / "f"
    blocker.write_text("x")
    proc = service(rendezvous, blocker / "sub")
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 2
    line = [ln for ln in out.splitlines() if "error" in ln]
    assert line and "state directory" in line[-1] and str(blocker / "sub") in line[-1], out
    assert os.path.isfile(blocker)


def test_timeouts_and_state_follow_the_simulator_clock(session, rendezvous, tmp_path):
    """With [bus] clock = "sim": a frozen sim/clock freezes the 200 ms relay timeout; stepping it fires it."""
    b = bus.Bus(session, ROBOT)
    clock_pub = b.publisher(keys.SIM_CLOCK)
    relay_pub = b.publisher(keys.RELAYS)
    power_pub = b.publisher(keys.POWER)
    alarm_pub = b.publisher(keys.COLLAPSE, pack="battery1")
    events: list[m.Event] = []
    states: list[m.PowerState] = []
    cmds: list[m.RelayCommand] = []
    b.subscribe(keys.POWER_EVENTS, lambda msg, _k: events.append(msg))
    b.subscribe(keys.POWER_STATE, lambda msg, _k: states.append(msg))
    b.subscribe(keys.RELAY_CMD, lambda msg, _k: cmds.append(msg))
    proc = spawn(["-m", "common.cli", "run", "power_manager", "--rendezvous", rendezvous, "--robot", ROBOT,
                  "--clock", "sim", "--state-dir", str(tmp_path), "--set", "power_manager.debounce_count=1",
                  "--set", "power_manager.initial_soc=0.5"])
    ms = 1_000_000
    step = [0]

    def advance(n: int) -> None:
        """n lockstep steps of 10 ms: clock, power, relays (S1 only: S2 is stuck open)."""
        for _ in range(n):
            step[0] += 1
            t = step[0] * 10 * ms
            clock_pub.put(m.Clock(stamp=t, seq=0, step=step[0], dt_s=0.01, lockstep=True))
            r = {s: m.SourceReading(voltage=24.0 if s != "battery1" else 22.0, current=0.0) for s in SOURCES}
            r["battery1"] = m.SourceReading(voltage=22.0, current=2.0)
            power_pub.put(m.PowerSample(stamp=t, seq=0, bus_v=21.9, load_a=2.0, **r))
            relay_pub.put(m.RelayState(stamp=t, seq=0, battery1=True, battery2=False, supercap=False,
                                       fuel_cell=False))
            time.sleep(0.002)

    try:
        up(session, proc)
        pubs = (clock_pub, power_pub, relay_pub, alarm_pub)
        assert wait_linked(session, ROBOT, "power_manager", [p.key for p in pubs])
        advance(250)  # 2.5 s of sim time (past the 2 s minimum dwell after the startup transition)
        assert wait_until(lambda: len(states) >= 5, 5), len(states)
        stamps = [s.stamp for s in states]
        assert all(0 < st <= step[0] * 10 * ms for st in stamps), stamps  # stamped with sim time, not wall
        gaps = [b_ - a_ for a_, b_ in zip(stamps, stamps[1:], strict=False)]
        # 10 Hz on the sim clock, phase-locked (the runner's timers): a tick that a loaded loop ran late is
        # followed by one on time, so two states are never closer than one period to the state before them
        assert all(c - a >= 100 * ms for a, c in zip(stamps, stamps[2:], strict=False)), gaps
        assert min(gaps) > 0 and sorted(gaps)[len(gaps) // 2] == 100 * ms, gaps
        alarm_pub.put(m.CollapseAlarm(stamp=step[0] * 10 * ms, seq=0, pack="battery1", window=1, feature=2.0,
                                      output1=0.9, output2=0.1, gamma=0.3, alarm=True, vt_alarm=False,
                                      ct_alarm=False, soc_cc=0.08, voltage=22.0))
        assert wait_until(lambda: any(c.battery2 for c in cmds), 5)  # make: S2 commanded closed
        time.sleep(1.0)  # one wall second with the sim clock frozen: no timeout
        assert not any(e.kind == "relay_timeout" for e in events), [e.kind for e in events]
        advance(25)  # 250 ms of sim time
        assert wait_until(lambda: any(e.kind == "relay_timeout" for e in events), 5), [e.kind for e in events]
        assert wait_until(lambda: cmds and not cmds[-1].battery2 and cmds[-1].battery1, 3)  # rolled back
    finally:
        stop(proc)
        b.close()
