"""``hpr gps decode FILE --origin LAT,LON,H --json [--out FILE.mcap]``: decode a raw MIDG II capture."""

from __future__ import annotations

import argparse


def register(registry) -> None:
    p = registry.subcommand("gps", "decode", "decode a raw MIDG II capture (one JSON line per position message)",
                            cmd_decode)
    p.add_argument("file", help="raw bytes as read from the MIDG II serial port")
    p.add_argument("--origin", metavar="LAT,LON,H", help="ENU origin (default: the first valid fix)")
    p.add_argument("--json", action="store_true", help="print one JSON object per GPS_PV/NAV_PV message")
    p.add_argument("--out", metavar="FILE.mcap", help="also write gps/fix, gps/enu, gps/heading to an MCAP file")
    p.add_argument("--robot", default="r1", help="robot id of the MCAP channel keys (default r1)")
    p.add_argument("--device-enu-origin", metavar="LAT,LON,H",
                   help="reference of ENU-format positions (default: the ENU origin)")


def cmd_decode(args: argparse.Namespace) -> int:
    from services.gps.decode import decode_file

    return decode_file(args)
