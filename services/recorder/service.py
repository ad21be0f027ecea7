"""Recorder service: every sample on ``hpr/**`` to MCAP (``hpr run recorder --out FILE``, ``hpr record``).

Reads: the configured key expressions (default ``hpr/**``, every robot), raw Zenoh samples through
``ctx.session`` — the bytes are recorded as received, never re-encoded.
Writes: the MCAP file(s); ``recorder/diagnostics`` counters (received, written, dropped, queued,
seq_gaps, raw, schemaless, files, bytes, rejected, bad_stamps, overflow) and ``recorder/events``
(start, split, stop, errors).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import zenoh

from common import keys
from common.keys import check_id
from common.runner import ServiceContext, ServiceDef, ServiceError
from services.recorder.config import RecorderConfig

# A live stack's health tokens reach a new session within 20–300 ms on 2 busy cores (services/stack/up.py
# STACK_CHECK_S): after 2 s without one, the recorder is not on the bus it was meant for.
ALONE_S = 2.0
SIM_STAMP_SLACK_NS = 3600 * 10**9  # an hour past the newest simulated time: far more than any skew in a stack


def resolve_out(template: str, robot: str) -> Path:
    """The output path; never an existing file (a restarted recorder must not truncate what its
    predecessor wrote before a crash: it continues in ``run-1.mcap``, ``run-2.mcap``, …)."""
    path = Path(template.format(robot=check_id(robot, "robot id"),
                                utc=time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())))
    n = 0
    candidate = path
    while candidate.is_file():  # a regular file only: a device (/dev/full, a FIFO) is written as given
        n += 1
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
    return candidate


def set_counters(ctx: ServiceContext, values: dict[str, int]) -> None:
    """Replace (not add to: ``Counter.update`` adds) the diagnostics counters."""
    for name, value in values.items():
        ctx.counters[name] = value


def main(ctx: ServiceContext) -> None:
    from common.cli import version
    from services.recorder.mcapfile import BusMcapWriter, default_metadata
    from services.recorder.recorder import Recorder

    cfg: RecorderConfig = ctx.config
    path = resolve_out(cfg.out, ctx.robot)
    metadata = default_metadata(ctx.robot, version(), ctx.robot_config.model_dump_json(), cfg.keys, cfg.exclude)
    try:
        writer = BusMcapWriter(path, metadata=metadata, chunk_size=cfg.chunk_kb * 1024,
                               split_size=int(cfg.split_size_mb * 1e6),
                               split_duration_ns=int(cfg.split_duration_s * 1e9),
                               fsync=cfg.fsync, foxglove=cfg.foxglove,
                               # simulated time: a stamp over an hour past the newest simulator stamp is not one
                               stamp_limit_ns=(lambda: ctx.clock.horizon_ns() + SIM_STAMP_SLACK_NS)
                               if ctx.clock.simulated else None)
    except OSError as exc:
        raise ServiceError(f"recorder: cannot create {path}: {exc.strerror or exc}") from None
    rec = Recorder(writer, exclude=cfg.exclude, flush_period_s=cfg.flush_period_s, max_queue=cfg.max_queue).start()
    rec.subscribe(ctx.session, cfg.keys)  # raw samples on hpr/** (or the configured expressions)
    started = time.monotonic()
    files_seen = [1]

    def tick() -> None:
        c = rec.counts()
        set_counters(ctx, c.as_counters())
        lost = c.dropped
        hostile = c.rejected or c.bad_stamps or c.overflow  # recorded (or counted) but not as sent
        ctx.state = "error" if rec.error else "degraded" if lost or c.seq_gaps or hostile else "ok"
        ctx.message = (f"{writer.path}: {c.written} written / {c.received} received, {lost} dropped, "
                       f"{c.seq_gaps} seq gaps, {c.bytes / 1e6:.1f} MB")
        if c.files != files_seen[0]:
            files_seen[0] = c.files
            ctx.event("split", f"recording continues in {writer.path}", path=str(writer.path), part=c.files)
        if rec.error:
            ctx.event("write_error", rec.error, level="error")
            ctx.stop(1)
        elif cfg.duration_s and time.monotonic() - started >= cfg.duration_s:
            ctx.stop(0)

    def close() -> None:
        c = rec.stop()
        set_counters(ctx, c.as_counters())
        files = ", ".join(str(p) for p in writer.paths)
        ctx.log.info("recorded %d of %d messages (%d excluded, %d dropped, %d seq gaps) to %s", c.written,
                     c.received, c.excluded, c.dropped, c.seq_gaps, files)
        if rec.error:
            ctx.log.error("%s", rec.error)
            ctx.exit_code = 1

    others: set[str] = set()  # the robot's other live services: a recorder alone on its bus says so

    def on_health(sample) -> None:  # Zenoh's thread: a set add
        if sample.kind == zenoh.SampleKind.PUT:
            others.add(str(sample.key_expr).rsplit("/", 1)[-1])

    health = ctx.session.liveliness().declare_subscriber(keys.health_pattern(ctx.robot), on_health, history=True)

    def look() -> None:
        if not others - {"recorder"}:
            ctx.event("alone", f"no service of robot {ctx.robot} is live at {ctx.robot_config.bus.rendezvous} after "
                      f"{ALONE_S:g} s: recording what comes (check --robot, --rendezvous and the Zenoh config)",
                      level="warning")

    def close_all() -> None:
        health.undeclare()
        close()

    ctx.on_close(close_all)
    ctx.every(0.25, tick, sim_time=False)
    ctx.after(ALONE_S, look)
    ctx.event("recording", f"recording {', '.join(cfg.keys)} to {path}", path=str(path))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", "-o", help="output MCAP file ({robot}, {utc} placeholders)")
    p.add_argument("--keys", nargs="+", metavar="EXPR", help="key expressions to record (default hpr/**)")
    p.add_argument("--exclude", nargs="+", metavar="EXPR", help="key expressions not to record")
    p.add_argument("--split-size", type=float, metavar="MB", help="start a new file past this size")
    p.add_argument("--split-duration", type=float, metavar="S", help="start a new file after this many seconds")
    p.add_argument("--duration", type=float, metavar="S", help="stop after this many seconds")
    p.add_argument("--no-fsync", action="store_true", help="don't fsync at each flush (faster, less crash-safe)")


def apply_arguments(cfg: RecorderConfig, args: argparse.Namespace) -> RecorderConfig:
    update = {}
    for name, field in (("out", "out"), ("keys", "keys"), ("exclude", "exclude"), ("split_size", "split_size_mb"),
                        ("split_duration", "split_duration_s"), ("duration", "duration_s")):
        value = getattr(args, name, None)
        if value is not None:
            update[field] = value
    if getattr(args, "no_fsync", False):
        update["fsync"] = False
    from common.config import validate_section

    return validate_section({**cfg.model_dump(), **update}, RecorderConfig, "command line", "recorder")


def check(cfg: RecorderConfig, robot_config) -> None:
    """The output can be created: its nearest existing folder is a writable directory."""
    import os

    path = resolve_out(cfg.out, robot_config.robot.id)
    folder = next(d for d in (path.absolute().parent, *path.absolute().parents) if d.exists())
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise ServiceError(f"recorder: cannot create {path}: {folder} is not a writable directory")


SERVICE = ServiceDef(name="recorder", main=main, config_model=RecorderConfig, check=check,
                     description="record every bus message to MCAP (Foxglove-ready)",
                     add_arguments=add_arguments, apply_arguments=apply_arguments,
                     raw_reads="every key matching [recorder] keys (default hpr/**, every robot) minus exclude")
