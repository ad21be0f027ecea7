"""Services together in one process: `hpr run A ARGS --and B ARGS` and `hpr up --sim --together`.

What is checked here without a bus: the command line splits into each member's own arguments, the
group's identity and access rules (a group's certificate may act as its members, and only as them),
and the child `hpr up` starts. The bus side is tests/test_runner.py (``run_together``),
tests/test_stack_repeat.py (the same bytes as separate processes) and tests/test_stack_up.py (kill -9).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from common import security
from common.cli import split_members
from common.runner import ServiceError
from services.stack.up import TOGETHER_GROUP, UpOptions, child_specs, hpr_argv
from tests.conftest import ROOT


def test_split_members_gives_each_service_its_own_arguments():
    assert split_members("motion", ["--robot", "r1", "--and", "sim", "--speed", "max", "--robot", "r1"]) == [
        ("motion", ["--robot", "r1"]), ("sim", ["--speed", "max", "--robot", "r1"])]
    assert split_members("gps", []) == [("gps", [])]
    with pytest.raises(ServiceError, match="--and must be followed by a service name"):
        split_members("motion", ["--and"])
    with pytest.raises(ServiceError, match="motion \\+ motion: a service appears twice"):
        split_members("motion", ["--and", "motion"])


def test_group_identity_is_the_smallest_group_holding_every_member():
    assert security.group_identity(["gps"]) == "gps"
    assert security.group_identity(["motion", "sim"]) == TOGETHER_GROUP
    assert security.group_identity(list(security.GROUPS[TOGETHER_GROUP])) == TOGETHER_GROUP
    with pytest.raises(ValueError, match="motion \\+ gps: no group may run these together \\(groups: lockstep = "):
        security.group_identity(["motion", "gps"])


def test_a_group_certificate_acts_as_its_members_only_and_only_in_the_simulator_configs():
    def subjects(acl: dict) -> dict[str, list[str]]:
        return {s["id"]: s.get("cert_common_names", []) for s in acl["subjects"]}

    sim = subjects(security.access_control(security.GROUPS))
    members = security.GROUPS[TOGETHER_GROUP]
    for svc in security.SERVICES:
        assert (TOGETHER_GROUP in sim[svc]) == (svc in members), svc
        assert svc in sim[svc]
    assert TOGETHER_GROUP not in sim[security.OPERATOR]
    robot = subjects(security.access_control())  # what `hpr security provision` writes for the robot
    assert all(names == [svc] for svc, names in robot.items() if svc != "anyone"), robot


def test_up_together_starts_the_group_as_one_child_with_the_simulator_last(tmp_path):
    o = UpOptions(sim=True, together=True, record=str(tmp_path / "r.mcap"), robot="t1",
                  rendezvous="tcp/127.0.0.1:7447", speed="max")
    specs = child_specs(o, tmp_path, tmp_path / "zenoh.json5")
    separate = child_specs(UpOptions(sim=True, record=str(tmp_path / "r.mcap"), robot="t1",
                                     rendezvous="tcp/127.0.0.1:7447", speed="max"), tmp_path, tmp_path / "zenoh.json5")
    assert [s.name for s in specs] == ["recorder", TOGETHER_GROUP]
    group = specs[1]
    assert group.services == ("power_manager", "collapse_detector", "motion", "sim")
    first = group.services[0]
    assert group.argv[:len(hpr_argv(first))] == hpr_argv(first)
    members = split_members(first, group.argv[len(hpr_argv(first)):])
    # each member gets exactly the arguments it gets as its own process
    assert members == [(s.name, s.argv[len(hpr_argv(s.name)):]) for s in separate if s.name != "recorder"]
    robot = child_specs(UpOptions(sim=False, together=True, robot="t1"), tmp_path)
    assert all(not s.together for s in robot), "the robot's services are never grouped"


def test_hpr_run_refuses_services_no_group_holds(tmp_path: Path):
    proc = subprocess.run([sys.executable, "-m", "common.cli", "run", "motion", "--and", "gps"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hpr run motion + gps: error: motion + gps: no group"), lines


def test_sigusr1_writes_every_thread_of_a_running_service_to_its_log(rendezvous, tmp_path):
    """`kill -USR1 <pid>` (common.process.dump_threads): where a service that looks stuck is, without
    stopping it — the stall diagnosis of the kill -9 tests uses it."""
    import os
    import signal

    from common import bus, keys
    from tests.conftest import wait_until

    log = tmp_path / "recorder.log"
    with log.open("wb") as err:
        proc = subprocess.Popen([sys.executable, "-m", "common.cli", "run", "recorder", "--robot", "us1",
                                 "--rendezvous", rendezvous, "--out", str(tmp_path / "r.mcap")], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=err)
    s = bus.open_session(None, rendezvous)
    try:
        assert bus.wait_for_liveliness(s, keys.health_token("us1", "recorder"), 60), "recorder never came up"
        os.kill(proc.pid, signal.SIGUSR1)
        assert wait_until(lambda: "--- end of stacks" in log.read_text(errors="replace"), 10), \
            log.read_text(errors="replace")[-2000:]
        text = log.read_text(errors="replace")
        dump = text[text.index("--- SIGUSR1"):text.index("--- end of stacks")]
        main = next((t for t in dump.split("Thread 0x") if "(MainThread)" in t), "")
        assert "common/runner.py" in main, dump[-3000:]  # the service loop, or a handler it runs
        assert bus.wait_for_liveliness(s, keys.health_token("us1", "recorder"), 1) and proc.poll() is None, \
            "SIGUSR1 stopped the service"
    finally:
        proc.terminate()
        proc.wait(30)
        s.close()


SENDERS_SCRIPT = r"""
import json, os, sys, threading
from common import bus, process
a, b = bus.open_session(None, sys.argv[1]), bus.open_session(None, sys.argv[1])
got = threading.Event()
sub = b.declare_subscriber("t/senders", lambda _s: got.set())
pub = a.declare_publisher("t/senders")
for _ in range(200):  # until the link is up and a sample went through it: the sender thread exists
    pub.put(b"x")
    if got.wait(0.05):
        break
done = set()
changed = process.batch_zenoh_senders(done)
again = process.batch_zenoh_senders(done)
policy = {}
for t in os.listdir("/proc/self/task"):
    policy.setdefault(open(f"/proc/self/task/{t}/comm").read().strip(), []).append(os.sched_getscheduler(int(t)))
print(json.dumps({"received": got.is_set(), "changed": changed, "again": again, "policy": policy}))
sub.undeclare(); pub.undeclare(); a.close(); b.close()
"""


def test_a_groups_zenoh_senders_run_as_batch_threads_and_nothing_else_does(rendezvous):
    """common.process.batch_zenoh_senders: Zenoh's sender threads (tx-*) become SCHED_BATCH, so that a put
    no longer preempts the publishing thread (one sender wake-up per step instead of one per sample,
    docs/performance.md); the receive threads and Python's own keep their policy, and a second call
    changes nothing."""
    import json
    import os

    out = subprocess.run([sys.executable, "-c", SENDERS_SCRIPT, rendezvous], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["received"], r
    senders = {name: p for name, p in r["policy"].items() if name.startswith("tx-")}
    assert senders and r["changed"] == sum(len(p) for p in senders.values()) and r["again"] == 0, r
    assert all(p == os.SCHED_BATCH for ps in senders.values() for p in ps), r
    others = [p for name, ps in r["policy"].items() if not name.startswith("tx-") for p in ps]
    assert others and all(p == os.SCHED_OTHER for p in others), r


def test_batch_senders_is_for_a_group_only(monkeypatch):
    """ServiceContext.batch_senders changes nothing outside a group: a service on its own process keeps
    Zenoh's sender preempting it, since its samples may go round a control loop (the sim's io/wheels to
    motion); in a group it looks for the sender threads every second until found."""
    import logging

    from common import bus as busmod
    from common import config as cfgmod
    from common.clock import WallClock
    from common.runner import ServiceContext

    def context(local):
        return ServiceContext(name="sim", robot_config=cfgmod.load(None, []), config=None,
                              bus=busmod.Bus(None, "t1", local=local), clock=WallClock(), log=logging.getLogger("t"))

    calls: list[set] = []  # not this test process's own threads
    monkeypatch.setattr("common.runner.batch_zenoh_senders", lambda done: calls.append(done) or 0)
    alone = context(None)
    alone.batch_senders()
    assert alone._timers == [] and calls == []
    grouped = context(busmod.LocalRoute())
    grouped.batch_senders()
    assert len(calls) == 1 and len(grouped._timers) == 1 and not grouped._timers[0].sim_time
    grouped._timers[0].fn()  # nothing found yet: looked for again
    assert len(calls) == 2
