"""Under load: the viewer's ring (real Zenoh) drops its oldest samples and counts them; a stalled Foxglove client
(a real one, stopped with SIGSTOP) never blocks the forwarder, loses its oldest messages in its bounded backlog,
and the loss is counted; what reaches the server is checked through a real MCAP sink of the same context."""

from __future__ import annotations

import json
import os
import signal

import foxglove
import zenoh
from mcap.reader import make_reader

from services.viewer.bridge import Bridge
from services.viewer.config import ViewerConfig
from services.viewer.server import start
from tests.conftest import wait_until
from tests.foxglove_ws import FoxgloveWsClient, ensure_client


def power(i: int, pad: int = 0) -> bytes:
    return json.dumps({"stamp": 1_000_000 * (i + 1), "seq": i, "service": "x", "state": "ok", "uptime_s": 1.0,
                       "message": "p" * pad}, separators=(",", ":")).encode()


def test_full_ring_drops_the_oldest_and_counts(tmp_path, session):
    ctx = foxglove.Context()
    sink = foxglove.open_mcap(tmp_path / "seen.mcap", context=ctx)
    bridge = Bridge(queue=100, flush_period_s=0.01, context=ctx)
    bridge.subscribe(session, "hpr/r1/**")
    key = "hpr/r1/sim/diagnostics"
    pub = session.declare_publisher(key, encoding=zenoh.Encoding("application/json;Diagnostics"))
    pub.put(power(0))
    assert wait_until(lambda: bridge.drain() == 1, 10)  # the subscription is live; nobody drains from here
    for i in range(1, 250):
        pub.put(power(i))
    assert bridge.drain() == 100 and bridge.counters["forwarded"] == 101  # the ring kept the newest 100
    assert bridge.counters["dropped"] == 149  # seq 1..149 never reached the view: counted from the gap
    bridge.stop()
    sink.close()
    with open(tmp_path / "seen.mcap", "rb") as f:
        got = [(c.topic, json.loads(msg.data)["seq"], msg.log_time) for _s, c, msg in make_reader(f).iter_messages()]
    assert [s for _t, s, _l in got] == [0, *range(150, 250)]  # the oldest went, the newest are all there
    assert all(t == "hpr/r1/sim/diagnostics" and lt == 1_000_000 * (s + 1) for t, s, lt in got)  # log time = stamp


def test_a_stalled_client_never_blocks_the_forwarder_and_its_losses_are_counted():
    ensure_client()
    bridge = Bridge(queue=100_000, flush_period_s=0.01, context=foxglove.Context())
    counters: dict = __import__("collections").Counter()
    server, _l = start(ViewerConfig(port=0, backlog=16), bridge, counters, live=False)
    client = FoxgloveWsClient(f"ws://127.0.0.1:{server.port}")
    key = "hpr/r1/vendor/bulk"  # schemaless JSON: 20 kB payloads no bus model allows
    try:
        bridge.advertise(key, "application/json")
        client.wait_for(lambda _e: key in client.channels(), 15, "the channel")
        client.send(op="subscribe", topics=[key])

        def first() -> bool:  # the subscription takes effect a moment later
            bridge.forward(key, power(0), "application/json")
            return bool(client.messages(key))
        assert wait_until(first, 15, 0.1), "the first message never came"
        os.kill(client.proc.pid, signal.SIGSTOP)  # a browser that stops reading
        n = 3000  # 3000 × 20 kB = 60 MB: far past the socket buffers and the 16-message backlog
        before = bridge.counters["forwarded"]
        for i in range(1, n + 1):
            bridge.forward(key, power(i, pad=20_000), "application/json")
        assert bridge.counters["forwarded"] == before + n  # every one handed over: the forwarder never waited
        assert wait_until(lambda: counters["client_backlog_full"] >= 1, 10), counters
        os.kill(client.proc.pid, signal.SIGCONT)
        client.wait_for(lambda _e: any(e["data"]["seq"] == n for e in client.messages(key)), 30, "the newest")
        seqs = [e["data"]["seq"] for e in client.messages(key)]
        assert seqs == sorted(seqs) and len(seqs) < n / 2  # in order, the oldest dropped
    finally:
        os.kill(client.proc.pid, signal.SIGCONT)
        client.close()
        server.stop()
