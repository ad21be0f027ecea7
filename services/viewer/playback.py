"""A recording played into Foxglove with its time bar in charge: ``hpr replay run.mcap --view [PORT]``.

:class:`Player` is the playback state (pure and thread-safe): playing or paused, the speed, a pending
seek; it maps mission time (the recording's log time) to the wall clock from an anchor that moves on
every play, seek and speed change. The SDK's PlaybackControl requests (play, pause, speed, seek from
Foxglove's time bar) go to :meth:`Player.request`, which answers with the new state. :func:`play`
reads the recording in log-time order (:func:`services.recorder.replay.iter_items`) and hands each
message to ``forward`` when it is due; a seek starts the read again at the requested time.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from foxglove.websocket import PlaybackCommand, PlaybackControlRequest, PlaybackState, PlaybackStatus

from services.recorder.mcapfile import Recording, iter_recording
from services.recorder.replay import ReplayOptions, iter_items, remap, zenoh_encoding
from services.viewer.config import ViewerConfig

STATE_PERIOD_S = 0.1  # how often the state (current time) goes to the clients while playing


def time_range(path: str | Path) -> tuple[int, int]:
    """(first, last) log time of the replayable messages (derived channels left out); ValueError when empty."""
    first, last, _keys = scan(path)
    return first, last


def scan(path: str | Path, remap_robot: str | None = None) -> tuple[int, int, dict[str, str]]:
    """(first, last) log time of the replayable messages and their keys → Zenoh encodings; ValueError when empty."""
    first = last = None
    found: dict[str, str] = {}
    for schema, channel, msg in iter_recording(path, Recording(Path(path))):
        if channel.metadata.get("derived") == "true":
            continue
        first = msg.log_time if first is None else min(first, msg.log_time)
        last = msg.log_time if last is None else max(last, msg.log_time)
        found.setdefault(remap(channel.topic, remap_robot), zenoh_encoding(schema, channel))
    if first is None or last is None:
        raise ValueError(f"{path}: no messages to replay")
    return first, last, found


@dataclass
class _Anchor:
    wall: float  # monotonic seconds
    log: int  # ns of mission time shown at ``wall``


class Player:
    """Playback state shared by the SDK's thread (requests) and the replay thread (pacing)."""

    def __init__(self, start_ns: int, end_ns: int, *, speed: float = 1.0, playing: bool = True,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.start_ns, self.end_ns = start_ns, end_ns
        self.speed = speed
        self.playing = playing
        self.ended = False
        self._clock = clock
        self._anchor = _Anchor(clock(), start_ns)
        self._seek: int | None = None
        self._cv = threading.Condition()
        self.current = start_ns

    # --- the SDK's side --------------------------------------------------------------------
    def request(self, req: PlaybackControlRequest) -> PlaybackState:
        """Apply one PlaybackControl request; returns the state to answer with."""
        with self._cv:
            now_log = self._now_log()
            if req.playback_speed and req.playback_speed > 0:
                self.speed = float(req.playback_speed)
            did_seek = req.seek_time is not None
            if did_seek:
                target = min(max(int(req.seek_time), self.start_ns), self.end_ns)
                self._seek, now_log, self.ended = target, target, False
            play = req.playback_command == PlaybackCommand.Play
            if play and self.ended:  # play at the end: from the start again
                self._seek, now_log, self.ended = self.start_ns, self.start_ns, False
            self.playing = play
            self._anchor = _Anchor(self._clock(), now_log)
            self.current = now_log
            self._cv.notify_all()
            return self._state(did_seek, req.request_id)

    def state(self, did_seek: bool = False, request_id: str | None = None) -> PlaybackState:
        with self._cv:
            return self._state(did_seek, request_id)

    def _state(self, did_seek: bool, request_id: str | None) -> PlaybackState:
        status = (PlaybackStatus.Ended if self.ended else PlaybackStatus.Playing if self.playing
                  else PlaybackStatus.Paused)
        return PlaybackState(status=status, current_time=self.current, playback_speed=self.speed,
                             did_seek=did_seek, request_id=request_id)

    def _now_log(self) -> int:
        if not self.playing or self.ended:
            return self.current
        return self._anchor.log + int((self._clock() - self._anchor.wall) * self.speed * 1e9)

    # --- the replay thread's side ----------------------------------------------------------
    def take_seek(self) -> int | None:
        with self._cv:
            seek, self._seek = self._seek, None
            return seek

    def send_when_due(self, log_time: int, should_stop: Callable[[], bool], send: Callable[[], None]) -> bool:
        """Block until ``log_time`` is due (paused: until played), then ``send()``; False when a seek or a
        stop comes first (nothing sent). ``send`` runs under the lock that :meth:`request` takes, so a
        pause or seek is applied either before the message is due (it is not sent) or after it was sent:
        once a seek's answer is out, nothing from before the seek is sent."""
        with self._cv:
            while not should_stop():
                if self._seek is not None:
                    return False
                if self.playing:
                    wait = (log_time - self._anchor.log) / 1e9 / self.speed - (self._clock() - self._anchor.wall)
                    if wait <= 0:
                        self.current = max(self.current, log_time)
                        send()
                        return True
                    self._cv.wait(min(wait, STATE_PERIOD_S))
                else:
                    self._cv.wait(STATE_PERIOD_S)
            return False

    def finish(self) -> bool:
        """The pass reached the end: ended, paused at the last message. False (nothing changed) when a seek
        came in as the pass ended: the seek's answer stands and the next pass takes it."""
        with self._cv:
            if self._seek is not None:
                return False
            self.ended, self.playing, self.current = True, False, self.end_ns
            return True

    def wait_for_seek(self, should_stop: Callable[[], bool]) -> int | None:
        """After the end: block until a seek (or a play, which seeks to the start) or a stop."""
        with self._cv:
            while not should_stop() and self._seek is None:
                self._cv.wait(STATE_PERIOD_S)
            seek, self._seek = self._seek, None
            return seek


def play(path: str | Path, opts: ReplayOptions, player: Player, forward: Callable[[str, bytes, str, int], None],
         should_stop: Callable[[], bool], on_progress: Callable[[], None] = lambda: None) -> int:
    """Feed ``path`` to ``forward(key, payload, encoding, log_time)`` as ``player`` paces it; returns messages sent."""
    sent = 0
    position: int | None = player.start_ns
    while position is not None and not should_stop():
        pass_opts = replace(opts, start_offset_s=max(0, position - player.start_ns) / 1e9, loop=False)
        interrupted = False
        last_progress = time.monotonic()
        for item in iter_items(path, pass_opts):
            if not player.send_when_due(item.log_time, should_stop,
                                        lambda it=item: forward(it.key, it.payload, it.encoding, it.log_time)):
                interrupted = True
                break
            sent += 1
            if time.monotonic() - last_progress >= STATE_PERIOD_S:
                last_progress = time.monotonic()
                on_progress()
        if should_stop():
            break
        if interrupted:
            position = player.take_seek()
            continue
        if player.finish():
            on_progress()
        position = player.wait_for_seek(should_stop)
    return sent


def serve(path: str | Path, opts: ReplayOptions, cfg: ViewerConfig, should_stop: Callable[[], bool],
          on_ready: Callable[[int], None] = lambda _port: None) -> int:
    """Serve ``path`` to Foxglove on ``cfg.host:cfg.port`` until ``should_stop()``; returns messages sent.

    The server advertises PlaybackControl and Time over the recording's time range; the replay starts
    paused at the first message, at speed ``opts.rate`` (1 with ``--max``) once Foxglove plays it."""
    from services.viewer.bridge import Bridge
    from services.viewer.server import start

    first, last, found = scan(path, opts.remap_robot)
    player = Player(first, last, speed=opts.rate or 1.0, playing=False)  # the time bar starts it
    bridge = Bridge(queue=cfg.queue, flush_period_s=cfg.flush_period_s)
    for key, encoding in found.items():  # every recorded key is there before the time bar starts
        try:
            bridge.advertise(key, encoding)
        except ValueError:
            continue  # a key whose encoding contradicts it: counted when its messages come
    counters: Counter = Counter()
    server, _listener = start(cfg, bridge, counters, live=False, playback_range=(first, last),
                              on_playback=player.request)
    on_ready(server.port)

    def progress() -> None:
        server.broadcast_time(player.current)
        server.broadcast_playback_state(player.state())

    try:
        return play(path, opts, player, lambda k, p, e, t: bridge.forward(k, p, e, t), should_stop, progress)
    finally:
        server.stop()
