"""Offline decoding of a raw MIDG II capture (``hpr gps decode``) and its MCAP export.

stdout: one JSON line per decoded position message (with ``--json``)::

    {"msg": "GPS_PV"|"NAV_PV", "t_ms": int, "lat", "lon", "alt", "e", "n", "u", "valid", "fix"}

(e, n, u are null until the ENU origin is known). stderr: a one-line summary (frames, rejected,
bytes skipped). ``--out`` writes the messages the gps service would have published, in the
recorder's MCAP layout: channel topic = Zenoh key, message encoding "json", schema = the model's
JSON Schema (encoding "jsonschema"); log and publish time = the MIDG timestamp (ms → ns).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from common import keys
from common.bus import ENCODING_PREFIX
from common.config import ConfigError
from common.messages import Message, json_schema
from services.gps import midg
from services.gps.config import GpsConfig
from services.gps.solution import GpsSolver

CHUNK = 65536


class McapOut:
    def __init__(self, path: Path, robot: str) -> None:
        from mcap.writer import Writer

        self._f = path.open("wb")
        self._w = Writer(self._f)
        self._w.start(profile="", library="hpr gps decode")
        self._robot = robot
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.written = 0

    def write(self, topic: keys.Topic, msg: Message, t_ns: int) -> None:
        key = topic.key(self._robot)
        cid = self._channels.get(key)
        if cid is None:
            model = topic.model
            sid = self._w.register_schema(name=model.__name__, encoding="jsonschema",
                                          data=json.dumps(json_schema(model), separators=(",", ":")).encode())
            cid = self._w.register_channel(topic=key, message_encoding="json", schema_id=sid,
                                           metadata={"zenoh_encoding": ENCODING_PREFIX + model.__name__})
            self._channels[key] = cid
        seq = self._seq.get(key, 0)
        self._seq[key] = seq + 1
        msg.seq = seq
        msg.stamp = t_ns
        self._w.add_message(channel_id=cid, log_time=t_ns, data=msg.model_dump_json().encode(), publish_time=t_ns,
                            sequence=seq)
        self.written += 1

    def close(self) -> None:
        self._w.finish()
        self._f.close()


def _triple(text: str | None, what: str) -> tuple[float, float, float] | None:
    if not text:
        return None
    from services.gps.service import parse_origin

    try:
        return parse_origin(text)
    except ValueError as exc:
        raise ConfigError(str(exc).replace("--origin", what)) from None


def decode_file(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    cfg = GpsConfig(origin=_triple(args.origin, "--origin"),
                    device_enu_origin=_triple(getattr(args, "device_enu_origin", None), "--device-enu-origin"),
                    position_source="both")
    solver = GpsSolver(cfg)
    reader = midg.MidgReader()
    out = McapOut(Path(args.out), args.robot) if args.out else None
    printed = bad_payload = 0
    # Time base for records: the MIDG timestamp, unwrapped across GPS week rollovers.
    last_t = -1
    offset = 0
    try:
        with path.open("rb") as f:
            while chunk := f.read(CHUNK):
                for frame in reader.feed(chunk):
                    try:
                        msg = midg.decode(frame)
                    except midg.PayloadError:
                        bad_payload += 1
                        continue
                    if msg is None:
                        continue
                    if msg.t_ms + offset < last_t - 302_400_000:   # time of week wrapped (604 800 000 ms)
                        offset += 604_800_000
                    last_t = msg.t_ms + offset
                    res = solver.handle(msg, last_t / 1000.0)
                    t_ns = last_t * 1_000_000
                    if res.fix is not None and args.json:
                        enu = res.enu
                        line = {"msg": res.fix.source, "t_ms": msg.t_ms, "lat": res.fix.lat_deg,
                                "lon": res.fix.lon_deg, "alt": res.fix.alt_m,
                                "e": enu.e_m if enu else None, "n": enu.n_m if enu else None,
                                "u": enu.u_m if enu else None, "valid": res.fix.valid, "fix": res.fix.fix_type}
                        sys.stdout.write(json.dumps(line) + "\n")
                        printed += 1
                    if out is not None:
                        if res.fix is not None:
                            out.write(keys.GPS_FIX, res.fix, t_ns)
                        if res.enu is not None:
                            out.write(keys.GPS_ENU, res.enu, t_ns)
                        if res.heading is not None:
                            out.write(keys.GPS_HEADING, res.heading, t_ns)
    finally:
        if out is not None:
            out.close()
    st = reader.stats
    summary = {"frames": st.frames, "rejected": st.rejected, "bytes_skipped": st.bytes_skipped,
               "bytes": st.bytes_in, "bad_payload": bad_payload, "positions": printed,
               "no_origin": solver.counters.no_origin, "out_of_range": solver.counters.out_of_range}
    if out is not None:
        summary["mcap_messages"] = out.written
    print("hpr gps decode: " + json.dumps(summary), file=sys.stderr)
    return 0
