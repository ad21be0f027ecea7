"""One computation of a run (services/stack/fold.py): the summary depends on the messages, never on the
order their streams interleaved in on the way, and the run ends where the mission does."""

from __future__ import annotations

import random

from common import keys
from services.stack.fold import RANK, RunFold, fold_recording, gating_keys
from tests.recorder_mission import Truth, mission


def _messages():
    return [(keys.topic_for_key(k), k, msg) for k, msg in mission(truth=Truth(), duration_s=40.0)
            if keys.topic_for_key(k) in RANK]


def _fold(items) -> dict:
    f = RunFold(gating_keys("r1"))
    for topic, key, msg in items:
        f.add(topic, key, msg)
    return f.finish().as_dict(real_time_factor=0.0, restarts={})


def test_any_interleaving_of_the_streams_gives_the_same_summary():
    items = _messages()
    reference = _fold(sorted(items, key=lambda x: (x[2].stamp, RANK[x[0]])))
    assert reference["alarms"] and reference["carriers"] and reference["distance_m"] > 0  # a run with a story
    rng = random.Random(7)
    for _ in range(3):
        # each stream in its own order, each message late by up to 3 s of mission time (less than SILENT_S):
        # the streams overtake one another at random, as over a loaded network
        arrival, last = [], {}
        for _topic, key, msg in items:
            t = max(last.get(key, 0.0), msg.stamp / 1e9 + rng.uniform(0.0, 3.0))
            last[key] = t
            arrival.append(t)
        merged = [it for _t, it in sorted(zip(arrival, items, strict=True), key=lambda p: p[0])]
        assert merged != items
        assert _fold(merged) == reference


def test_the_run_ends_at_the_goal_and_the_tail_is_left_out():
    items = _messages()
    goal_at = items[len(items) // 2][2].stamp
    for k, (topic, key, msg) in enumerate(items):
        if topic is keys.MOTION_STATE and msg.stamp >= goal_at:
            items[k] = (topic, key, msg.model_copy(update={"goal_reached": True}))
            end = msg.stamp
            break
    f = RunFold(gating_keys("r1"))
    for topic, key, msg in items:
        f.add(topic, key, msg)
    s = f.finish()
    assert f.end_ns == end and s.last_stamp_ns == end and s.goal_reached


def test_a_recordings_pairs_fold_as_the_live_messages_do():
    items = _messages()
    live = _fold(items)
    recorded = fold_recording(((key, msg.model_dump(mode="json")) for _t, key, msg in items), "r1")
    assert recorded.summary.as_dict(real_time_factor=0.0, restarts={}) == live


def test_the_end_is_reached_once_every_stream_has_passed_it():
    """The live monitor stops waiting once each gating stream has a message past the end (those are not folded)."""
    items = sorted(_messages(), key=lambda x: (x[2].stamp, RANK[x[0]]))
    end = items[len(items) // 2][2].stamp
    f = RunFold(gating_keys("r1"))
    f.end_at(end)
    seen_past: set[str] = set()
    waited = set(gating_keys("r1")) & {key for _t, key, _m in items}
    for topic, key, msg in items:
        f.add(topic, key, msg)
        if msg.stamp > end:
            seen_past.add(key)
        if waited <= seen_past:
            break
        assert not f.reached_end()
    assert f.reached_end() and f.finish().last_stamp_ns <= end


def test_a_cap_known_ahead_keeps_out_what_arrives_past_it_before_the_end_is_declared():
    """`hpr up --duration`: the monitor learns the end from the clock only after the streams ran past it."""
    items = sorted(_messages(), key=lambda x: (x[2].stamp, RANK[x[0]]))
    cap = items[len(items) // 3][2].stamp
    f = RunFold(gating_keys("r1"))
    f.cap(cap)
    for topic, key, msg in items:  # everything, far past the cap, before the end is declared
        f.add(topic, key, msg)
    f.end_at(cap)
    assert f.finish().last_stamp_ns == cap
