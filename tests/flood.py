"""A foreign publisher for the flood test: garbage and valid-but-stale messages on the keys motion and
power_manager read, at a target rate, until killed.

Run: python -m tests.flood RENDEZVOUS ROBOT RATE [ZENOH_CONFIG] [--hold]

With a ZENOH_CONFIG (an `hpr up --sim` run folder's zenoh.json5) it floods as the operator: an
authorised identity, so the flood passes access control and reaches the services' decoders.
It prints ``ready`` once its session is open and its publishers are declared; with ``--hold`` it then
waits for a line on stdin before flooding (so a test can pay the start-up in advance and release the
flood at a moment of its choosing), else it floods from motion's first "driving" state.
"""

from __future__ import annotations

import itertools
import sys
import threading
import time

import zenoh

from common import bus, keys, security
from common import messages as m
from tests.examples import examples


def payloads(robot: str) -> list[tuple[str, bytes, str | None]]:
    ex = {type(x): x for x in examples()}
    stale = [  # valid, but stamped at t = 1 ns: older than anything the stack has seen
        (keys.WHEELS.key(robot), ex[m.WheelSpeeds].model_copy(update={"stamp": 1, "seq": 1, "step": 1})),
        (keys.POWER.key(robot), ex[m.PowerSample].model_copy(update={"stamp": 1, "seq": 1})),
        (keys.GPS_ENU.key(robot), ex[m.EnuPosition].model_copy(update={"stamp": 1, "seq": 1, "e_m": 500.0})),
    ]
    out: list[tuple[str, bytes, str | None]] = []
    for key, msg in stale:
        out.append((key, msg.model_dump_json().encode(), f"application/json;{type(msg).__name__}"))
    targets = [keys.WHEELS.key(robot), keys.POWER.key(robot), keys.GPS_ENU.key(robot), keys.POWER_STATE.key(robot),
               keys.COLLAPSE.key(robot, pack="battery1"), keys.RELAYS.key(robot)]
    for key in targets:
        out.append((key, b"\x00\xffgarbage{", None))
        out.append((key, b'{"stamp": 5, "seq": 1, "nonsense": true}', "application/json"))
    return out


def main(rendezvous: str, robot: str, rate: float, zenoh_config: str | None = None, hold: bool = False) -> None:
    if zenoh_config:
        s = bus.open_session(zenoh_config, identity=security.OPERATOR)
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{rendezvous}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        s = zenoh.open(conf)
    pubs = {}
    items = []
    for key, data, enc in payloads(robot):
        pub = pubs.get((key, enc)) or s.declare_publisher(key, encoding=zenoh.Encoding(enc) if enc else None)
        pubs[(key, enc)] = pub
        items.append((pub, data))
    print("ready", flush=True)
    if hold:
        sys.stdin.readline()
    else:
        # what is put before the links are up is lost; and stale samples are stale only once real ones
        # came first: flood from the first motion/state that says "driving"
        driving = threading.Event()
        watch = bus.Bus(s, robot)
        watch.subscribe(keys.MOTION_STATE, lambda st, _k: driving.set() if st.mode == "driving" else None)
        driving.wait(60)
        watch.close()
    period = 1.0 / rate
    t_next = time.perf_counter()
    sent = 0
    try:
        for pub, data in itertools.cycle(items):
            pub.put(data)
            sent += 1
            t_next += period
            delay = t_next - time.perf_counter()
            if delay > 0.002:
                time.sleep(delay)
            if sent % 10000 == 0:
                print(sent, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        s.close()


if __name__ == "__main__":
    rest = sys.argv[4:]
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]), next((a for a in rest if a != "--hold"), None),
         hold="--hold" in rest)
