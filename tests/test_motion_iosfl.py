"""IOSFL (eq. 60–69), wheel references (eq. 58–59), odometry (eq. 52–57) and missions."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from common.geodesy import DEFAULT_ORIGIN
from services.motion import iosfl, mission


def test_eq67_inverts_eq65():
    p = iosfl.IosflParams(b=0.3, feedforward=False)
    rng = np.random.default_rng(0)
    for _ in range(20):
        th = rng.uniform(-3, 3)
        v, w = rng.uniform(-0.5, 0.5), rng.uniform(-1, 1)
        xbd = v * math.cos(th) - w * p.b * math.sin(th)  # eq. 65
        ybd = v * math.sin(th) + w * p.b * math.cos(th)
        # choose the desired point so that eq. 68-69 ask for exactly (xbd, ybd) (k = 1)
        xb, yb = iosfl.point_b(0.0, 0.0, th, p.b)
        v2, w2, sat = iosfl.control(0.0, 0.0, th, xb + xbd, yb + ybd, p)
        assert not sat
        assert (v2, w2) == pytest.approx((v, w), abs=1e-12)


def test_wheel_refs_and_unicycle_are_inverse():
    vr, vl = iosfl.wheel_refs(0.6, 0.4, 0.09, 0.59)
    assert vr == pytest.approx((2 * 0.6 + 0.4 * 0.59) / (2 * 0.09))  # eq. 58
    assert iosfl.unicycle(vr, vl, 0.09, 0.59) == pytest.approx((0.6, 0.4))


def test_saturation_keeps_curvature_and_wheel_limit():
    p = iosfl.IosflParams()
    v, w, sat = iosfl.saturate(2.0, 3.0, p)
    assert sat
    assert v / w == pytest.approx(2.0 / 3.0)
    assert max(abs(x) for x in iosfl.wheel_refs(v, w, p.wheel_radius, p.wheel_separation)) == pytest.approx(20.0)


def test_odometry_closes_a_circle():
    odo = iosfl.Odometry()
    vr, vl = iosfl.wheel_refs(0.5, 0.5, odo.r, odo.L)  # radius 1 m
    steps = round(2 * math.pi / 0.5 / 0.01)
    for _ in range(steps):
        odo.step(vr, vl, 0.01)
    assert math.hypot(odo.x, odo.y) < 0.01
    assert odo.theta == pytest.approx(2 * math.pi, abs=0.01)
    assert odo.distance == pytest.approx(2 * math.pi, abs=0.01)


def drive(m: mission.Mission, p: iosfl.IosflParams, t_max: float, dt: float = 0.01):
    """Ideal wheels (references met): IOSFL + unicycle kinematics along the mission."""
    tr = mission.PathTracker(m)
    odo = iosfl.Odometry()
    worst = 0.0
    t = 0.0
    while t < t_max and not tr.done:
        xd, yd, vx, vy = tr.update(odo.x, odo.y, dt)
        v, w, _ = iosfl.control(odo.x, odo.y, odo.theta, xd, yd, p, vx, vy)
        vr, vl = iosfl.wheel_refs(v, w, odo.r, odo.L)
        odo.step(vr, vl, dt)
        worst = max(worst, tr.cross_track)
        t += dt
    return tr, worst, t


def test_default_mission_is_the_parking_loop():
    m = mission.load()
    e, n = m.waypoints[:, 0], m.waypoints[:, 1]
    assert (e.max() - e.min(), n.max() - n.min()) == pytest.approx((40.0, 20.0))
    assert list(m.waypoints[0]) == [0.0, 0.0] and list(m.waypoints[-1]) == [0.0, 0.0]
    assert m.speed_m_s == 0.6 and m.laps == 1


def test_ideal_robot_completes_default_mission():
    m = mission.load()
    tr, worst, t = drive(m, iosfl.IosflParams(), 400.0)
    assert tr.done
    assert worst < 0.3
    assert t == pytest.approx(tr.length / m.speed_m_s, rel=0.05)


def test_lla_mission_file(tmp_path):
    pts = [DEFAULT_ORIGIN.enu_to_lla(e, n, 0.0)[:2] for e, n in [(0, 0), (10, 0), (10, 5)]]
    f = tmp_path / "m.json"
    f.write_text(json.dumps({"frame": "lla", "waypoints": [list(p) for p in pts], "speed_m_s": 0.5}))
    m = mission.load(f)
    assert m.waypoints == pytest.approx(np.array([[0, 0], [10, 0], [10, 5]]), abs=1e-6)
    assert mission.Mission.from_message(m.to_message()).waypoints == pytest.approx(m.waypoints)


@pytest.mark.parametrize("content,match", [
    ("{", "invalid JSON"),
    ('{"waypoints": [[0, 0]]}', "at least 2"),
    ('{"waypoints": [[0, 0], [1, 1]], "speed_m_s": -1}', "speed_m_s"),
    ('{"waypoints": [[0, 0], [1, 1]], "frame": "ecef"}', "frame"),
    ('{"waypoints": [[0, 0], [1, 1]], "colour": "red"}', "unknown field"),
])
def test_bad_mission_files(tmp_path, content, match):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(mission.MissionError, match=match) as exc:
        mission.load(f)
    assert str(f) in str(exc.value)


def test_reference_waits_for_a_held_robot():
    m = mission.Mission("line", np.array([[0.0, 0.0], [20.0, 0.0]]), 1.0)
    tr = mission.PathTracker(m, max_lead_m=2.0)
    for _ in range(1000):
        tr.update(0.0, 0.0, 0.01)
    assert tr.s_ref == pytest.approx(2.0, abs=0.02)
    assert not tr.done


def test_laps_repeat_a_closed_loop():
    one = mission.load()
    two = mission.Mission(one.name, one.waypoints, one.speed_m_s, one.goal_tolerance_m, laps=2)
    assert mission.PathTracker(two).length == pytest.approx(2 * mission.PathTracker(one).length)
    assert mission.PathTracker(one).length == pytest.approx(2 * (40 + 20) - 8 * 4 + 2 * math.pi * 4, rel=1e-3)
