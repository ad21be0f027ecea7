"""`hpr replay run.mcap --view`: a recording played into Foxglove, Foxglove's time bar in charge (play, pause,
speed, seek through the PlaybackControl capability), seen by a real Foxglove WebSocket client; the Player's
pacing on mission time."""

from __future__ import annotations

import base64
import os
import random
import signal
import subprocess
import sys
import threading
import time

from foxglove.websocket import PlaybackCommand, PlaybackStatus
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

from common import bus
from services.recorder.mcapfile import BusMcapWriter
from services.recorder.replay import ReplayOptions
from services.viewer import derive
from services.viewer.playback import Player, play, time_range
from tests.conftest import ROOT, free_port, wait_until
from tests.foxglove_ws import FoxgloveWsClient, ensure_client
from tests.recorder_mission import mission

T0 = 1_000_000_000


def lockstep_recording(path, duration_s: float) -> list[tuple[str, int]]:
    """A run recorded 10× faster than real time (receive time 1 ms per 10 ms of stamps): (key, stamp) written."""
    w = BusMcapWriter(path)
    base = time.time_ns()
    out = []
    for key, msg in mission(duration_s=duration_s, t0_ns=T0):
        w.write(key, bus.encode(msg), "application/json;" + type(msg).__name__, base + (msg.stamp - T0) // 10)
        out.append((key, msg.stamp))
    w.close()
    return out


class Req:
    """A PlaybackControlRequest as the SDK hands it to the listener."""

    def __init__(self, command, speed=1.0, seek=None, rid="x"):
        self.playback_command, self.playback_speed, self.seek_time, self.request_id = command, speed, seek, rid


def test_player_paces_on_mission_time_pauses_and_seeks(tmp_path):
    path = tmp_path / "r.mcap"
    written = lockstep_recording(path, 1.0)
    first, last = time_range(path)
    assert (first, last) == (min(s for _k, s in written), max(s for _k, s in written))
    player = Player(first, last, speed=4.0, playing=False)
    got: list[tuple[str, int, float]] = []
    stop = threading.Event()
    th = threading.Thread(target=play, args=(path, ReplayOptions(), player,
                                             lambda k, _p, _e, t: got.append((k, t, time.monotonic())), stop.is_set))
    th.start()
    try:
        assert not wait_until(lambda: got, 0.3), "paused at the start: nothing may be sent"
        t_play = time.monotonic()
        state = player.request(Req(PlaybackCommand.Play, speed=4.0))
        assert state.status == PlaybackStatus.Playing and state.request_id == "x"
        assert wait_until(lambda: player.state().status == PlaybackStatus.Ended, 20)
        took = time.monotonic() - t_play
        span_s = (last - first) / 1e9
        assert took >= 0.9 * span_s / 4.0, (took, span_s)  # paced on mission time at 4× (receive times 10× shorter)
        assert [(k, t) for k, t, _w in got] == sorted(written, key=lambda x: x[1])  # everything, in mission time
        # seek to the middle: the messages from there on again, in order
        n = len(got)
        mid = first + (last - first) // 2
        state = player.request(Req(PlaybackCommand.Play, speed=50.0, seek=mid))
        assert state.did_seek and state.current_time == mid
        assert wait_until(lambda: player.state().status == PlaybackStatus.Ended, 20)
        again = [t for _k, t, _w in got[n:]]
        assert again and min(again) >= mid and again == sorted(again)
        assert len(again) == sum(1 for _k, s in written if s >= mid)
    finally:
        stop.set()
        th.join(10)


def test_nothing_from_before_a_seek_is_sent_once_the_seek_is_answered(tmp_path):
    """Seeks while playing flat out (every message due at once): after a seek's answer, every message
    sent is stamped at or after its target — the time bar never jumps back to the old position."""
    path = tmp_path / "r.mcap"
    lockstep_recording(path, 1.0)
    first, last = time_range(path)
    player = Player(first, last, speed=1000.0, playing=True)
    log: list[tuple[str, int]] = []  # ("seek", target) before the request, ("answered", target), ("sent", t)
    lock = threading.Lock()

    def forward(_k, _p, _e, t):
        with lock:
            log.append(("sent", t))

    stop = threading.Event()
    th = threading.Thread(target=play, args=(path, ReplayOptions(), player, forward, stop.is_set))
    th.start()
    rng = random.Random(7)
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # threads switch often: a request can land between a due check and the send
    try:
        for _ in range(100):
            target = rng.randrange(first, last)
            with lock:
                log.append(("seek", target))
            player.request(Req(PlaybackCommand.Play, speed=1000.0, seek=target))
            with lock:
                log.append(("answered", target))
            assert wait_until(lambda: log[-1][0] == "sent", 10)
    finally:
        sys.setswitchinterval(interval)
        stop.set()
        th.join(10)
    answered = None
    for kind, t in log:
        if kind == "seek":
            answered = None
        elif kind == "answered":
            answered = t
        elif answered is not None:
            assert t >= answered, (t, answered)


def test_replay_view_with_a_real_foxglove_client(tmp_path):
    ensure_client()
    path = tmp_path / "run.mcap"
    written = lockstep_recording(path, 3.0)
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "common.cli", "replay", str(path), "--view", str(port)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    client = None
    try:
        assert proc.stdout is not None and "ws://127.0.0.1:" in proc.stdout.readline()
        client = FoxgloveWsClient(f"ws://127.0.0.1:{port}")
        info = client.wait_for(lambda evs: next((e for e in evs if e["ev"] == "serverInfo"), None), 15, "serverInfo")
        assert {"playbackControl", "time"} <= set(info["capabilities"])
        wheels, tf = "hpr/r1/io/wheels", derive.tf_topic("r1")
        client.send(op="subscribe", topics=[wheels, tf])
        client.wait_for(lambda _e: {wheels, tf} <= set(client.channels()), 15, "channels")
        client.send(op="playback", command="play", speed=2.0, id="go")
        client.wait_for(lambda evs: any(e["ev"] == "playback" and e["id"] == "go" and e["status"] == "playing"
                                        for e in evs), 10, "playing")
        client.wait_for(lambda _e: len(client.messages(wheels)) >= 30, 20, "wheels")
        client.send(op="playback", command="pause", speed=2.0, id="stop")
        paused = client.wait_for(lambda evs: next((e for e in evs if e["ev"] == "playback" and e["id"] == "stop"
                                                   and e["status"] == "paused"), None), 10, "paused")
        paused_at = int(paused["currentTime"])
        stamps = [s for k, s in written if k == wheels]
        for ev in client.messages(wheels):  # log time = the recorded stamp (mission time)
            assert int(ev["logTime"]) == ev["data"]["stamp"] and ev["data"]["stamp"] in stamps
        pose = FrameTransforms.FromString(base64.b64decode(client.messages(tf)[-1]["base64"])).transforms[0]
        assert pose.parent_frame_id == "enu"
        late = stamps[-50]
        assert paused_at < late
        n = len(client.messages(wheels))
        client.send(op="playback", command="play", speed=1.0, seek=late, id="jump")
        client.wait_for(lambda evs: any(e["ev"] == "playback" and e["id"] == "jump" and e["didSeek"]
                                        for e in evs), 10, "the seek")
        client.wait_for(lambda evs: any(e["ev"] == "playback" and e["status"] == "ended" for e in evs), 20, "the end")
        after = [int(e["logTime"]) for e in client.messages(wheels)[n:]]
        # The SDK sends message data and playback states from two queues, whichever is ready first
        # (foxglove-sdk connected_client/poller.rs), so a message sent before the pause can arrive after
        # the pause's answer: such a straggler is stamped at or before the paused time. Nothing stamped
        # between the paused time and the seek target may come (the old pass stopped at the pause), and
        # from the target on, the rest of the recording in order.
        assert max(int(e["logTime"]) for e in client.messages(wheels)[:n]) <= paused_at  # nothing past the pause
        assert all(t <= paused_at or t >= late for t in after), (paused_at, late, after[:5])
        resumed = [t for t in after if t > paused_at]
        assert resumed and min(resumed) >= late and resumed == sorted(resumed) and resumed[-1] == stamps[-1]
    finally:
        if client is not None:
            client.close()
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "replayed" in out, out   # Ctrl-C: a clean stop, its count printed
