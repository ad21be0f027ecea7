"""A second process for the bus tests: re-publishes every typed message it receives for robot
``t1`` under robot ``t2`` (decoded and validated on the way).

Run: python -m tests.bus_peer RENDEZVOUS
"""

from __future__ import annotations

import signal
import sys
import threading

from common import bus, keys


def main(rendezvous: str) -> int:
    session = bus.open_session(None, rendezvous)
    b_in = bus.Bus(session, "t1")
    b_out = bus.Bus(session, "t2")
    pubs = {}
    for topic in keys.ALL_TOPICS:
        def forward(msg, key, topic=topic):
            out_key = key.replace("hpr/t1/", "hpr/t2/", 1)
            pub = pubs.get(out_key)
            if pub is None:
                pub = pubs[out_key] = bus.Publisher(session, out_key, topic.model, b_out.clock_ns)
            pub.put(msg)
        b_in.subscribe(topic, forward)
    session.liveliness().declare_token(keys.health_token("t1", "bus_peer"))
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    print("ready", flush=True)
    done.wait()
    b_in.close()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
