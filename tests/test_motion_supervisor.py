"""Motion's mode machine, staleness, GPS-fix ordering and progress restore, without a bus.

The real controller and the shipped default mission; time is the service-clock nanoseconds the
service would pass in.
"""

from __future__ import annotations

import numpy as np

from common import messages as m
from services.motion import mission as missionmod
from services.motion import progress as progressmod
from services.motion.config import MotionSection
from services.motion.controller import MotionController
from services.motion.supervisor import MAX_PENDING_FIXES, Supervisor

MS = 1_000_000
CFG = MotionSection()  # gps_timeout_s 1 s, wheel_timeout_s 50 ms, power_timeout_s 1 s


def make(cfg: MotionSection = CFG) -> Supervisor:
    return Supervisor(cfg, MotionController(cfg, missionmod.load()))


def wheels(k: int, w: float = 0.0) -> m.WheelSpeeds:
    """Wheel sample k of a 100 Hz stream (stamp k·10 ms)."""
    return m.WheelSpeeds(stamp=k * 10 * MS, seq=k, left_rad_s=w, right_rad_s=w, left_counts=0, right_counts=0,
                         dt_s=0.01, step=k)


def fix(stamp_ms: int, e: float = 0.0, n: float = 0.0, valid: bool = True) -> m.EnuPosition:
    return m.EnuPosition(stamp=stamp_ms * MS, seq=0, e_m=e, n_m=n, u_m=0.0, valid=valid, origin_lat_deg=25.31,
                         origin_lon_deg=55.49, origin_alt_m=0.0)


def test_idle_until_a_fix_then_drives_and_answers_the_sample():
    s = make()
    out = s.on_wheels(wheels(1), 10 * MS)
    assert s.st.mode == "idle" and s.health() == ("ok", "waiting for gps/enu")
    assert out.command.enable is False and (out.command.left_v, out.command.right_v) == (0.0, 0.0)
    assert (out.command.answers_seq, out.command.answers_step) == (1, 1)
    assert out.notices == []  # idle → idle: nothing to announce
    s.on_enu(fix(15), 15 * MS)
    out = s.on_wheels(wheels(2), 20 * MS)
    assert s.st.mode == "driving" and out.command.enable is True
    assert out.command.left_v > 0.0 and out.command.right_v > 0.0  # the mission lies ahead: drive forward
    assert s.health()[0] == "ok" and s.health()[1].startswith("driving: mission ")


def test_gps_timeout_goes_stale_once_and_resumes_with_the_next_fix():
    s = make()
    s.on_enu(fix(0), 0)
    for k in range(1, 101):                      # 1 s of wheels with no further fix: still within the timeout
        out = s.on_wheels(wheels(k), k * 10 * MS)
    assert s.st.mode == "driving"
    out = s.on_wheels(wheels(101), 1010 * MS)   # 1.01 s since the fix > gps_timeout_s
    assert s.st.mode == "stale" and out.command.enable is False and out.command.left_v == 0.0
    assert [(n.kind, n.level) for n in out.notices] == [("stale", "warning")]
    assert out.notices[0].text == "no gps/enu for 1.01 s"
    assert s.health() == ("stale", "no gps/enu for 1.01 s")
    assert s.counters["stale_events"] == 1
    s.on_enu(fix(1015), 1015 * MS)
    out = s.on_wheels(wheels(102), 1020 * MS)
    assert s.st.mode == "driving" and [n.kind for n in out.notices] == ["resumed"]
    assert s.counters["stale_events"] == 1


def test_fixes_apply_before_the_first_later_wheel_sample_whatever_the_arrival_order():
    """A fix stamped after a wheel sample but delivered before it waits for the next sample: the
    same run gives the same commands whichever of Zenoh's threads delivered first."""
    def run(fix_first: bool) -> list[tuple[float, float]]:
        s = make()
        s.on_enu(fix(0), 0)
        cmds = []
        for k in range(1, 60):
            f = fix(k * 10 + 5, e=0.02 * k) if k % 10 == 0 else None  # stamped between samples k and k+1
            if f is not None and fix_first:
                s.on_enu(f, k * 10 * MS)
            out = s.on_wheels(wheels(k, w=0.1 * k), k * 10 * MS)  # the wheels speed up as driven
            cmds.append((out.command.left_v, out.command.right_v))
            if f is not None and not fix_first:
                s.on_enu(f, k * 10 * MS)
        return cmds

    a, b = run(True), run(False)
    assert a == b
    assert len(set(a)) > 10  # the commands do change along the run (a real comparison)


def test_old_and_invalid_fixes_and_replayed_wheels_are_rejected():
    s = make()
    s.on_enu(fix(100), 0)
    s.on_enu(fix(100), 0)            # same stamp again
    s.on_enu(fix(50), 0)             # older
    s.on_enu(fix(200, valid=False), 0)
    assert (s.counters["gps_stale_rejected"], s.counters["gps_invalid"]) == (2, 1)
    assert len(s.st.pending_fixes) == 1
    for k in range(MAX_PENDING_FIXES + 5):
        s.on_enu(fix(300 + k), 0)
    assert len(s.st.pending_fixes) == MAX_PENDING_FIXES and s.st.pending_fixes[-1][0] == (300 + 24) * MS
    assert s.on_wheels(wheels(5), 0).command is not None
    out = s.on_wheels(wheels(5), 0)  # the same sample replayed
    assert out.command is None and s.counters["wheels_stale_rejected"] == 1 and s.counters["wheels"] == 1


def test_wheel_timeout_commands_zero_once_and_publishes_state():
    s = make()
    s.on_enu(fix(0), 0)
    s.on_wheels(wheels(1, w=2.0), 10 * MS)
    assert s.check_wheels(60 * MS).command is None              # 50 ms: not yet
    out = s.check_wheels(61 * MS)                                # 51 ms > wheel_timeout_s
    assert out.command == m.MotorCommand(stamp=0, seq=0, left_v=0.0, right_v=0.0, enable=False)
    assert s.st.mode == "stale" and s.st.reason == "no io/wheels for 51 ms"
    assert out.state is not None and out.state.mode == "stale" and out.state.stale_reason == "no io/wheels for 51 ms"
    assert s.check_wheels(200 * MS).command is None              # already stale for the same reason
    out = s.on_wheels(wheels(30), 300 * MS)
    assert s.st.mode == "driving" and [n.kind for n in out.notices] == ["resumed"]


def test_power_timeout_falls_back_to_the_nominal_voltage_once():
    s = make()
    s.on_power(m.PowerSample.model_construct(bus_v=18.0), 0)
    assert s.st.bus_v == 18.0
    assert s.check_power(1000 * MS) == []                  # exactly the timeout: still fresh
    notices = s.check_power(1001 * MS)
    assert s.st.bus_v == CFG.nominal_bus_v
    assert [(n.kind, n.level) for n in notices] == [("power_stale", "warning")]
    assert s.check_power(5000 * MS) == []


def test_progress_survives_a_restart(tmp_path):
    a = make()
    a.on_enu(fix(0), 0)
    for k in range(1, 300):
        a.on_wheels(wheels(k, w=3.0), k * 10 * MS)
    mission = a.ctrl.mission
    mid = progressmod.mission_id(mission)
    progressmod.save(tmp_path, a.progress(mid, 3 * 10**9))
    b = make()
    loaded = progressmod.load(tmp_path, mission)
    assert loaded is not None
    notice = b.restore(loaded)
    assert notice.kind == "resumed_mission" and notice.level == "warning"
    assert b.progress(mid, 3 * 10**9) == a.progress(mid, 3 * 10**9)
    assert b.ctrl.tracker.progress > 0.0 and b.ctrl.have_position
    other = missionmod.Mission("other", np.array([[0.0, 0.0], [5.0, 0.0]]), 0.5)
    assert progressmod.load(tmp_path, other) is None             # another mission starts from its beginning


def test_done_holds_zero_and_announces_the_goal_once():
    s = make()
    p = s.progress("x", 0)
    p.done = True
    s.restore(p)
    s.on_enu(fix(0), 0)
    out = s.on_wheels(wheels(1, w=1.0), 10 * MS)
    assert s.st.mode == "done" and out.command.enable is False and out.command.left_v == 0.0
    assert [n.kind for n in out.notices] == ["goal_reached"]
    assert s.on_wheels(wheels(2), 20 * MS).notices == []


def test_own_mission_announcement_is_ignored_and_a_new_one_replaces_it():
    s = make()
    assert s.on_mission(s.ctrl.mission.to_message()) == []
    new = missionmod.Mission("square", np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]), 0.4)
    notices = s.on_mission(new.to_message())
    assert [n.kind for n in notices] == ["mission"] and s.ctrl.mission.name == "square"
    assert s.counters["missions"] == 1
