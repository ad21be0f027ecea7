"""``hpr record``, ``hpr record recover``, ``hpr replay``, ``hpr report``. Import-light."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


def register(registry) -> None:
    from common.cli import add_common_run_arguments

    rec = registry.command("record", "record the bus to MCAP: hpr record OUT.mcap [--keys EXPR…] | "
                           "hpr record recover FILE", cmd_record)
    rec.add_argument("target", metavar="OUT.mcap|recover", help="output file, or 'recover' to repair FILE")
    rec.add_argument("file", nargs="?", help="(recover) the damaged recording")
    rec.add_argument("--in-place", action="store_true", help="(recover) replace FILE by the repaired file")
    rec.add_argument("--recovered", metavar="OUT", help="(recover) where to write (default FILE-recovered.mcap)")
    add_common_run_arguments(rec)
    from services.recorder.service import add_arguments

    add_arguments(rec)

    rp = registry.command("replay", "publish a recording back onto the bus", cmd_replay)
    rp.add_argument("file", help="MCAP recording")
    pace = rp.add_mutually_exclusive_group()
    pace.add_argument("--rate", type=float, default=1.0, help="speed factor (1 = recorded pace)")
    pace.add_argument("--max", action="store_true", help="as fast as possible")
    rp.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    rp.add_argument("--loops", type=int, default=0, metavar="N", help="with --loop: stop after N passes")
    rp.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    rp.add_argument("--keys", nargs="+", default=[], metavar="EXPR",
                    help="replay only these key expressions (as recorded, before --remap-robot)")
    rp.add_argument("--remap-robot", metavar="ID", help="publish under hpr/<ID>/… instead of the recorded robot")
    rp.add_argument("--clock", action="store_true", help="drive sim/clock from the recording's time")
    rp.add_argument("--wait", type=float, default=1.0, metavar="S",
                    help="seconds to let subscribers connect before the first message")
    rp.add_argument("--view", type=int, nargs="?", const=8765, metavar="PORT",
                    help="play into Foxglove on ws://127.0.0.1:PORT (default 8765) instead of the bus; Foxglove's "
                         "time bar plays, pauses, seeks and sets the speed (docs/viewer.md)")
    rp.add_argument("--host", default="127.0.0.1", help="with --view: address to bind (default 127.0.0.1)")
    rp.add_argument("--config", "-c", help="robot TOML (bus section)")
    rp.add_argument("--zenoh-config", help="Zenoh JSON5 config file")
    rp.add_argument("--rendezvous", help="rendezvous endpoint (overrides [bus] rendezvous)")

    rep = registry.command("report", "plots like the thesis figures + summary.md from a recording", cmd_report)
    rep.add_argument("file", help="MCAP recording")
    rep.add_argument("--out", "-o", required=True, help="output directory")
    rep.add_argument("--robot", help="robot id to report on (default: the one whose keys carry the mission: the "
                     "most motion and power messages)")
    rep.add_argument("--until", type=float, metavar="S", help="the mission ended at this mission time [s] (the "
                     "--duration of the `hpr up` that recorded it; default: the goal, else the end of the file)")


def cmd_record(args: argparse.Namespace) -> int:
    from common.runner import fail

    if args.target == "recover":
        if not args.file:
            return fail("hpr record recover", ValueError("missing FILE"))
        return _recover(args)
    if args.file:
        return fail("hpr record", ValueError(f"unexpected argument {args.file!r} (did you mean --keys?)"))
    if args.out is not None:
        return fail("hpr record", ValueError("give the output file once, as OUT.mcap (--out is for hpr run recorder)"))
    from common import config as cfgmod
    from common import runner
    from common.cli import resolve_bus
    from services.recorder.service import SERVICE, apply_arguments

    try:
        where = resolve_bus(args)
        robot_config = where.config
        section = robot_config.section("recorder", SERVICE.config_model)
        args.out = args.target
        section = apply_arguments(section, args)
        rc = runner.run(SERVICE, robot_config, section, args.zenoh_config)
        if rc == 0:  # which bus it was, once the run is over (an error stays one line)
            print(f"hpr record: recorded robot {robot_config.robot.id} at {robot_config.bus.rendezvous} "
                  f"({where.describe()})", file=sys.stderr)
        return rc
    except (cfgmod.ConfigError, runner.ServiceError) as exc:
        return fail("hpr record", exc)
    except KeyboardInterrupt:
        return 130


def _recover(args: argparse.Namespace) -> int:
    from common.runner import fail
    from services.recorder.mcapfile import recover

    src = Path(args.file)
    if not src.is_file():
        return fail("hpr record recover", FileNotFoundError(f"{src}: no such file"))
    dst = src if args.in_place else Path(args.recovered) if args.recovered else src.with_name(
        f"{src.stem}-recovered{src.suffix or '.mcap'}")
    try:
        count, rec = recover(src, dst)
    except ValueError as exc:
        return fail("hpr record recover", exc)
    except OSError as exc:
        return fail("hpr record recover", OSError(f"{dst}: {exc.strerror or exc}"))
    state = "was complete" if rec.complete else f"was cut short: {rec.error}"
    print(f"{src}: {count} messages kept ({state}) → {dst}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    import signal
    import threading
    import time

    from common import bus
    from common import config as cfgmod
    from common.cli import resolve_bus
    from common.runner import fail
    from services.recorder.replay import ReplayOptions, progress_text, publish_on_zenoh, recorded_span_s, replay

    if not Path(args.file).is_file():
        return fail("hpr replay", FileNotFoundError(f"{args.file}: no such file"))
    if args.view is not None:
        return _replay_view(args)
    try:
        opts = ReplayOptions(rate=None if args.max else args.rate, loop=args.loop, start_offset_s=args.start_offset,
                             keys=args.keys, remap_robot=args.remap_robot, clock=args.clock, max_loops=args.loops)
        # the robot whose `hpr up --sim` run it joins if no config is given (--clock here is replay's own flag)
        where = resolve_bus(argparse.Namespace(config=args.config, zenoh_config=args.zenoh_config,
                                               rendezvous=args.rendezvous, robot=args.remap_robot))
        print(f"hpr replay: onto robot {where.config.robot.id}'s bus at {where.config.bus.rendezvous} "
              f"({where.describe()})", file=sys.stderr, flush=True)
        session = bus.open_session(where.zenoh_config, where.config.bus.rendezvous)
    except (ValueError, FileNotFoundError, cfgmod.ConfigError) as exc:
        return fail("hpr replay", exc)
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    publish, close = publish_on_zenoh(session)
    try:
        time.sleep(max(0.0, args.wait))
        span = recorded_span_s(args.file)
        pace = "as fast as the bus takes it" if args.max else f"at {args.rate:g}× its pace" + (
            f" (about {span / args.rate:.0f} s a pass)" if span is not None else "")
        print(f"hpr replay: {args.file}: " + (f"{span:.1f} s recorded" if span is not None else "no summary (cut "
              "short?)") + f", replayed {pace}", file=sys.stderr, flush=True)
        end = "\r" if sys.stderr.isatty() else "\n"
        stats = replay(args.file, opts, publish, should_stop=stop.is_set, sleep=stop.wait,
                       progress=lambda st, t: print(progress_text(st, t, span), end=end, file=sys.stderr, flush=True))
        if end == "\r":
            print(file=sys.stderr)
    except KeyboardInterrupt:
        return 130
    except ValueError as exc:
        return fail("hpr replay", exc)
    finally:
        close()
        session.close()
        signal.signal(signal.SIGTERM, previous)
    tail = "" if stats.complete else f" (file cut short: {stats.error}; replayed what was readable)"
    print(f"replayed {stats.published} messages ({stats.clock_ticks} clock ticks, {stats.loops} pass(es)) "
          f"in {stats.wall_s:.2f} s{tail}")
    return 0


def _replay_view(args: argparse.Namespace) -> int:
    import signal
    import threading

    from common.runner import fail
    from services.recorder.replay import ReplayOptions
    from services.viewer.config import ViewerConfig
    from services.viewer.playback import serve

    stop = threading.Event()
    got: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        got.append(signum)
        stop.set()
    # Ctrl-C too ends the replay through the stop event: the player sees it within its state period and
    # the server is stopped from a known place, never from wherever a KeyboardInterrupt happened to land
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        opts = ReplayOptions(rate=None if args.max else args.rate, keys=args.keys, remap_robot=args.remap_robot)
        cfg = ViewerConfig(host=args.host, port=args.view)
        sent = serve(args.file, opts, cfg, stop.is_set,
                     lambda port: print(f"hpr replay: serving {args.file} at ws://{args.host}:{port} "
                                        "(Foxglove: open connection, Foxglove WebSocket)", flush=True))
    except (ValueError, OSError) as exc:
        return fail("hpr replay", exc)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"replayed {sent} messages into the view")
    return 130 if signal.SIGINT in got else 0


def cmd_report(args: argparse.Namespace) -> int:
    from common.runner import fail

    if not Path(args.file).is_file():
        return fail("hpr report", FileNotFoundError(f"{args.file}: no such file"))
    from services.recorder.report import ReportError, make_report

    try:
        if args.until is not None and not (math.isfinite(args.until) and args.until > 0):
            raise ReportError(f"--until {args.until:g}: must be a mission time > 0 s")
        result = make_report(args.file, args.out, robot=args.robot, until_s=args.until)
    except ReportError as exc:
        return fail("hpr report", exc)
    for p in result.figures:
        print(p)
    print(result.summary_path)
    if not result.complete:
        print(f"note: {args.file} was cut short ({result.error}); reported what was readable", file=sys.stderr)
    return 0
