"""collapse_detector service over a real loopback Zenoh network: windows, latching, reset, bad input."""

from __future__ import annotations

import json
import threading
import time

import pytest

from common import bus, keys
from common import messages as m
from tests.conftest import plain_client, spawn, stop, wait_matched, wait_until

pytestmark = pytest.mark.slow  # long integration test (deselect with -m "not slow")

ROBOT = "t1"


def _sample(k: int, v1: float, i1: float) -> m.PowerSample:
    z = m.SourceReading(voltage=0.0, current=0.0)
    return m.PowerSample(stamp=(k + 1) * 10_000_000, seq=0, bus_v=v1, load_a=i1,
                         battery1=m.SourceReading(voltage=v1, current=i1),
                         battery2=m.SourceReading(voltage=24.5, current=0.0), supercap=z, fuel_cell=z)


def test_service_windows_latch_and_reset(session, rendezvous):
    svc = spawn(["-m", "common.cli", "run", "collapse_detector", "--rendezvous", rendezvous, "--robot", ROBOT])
    try:
        assert bus.wait_for_liveliness(session, keys.health_token(ROBOT, "collapse_detector"), 30), svc
        b = bus.Bus(session, ROBOT)
        got: dict[str, list[m.CollapseAlarm]] = {"battery1": [], "battery2": []}
        diags: list[m.Diagnostics] = []
        lock = threading.Lock()

        def on_alarm(msg, _key):
            with lock:
                got[msg.pack].append(msg)

        b.subscribe(keys.COLLAPSE, on_alarm)
        b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="collapse_detector")
        pub = b.publisher(keys.POWER)
        assert wait_matched(session, keys.POWER.key(ROBOT)), "the detector's subscription never reached us"
        # 399 samples: 21.5 V under 1 A (below VT for the first ~100 samples only) → windows 0 and 1
        for k in range(399):
            pub.put(_sample(k, 21.5 if k < 100 else 23.5, 1.0))
            time.sleep(0.001)  # 1 kHz: ten times the real rate, no congestion drops
        assert wait_until(lambda: len(got["battery1"]) == 2 and len(got["battery2"]) == 2, 10), {
            p: [(x.window, x.stamp) for x in v] for p, v in got.items()}
        w0, w1 = got["battery1"]
        assert (w0.window, w1.window) == (0, 1)
        assert w0.vt_alarm and w1.vt_alarm  # latched although window 1 never goes below 22 V
        assert not got["battery2"][0].vt_alarm
        assert 0.0 <= w1.output1 <= 1.0 and w1.gamma == 0.2 and w0.feature > 0
        # Coulomb counting over 399 samples of 10 ms at 1 A (first sample counts one nominal step)
        assert abs((1.0 - w1.soc_cc) - 399 * 0.01 / (3600 * 6.6)) < 1e-9
        assert w1.stamp == 399 * 10_000_000  # stamped with the sample that completed the window

        # a malformed payload is rejected and counted, the service keeps running
        client = plain_client(rendezvous)
        try:
            client.put(keys.POWER.key(ROBOT), b'{"stamp": 1, "seq": 0, "bus_v": "x"}')
            replies = list(client.get(keys.query_key(ROBOT, "collapse_detector", "reset"), payload="battery1"))
            assert replies and json.loads(replies[0].ok.payload.to_bytes()) == {"reset": ["battery1"]}
            bad = list(client.get(keys.query_key(ROBOT, "collapse_detector", "reset"), payload="battery9"))
            assert bad and bad[0].err is not None
        finally:
            client.close()
        # the reply follows the reset being queued on the service loop: samples from now on come after it
        for k in range(399, 599):
            pub.put(_sample(k, 23.5, 1.0))
            time.sleep(0.001)
        assert wait_until(lambda: len(got["battery1"]) == 3, 10), got["battery1"]
        after = got["battery1"][2]
        assert after.window == 0 and not after.vt_alarm and after.soc_cc > w1.soc_cc
        assert got["battery2"][-1].window == 2  # battery2 was not reset
        assert wait_until(lambda: diags and diags[-1].counters.get("rejected", 0) >= 1, 5), diags[-1:]
        assert svc.poll() is None
        b.close()
    finally:
        stop(svc)


def test_service_pack_baselines_follow_the_power_manager(session, rendezvous):
    """Each pack's CT/KF baseline starts from the SOC power/state holds for it (primary 14 %, backup 88 %),
    not from the one configured initial SOC: the whole-stack false CT alarm on the backup pack."""
    robot = "t2"
    svc = spawn(["-m", "common.cli", "run", "collapse_detector", "--rendezvous", rendezvous, "--robot", robot,
                 "--set", "collapse_detector.initial_soc=0.14"])
    try:
        assert bus.wait_for_liveliness(session, keys.health_token(robot, "collapse_detector"), 30), svc
        b = bus.Bus(session, robot)
        got: list[m.CollapseAlarm] = []
        diags: list[m.Diagnostics] = []
        b.subscribe(keys.COLLAPSE, lambda msg, _k: got.append(msg))
        b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="collapse_detector")
        state_pub = b.publisher(keys.POWER_STATE)
        pub = b.publisher(keys.POWER)

        def src(soc):
            return m.SourceState(present=True, connected=True, voltage=23.0, current=0.0, soc=soc)

        off = m.SourceState(present=False, connected=False, voltage=0.0, current=0.0)
        state = m.PowerState(stamp=1, seq=0, configuration="battery", active_pack="battery2", battery1=src(0.14),
                             battery2=src(0.88), supercap=off, fuel_cell=off, bus_v=23.0)

        def adopted() -> bool:
            state_pub.put(state)
            return bool(diags) and diags[-1].counters.get("resets", 0) >= 2

        assert wait_until(adopted, 20, period=0.2), diags[-1:]
        z = m.SourceReading(voltage=0.0, current=0.0)
        for k in range(399):
            pub.put(m.PowerSample(stamp=(k + 1) * 10_000_000, seq=0, bus_v=24.0, load_a=2.2,
                                  battery1=m.SourceReading(voltage=22.0, current=0.0),
                                  battery2=m.SourceReading(voltage=24.0, current=2.2), supercap=z, fuel_cell=z))
            time.sleep(0.001)
        assert wait_until(lambda: len([a for a in got if a.pack == "battery2"]) == 2, 10), got
        last = {a.pack: a for a in got}
        assert last["battery2"].soc_cc == pytest.approx(0.88 - 2.2 * 3.99 / (3600 * 6.6), abs=1e-6)
        assert last["battery1"].soc_cc == pytest.approx(0.14)
        assert not last["battery2"].ct_alarm and last["battery2"].soc_est is not None
        b.close()
    finally:
        stop(svc)
