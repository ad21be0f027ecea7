"""Offline decoding of a raw MIDG II capture (``hpr gps decode``) and its MCAP export.

With ``--json``, stdout: one JSON line per decoded position message::

    {"msg": "GPS_PV"|"NAV_PV", "t_ms": int, "lat", "lon", "alt", "e", "n", "u", "valid", "fix"}

(e, n, u are null until the ENU origin is known), and stderr: a one-line JSON summary (frames,
rejected, bytes skipped, positions). Without it, stdout: a readable summary — frames per message
type, the ENU origin, the first and last fix with the time between them, the extent of the valid
positions — and a table of at most :data:`TABLE_ROWS` positions evenly spread over the capture
(latitude, longitude, height and E, N, U). ``--out`` writes the messages the gps service would have published, in the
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
TABLE_ROWS = 20  # positions shown without --json (evenly spaced; --json prints every one)


def _row(t0_ms: int, p: dict) -> str:
    enu = ("       –        –       –" if p["e"] is None else f"{p['e']:8.2f} {p['n']:8.2f} {p['u']:7.2f}")
    return (f"{(p['t'] - t0_ms) / 1000.0:9.3f}  {p['msg']:<6}  {p['lat']:12.7f}  {p['lon']:12.7f}  {p['alt']:8.2f}  "
            f"{enu}  {'yes' if p['valid'] else 'no ':>5}  {p['fix']}")


def human_summary(path: Path, summary: dict, per_type: dict[str, int], positions: list[dict],
                  origin: tuple[float, float, float] | None, origin_given: bool) -> str:
    """What a person wants from a capture: what is in it, where it starts and ends, and a few positions."""
    lines = [f"{path}: {summary['bytes']} bytes, {summary['frames']} frames ({summary['rejected']} rejected, "
             f"{summary['bytes_skipped']} bytes skipped, {summary['bad_payload']} with a bad payload)",
             "messages: " + (", ".join(f"{k} {v}" for k, v in sorted(per_type.items())) or "none")]
    valid = [p for p in positions if p["valid"]]
    lines.append(f"positions: {len(positions)} ({len(valid)} valid)"
                 + (f", {summary['no_origin']} not placeable without an origin" if summary["no_origin"] else "")
                 + (f", {summary['out_of_range']} out of range" if summary["out_of_range"] else ""))
    if origin is not None:
        lines.append(f"ENU origin: {origin[0]:.7f}°, {origin[1]:.7f}°, {origin[2]:.2f} m "
                     + ("(--origin)" if origin_given else "(the first valid fix)"))
    if positions:
        t0 = positions[0]["t"]
        first, last = (valid[0], valid[-1]) if valid else (positions[0], positions[-1])
        for label, p in (("first fix", first), ("last fix", last)):
            enu = "" if p["e"] is None else f", E {p['e']:.2f} N {p['n']:.2f} U {p['u']:.2f} m"
            lines.append(f"{label}: GPS time {p['t'] / 1000.0:.3f} s ({p['msg']}), {p['lat']:.7f}° {p['lon']:.7f}° "
                         f"h {p['alt']:.2f} m{enu}")
        lines.append(f"duration: {(last['t'] - first['t']) / 1000.0:.3f} s between the first and last fix")
        placed = [p for p in valid if p["e"] is not None]
        if placed:
            es = [p["e"] for p in placed]
            ns = [p["n"] for p in placed]
            lines.append(f"extent: E {min(es):.2f} … {max(es):.2f} m, N {min(ns):.2f} … {max(ns):.2f} m")
        step = max(1, -(-len(positions) // TABLE_ROWS))
        shown = positions[::step]
        if shown[-1] is not positions[-1]:
            shown.append(positions[-1])
        lines += ["", f"{'t [s]':>9}  {'msg':<6}  {'lat [°]':>12}  {'lon [°]':>12}  {'h [m]':>8}  {'E [m]':>8} "
                      f"{'N [m]':>8} {'U [m]':>7}  {'valid':>5}  fix"]
        lines += [_row(t0, p) for p in shown]
        if step > 1:
            lines.append(f"(one in {step} of the {len(positions)} positions; --json prints every one)")
    return "\n".join(lines)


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
    per_type: dict[str, int] = {}
    positions: list[dict] = []
    # Time base for records: the MIDG timestamp, unwrapped across GPS week rollovers.
    last_t = -1
    offset = 0
    try:
        with path.open("rb") as f:
            while chunk := f.read(CHUNK):
                for frame in reader.feed(chunk):
                    per_type[frame.name] = per_type.get(frame.name, 0) + 1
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
                    if res.fix is not None:
                        enu = res.enu
                        line = {"msg": res.fix.source, "t_ms": msg.t_ms, "lat": res.fix.lat_deg,
                                "lon": res.fix.lon_deg, "alt": res.fix.alt_m,
                                "e": enu.e_m if enu else None, "n": enu.n_m if enu else None,
                                "u": enu.u_m if enu else None, "valid": res.fix.valid, "fix": res.fix.fix_type}
                        printed += 1
                        if args.json:
                            sys.stdout.write(json.dumps(line) + "\n")
                        else:
                            positions.append({**line, "t": last_t})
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
    if args.json:
        print("hpr gps decode: " + json.dumps(summary), file=sys.stderr)
    else:
        f = solver.frame
        origin = None if f is None else (f.lat0_deg, f.lon0_deg, f.alt0_m)
        print(human_summary(path, summary, per_type, positions, origin, cfg.origin is not None))
        if out is not None:
            print(f"wrote {out.written} messages to {args.out}")
    return 0
