"""Replay: publish a recording back onto the bus with the original keys and encodings.

Pacing follows mission time (MCAP log_time, the message stamps; services/recorder/mcapfile.py):
message i goes out at ``t_wall0 + (log_time_i − log_time_start) / rate`` (``rate=None``: as fast as
possible), so a 189 s mission replays in about 189 s at rate 1 whatever the pace it was recorded at. The Zenoh
encoding comes from the channel metadata ``zenoh_encoding`` the recorder stores, else from the
schema name (``application/json;<schema name>``). Derived Foxglove channels are never replayed.

``clock=True`` publishes ``hpr/<robot>/sim/clock`` from the recording's time — the running maximum
of the message stamps (MCAP log_time), one tick per ``clock_dt_s`` of recorded time — so services
with ``[bus] clock = "sim"`` run on recorded time; recorded ``sim/clock`` samples are then replaced,
not doubled. With ``loop``, each pass shifts the clock by the recording's span so it never runs
backwards (the replayed payloads keep their recorded stamps).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Schema

from common import keys
from common.messages import MODELS_BY_NAME, Clock
from services.recorder.mcapfile import (
    OVERFLOW_ENCODING,
    OVERFLOW_TOPIC,
    RAW_ENCODING,
    ZENOH_JSON,
    Recording,
    iter_recording,
    unpack_overflow,
)

CLOCK_DT_S = 0.01  # the simulator's 10 ms step (docs/sim.md, lockstep protocol)
SIM_CLOCK_SUFFIX = "/" + keys.SIM_CLOCK.suffix
# Declared publishers (and cached key decisions) kept at most; keys past it are put one by one.
# A robot has a few dozen keys; a recording of a key flood must not hold a publisher per key.
MAX_PUBLISHERS = 10_000


@dataclass
class ReplayOptions:
    rate: float | None = 1.0  # None: --max
    loop: bool = False
    start_offset_s: float = 0.0
    keys: list[str] = field(default_factory=list)
    remap_robot: str | None = None
    clock: bool = False
    clock_dt_s: float = CLOCK_DT_S
    max_loops: int = 0  # with loop: stop after this many passes (0: until stopped)

    def __post_init__(self) -> None:
        if self.rate is not None and not self.rate > 0:
            raise ValueError(f"--rate {self.rate}: must be > 0 (use --max for as fast as possible)")
        if self.start_offset_s < 0:
            raise ValueError(f"--start-offset {self.start_offset_s}: must be ≥ 0")
        if self.remap_robot is not None:
            keys.check_id(self.remap_robot, "--remap-robot")
        if not self.clock_dt_s > 0:
            raise ValueError("clock dt must be > 0")


@dataclass
class ReplayItem:
    key: str
    payload: bytes
    encoding: str
    log_time: int
    publish_time: int


@dataclass
class ReplayStats:
    published: int = 0
    clock_ticks: int = 0
    loops: int = 0
    skipped: int = 0
    wall_s: float = 0.0
    complete: bool = True
    error: str = ""


def zenoh_encoding(schema: Schema | None, channel: Channel) -> str:
    """The Zenoh encoding a channel's messages were received with."""
    enc = channel.metadata.get("zenoh_encoding")
    if enc:
        return enc
    if schema is not None and schema.name in MODELS_BY_NAME:
        return ZENOH_JSON + schema.name
    if channel.message_encoding == "json":
        return "application/json"
    return RAW_ENCODING


def remap(key: str, robot: str | None) -> str:
    """``hpr/<old>/rest`` → ``hpr/<robot>/rest`` (other keys unchanged)."""
    if robot is None:
        return key
    parts = key.split("/", 2)
    if len(parts) == 3 and parts[0] == keys.ROOT:
        return f"{keys.ROOT}/{robot}/{parts[2]}"
    return key


def robot_of(key: str) -> str | None:
    parts = key.split("/", 2)
    return parts[1] if len(parts) == 3 and parts[0] == keys.ROOT else None


class KeySelector:
    def __init__(self, exprs: list[str]) -> None:
        import zenoh

        self._exprs = []
        for e in exprs:
            try:
                self._exprs.append(zenoh.KeyExpr(e))
            except Exception:
                raise ValueError(f"--keys {e!r}: not a valid Zenoh key expression") from None
        self._cache: dict[str, bool] = {}
        self._ke = zenoh.KeyExpr

    def wanted(self, key: str) -> bool:
        if not self._exprs:
            return True
        hit = self._cache.get(key)
        if hit is None:
            try:
                k = self._ke(key)
            except Exception:  # not a key (a damaged or foreign file): never replayed
                return False
            hit = any(e.intersects(k) for e in self._exprs)
            if len(self._cache) >= MAX_PUBLISHERS:
                self._cache.clear()
            self._cache[key] = hit
        return hit


def iter_items(path: str | Path, opts: ReplayOptions, rec: Recording | None = None) -> Iterator[ReplayItem]:
    """The messages one pass replays, in log-time order, filtered, remapped, offset applied."""
    selector = KeySelector(opts.keys)
    start: int | None = None
    offset_ns = int(opts.start_offset_s * 1e9)
    topic_ok: dict[int, bool] = {}  # per channel: its topic is a concrete Zenoh key
    for schema, channel, msg in iter_recording(path, rec, log_time_order=True):
        if channel.metadata.get("derived") == "true":
            continue
        ok = topic_ok.get(channel.id)
        if ok is None:
            ok = topic_ok[channel.id] = _valid_key(channel.topic)
        if not ok:
            continue
        if start is None:
            start = msg.log_time
        if msg.log_time - start < offset_ns:
            continue
        key, data, encoding = channel.topic, msg.data, None
        if key == OVERFLOW_TOPIC and channel.message_encoding == OVERFLOW_ENCODING:
            unpacked = unpack_overflow(data)
            if unpacked is None:
                continue
            key, encoding, data = unpacked
            if not _valid_key(key):
                continue
        if not selector.wanted(key):
            continue
        if opts.clock and key.endswith(SIM_CLOCK_SUFFIX):
            continue  # replaced by the clock we drive
        yield ReplayItem(remap(key, opts.remap_robot), data, encoding or zenoh_encoding(schema, channel),
                         msg.log_time, msg.publish_time)


def _valid_key(key: str) -> bool:
    import zenoh

    try:
        zenoh.KeyExpr(key)
    except Exception:
        return False
    return "*" not in key


class ClockDriver:
    """sim/clock ticks from the recorded stamps (running max, one tick per ``dt`` of recorded time)."""

    def __init__(self, dt_s: float) -> None:
        self.dt_ns = int(dt_s * 1e9)
        self.dt_s = dt_s
        self.first: int | None = None
        self.last_tick: int | None = None
        self.latest = 0
        self.shift = 0
        self.seq = 0

    def advance(self, stamp: int) -> list[Clock]:
        """Clock messages due before a message with ``stamp`` (already shifted for the loop)."""
        stamp += self.shift
        if stamp > self.latest:
            self.latest = stamp
        if self.first is None:
            self.first = self.latest
        if self.last_tick is not None and self.latest - self.last_tick < self.dt_ns:
            return []
        self.last_tick = self.latest
        step = round((self.latest - self.first) / self.dt_ns)
        self.seq += 1
        return [Clock(stamp=self.latest, seq=self.seq, step=step, dt_s=self.dt_s, lockstep=False)]


def replay(path: str | Path, opts: ReplayOptions, publish: Callable[[str, bytes, str], None],
           should_stop: Callable[[], bool] = lambda: False,
           sleep: Callable[[float], None] = time.sleep,
           progress: Callable[[ReplayStats, float], None] | None = None,
           progress_period_s: float = 1.0) -> ReplayStats:
    """Publish ``path`` through ``publish(key, payload, encoding)`` paced as ``opts`` says.

    ``progress(stats, mission_s)``: called at most every ``progress_period_s`` of wall time with the
    recorded time replayed so far in this pass (from the pass's first message)."""
    next_progress = time.monotonic() + progress_period_s
    stats = ReplayStats()
    clock = ClockDriver(opts.clock_dt_s) if opts.clock else None
    t_wall0 = time.monotonic()
    pass_start_wall = t_wall0
    pass_index = 0
    robots: list[str] = []  # robot ids seen so far (after --remap-robot)
    while True:
        rec = Recording(Path(path))
        t_log0: int | None = None
        pass_first_stamp: int | None = None
        for item in iter_items(path, opts, rec):
            if should_stop():
                stats.wall_s = time.monotonic() - t_wall0
                return stats
            if t_log0 is None:
                t_log0 = item.log_time
            if opts.rate is not None:
                due = pass_start_wall + (item.log_time - t_log0) / 1e9 / opts.rate
                wait = due - time.monotonic()
                if wait > 0:
                    sleep(wait)
            if clock is not None:
                if pass_first_stamp is None:
                    pass_first_stamp = item.log_time
                robot = robot_of(item.key)
                if robot is not None and robot not in robots:
                    robots.append(robot)
                for tick in clock.advance(item.log_time):
                    payload = tick.model_dump_json().encode()
                    for r in robots:  # every robot of the recording runs on the same recorded time
                        publish(keys.SIM_CLOCK.key(r), payload, ZENOH_JSON + "Clock")
                        stats.clock_ticks += 1
            publish(item.key, item.payload, item.encoding)
            stats.published += 1
            if progress is not None and (now := time.monotonic()) >= next_progress:
                next_progress = now + progress_period_s
                progress(stats, (item.log_time - t_log0) / 1e9)
        stats.complete = stats.complete and rec.complete
        stats.error = stats.error or rec.error
        pass_index += 1
        stats.loops = pass_index
        if not opts.loop or t_log0 is None or (opts.max_loops and pass_index >= opts.max_loops) or should_stop():
            break
        if clock is not None and pass_first_stamp is not None:
            # Next pass: recorded stamps start again at pass_first_stamp; continue one dt after the latest.
            clock.shift = clock.latest + clock.dt_ns - pass_first_stamp
            clock.last_tick = None
        pass_start_wall = time.monotonic()
    stats.wall_s = time.monotonic() - t_wall0
    return stats


def recorded_span_s(path: str | Path) -> float | None:
    """Seconds from a recording's first message to its last, from its summary (None: no summary, a cut file)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # a file cut short or not MCAP: the replay itself says what is wrong
        return None
    st = summary.statistics if summary is not None else None
    if st is None or st.message_count == 0:
        return None
    return (st.message_end_time - st.message_start_time) / 1e9


def progress_text(stats: ReplayStats, mission_s: float, span_s: float | None) -> str:
    """`hpr replay`'s progress line: recorded time replayed (of the whole), messages, pass."""
    of = f" of {span_s:.1f} s" if span_s is not None else ""
    return f"replaying: recorded time {mission_s:7.1f} s{of} | {stats.published} messages | pass {stats.loops + 1}"


def publish_on_zenoh(session, block: bool = True) -> tuple[Callable[[str, bytes, str], None], Callable[[], None]]:
    """A ``publish(key, payload, encoding)`` over ``session`` (one declared publisher per key/encoding)."""
    import zenoh

    pubs: dict[tuple[str, str], zenoh.Publisher] = {}
    cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP

    def publish(key: str, payload: bytes, encoding: str) -> None:
        pub = pubs.get((key, encoding))
        if pub is None:
            if len(pubs) >= MAX_PUBLISHERS:
                session.put(key, payload, encoding=zenoh.Encoding(encoding), congestion_control=cc)
                return
            pub = session.declare_publisher(key, encoding=zenoh.Encoding(encoding), congestion_control=cc)
            pubs[(key, encoding)] = pub
        pub.put(payload)

    def close() -> None:
        for pub in pubs.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        pubs.clear()

    return publish, close
