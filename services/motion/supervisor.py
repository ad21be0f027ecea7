"""What the motion service decides around its controller: mode, staleness, fix ordering, progress.

Pure (no bus, no clock of its own): the service hands every message in with the service-clock time
it was taken at and publishes what comes back. Modes:

- ``idle``     no gps/enu yet: zero volts, the wheels' speed still estimated;
- ``driving``  control (GPC/PI + IOSFL) on every wheel sample;
- ``stale``    no gps/enu for ``gps_timeout_s`` or no io/wheels for ``wheel_timeout_s``: zero volts,
               the reason in motion/state and the diagnostics; control resumes when inputs return;
- ``done``     the mission's goal is reached: the wheels are held at zero.

GPS fixes wait in stamp order and are applied just before the first wheel sample stamped after
them, so a lockstep run applies the same fixes at the same step whatever order Zenoh's threads
delivered them in. The command limit is the bus voltage of io/power, which comes from the same
publisher as io/wheels and so arrives in order with them (power/state, from another process, would
reach a lockstep run at a step that depends on scheduling); without io/power for ``power_timeout_s``
it falls back to the nominal pack voltage.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from common.messages import EnuPosition, Heading, MissionPath, MotionState, MotorCommand, PowerSample, WheelSpeeds
from services.motion import mission as missionmod
from services.motion import progress as progressmod
from services.motion.config import MotionSection
from services.motion.controller import MotionController, wrap_angle

NS = 1_000_000_000
MAX_PENDING_FIXES = 20  # GPS fixes waiting for a wheel sample (2 s at 10 Hz): older ones are superseded


@dataclass(frozen=True)
class Notice:
    """An event for ``motion/events``."""

    kind: str
    text: str
    level: str = "info"


@dataclass
class Output:
    """What one input produced: a motor command, whether motion/state is due, events."""

    command: MotorCommand | None = None
    state: MotionState | None = None
    notices: list[Notice] = field(default_factory=list)


@dataclass
class SupervisorState:
    mode: str = "idle"
    reason: str = "waiting for io/wheels and gps/enu"
    gps_ns: int | None = None          # service-clock time of the last valid fix taken
    gps_stamp: int | None = None       # its stamp (older ones are rejected)
    wheel_ns: int | None = None
    power_ns: int | None = None
    state_ns: int | None = None        # last motion/state published
    bus_v: float = 0.0
    heading_known: bool = False
    last_wheels: WheelSpeeds | None = None
    pending_fixes: list[tuple[int, float, float]] = field(default_factory=list)  # (stamp, e, n)


class Supervisor:
    def __init__(self, cfg: MotionSection, ctrl: MotionController, counters: Counter[str] | None = None) -> None:
        self.cfg = cfg
        self.ctrl = ctrl
        self.st = SupervisorState(bus_v=cfg.nominal_bus_v)
        self.counters: Counter[str] = Counter() if counters is None else counters
        self._wheel_timeout = int(cfg.wheel_timeout_s * NS)
        self._gps_timeout = int(cfg.gps_timeout_s * NS)
        self._state_period = int(cfg.state_period_s * NS)
        self._power_timeout = int(cfg.power_timeout_s * NS)

    # --- health ------------------------------------------------------------------------------
    def health(self) -> tuple[str, str]:
        """Diagnostics state and message."""
        st = self.st
        message = st.reason if st.mode in ("stale", "idle") else f"{st.mode}: mission {self.ctrl.mission.name}"
        return ("stale" if st.mode == "stale" else "ok"), message

    def set_mode(self, mode: str, reason: str) -> list[Notice]:
        st = self.st
        notices = []
        if (mode, reason) != (st.mode, st.reason):
            if mode == "stale":
                self.counters["stale_events"] += 1
                notices.append(Notice("stale", reason, "warning"))
            elif st.mode == "stale":
                notices.append(Notice("resumed", f"inputs back ({mode})"))
            if mode == "done":
                notices.append(Notice("goal_reached", f"mission {self.ctrl.mission.name!r} done"))
        st.mode, st.reason = mode, reason
        return notices

    def _gps_problem(self, now: int) -> str:
        if self.st.gps_ns is None:
            return "waiting for gps/enu"
        age = now - self.st.gps_ns
        return f"no gps/enu for {age / 1e9:.2f} s" if age > self._gps_timeout else ""

    # --- inputs ------------------------------------------------------------------------------
    def on_wheels(self, msg: WheelSpeeds, now: int) -> Output:
        """One motor command per wheel sample (None for a sample older than the last one)."""
        st, ctrl = self.st, self.ctrl
        if st.last_wheels is not None and msg.stamp <= st.last_wheels.stamp:
            self.counters["wheels_stale_rejected"] += 1  # replayed/foreign sample older than the last one
            return Output()
        st.wheel_ns = now
        self.counters["wheels"] += 1
        self._apply_fixes(msg.stamp)
        problem = self._gps_problem(now)
        if ctrl.done:
            res, mode = ctrl.hold(msg.left_rad_s, msg.right_rad_s, msg.dt_s), "done"
        elif problem:
            res = ctrl.hold(msg.left_rad_s, msg.right_rad_s, msg.dt_s)
            mode = "idle" if st.gps_ns is None else "stale"
        else:
            res = ctrl.step(msg.left_rad_s, msg.right_rad_s, msg.dt_s, st.bus_v)
            mode = "done" if ctrl.done else "driving"
        out = Output(command=MotorCommand(stamp=0, seq=0, left_v=res.left_v, right_v=res.right_v,
                                          answers_seq=msg.seq, answers_step=msg.step, enable=mode == "driving"))
        out.notices = self.set_mode(mode, problem if mode in ("stale", "idle") else "")
        st.last_wheels = msg
        if st.state_ns is None or now - st.state_ns >= self._state_period:
            st.state_ns = now
            out.state = self.motion_state(msg)
        return out

    def on_enu(self, msg: EnuPosition, now: int) -> None:
        st = self.st
        if not msg.valid:
            self.counters["gps_invalid"] += 1
            return
        if st.gps_stamp is not None and msg.stamp <= st.gps_stamp:
            self.counters["gps_stale_rejected"] += 1
            return
        st.gps_stamp = msg.stamp
        st.gps_ns = now
        st.pending_fixes.append((msg.stamp, msg.e_m, msg.n_m))
        del st.pending_fixes[:-MAX_PENDING_FIXES]

    def _apply_fixes(self, before_ns: int) -> None:
        """Fixes stamped before this wheel sample, in stamp order."""
        pending = self.st.pending_fixes
        while pending and pending[0][0] < before_ns:
            _t, e, n = pending.pop(0)
            self.ctrl.on_position(e, n)

    def on_heading(self, msg: Heading) -> list[Notice]:
        if not msg.valid:
            return []
        notices = []
        if not self.st.heading_known:
            # odometry heading (eq. 54) is relative: the INS yaw anchors it at start and after a restart
            self.st.heading_known = True
            self.ctrl.odo.theta = msg.yaw_rad
            notices.append(Notice("heading", f"heading initialised from the MIDG yaw: {msg.yaw_rad:.3f} rad"))
        self.ctrl.on_heading(msg.yaw_rad)
        return notices

    def on_power(self, msg: PowerSample, now: int) -> None:
        self.st.power_ns = now
        self.st.bus_v = msg.bus_v

    def on_mission(self, msg: MissionPath) -> list[Notice]:
        """A mission message handled in place (tests, tools); the service prepares bus missions off the
        loop with :class:`services.motion.mission.MissionIntake` and hands them to :meth:`adopt_mission`."""
        new = missionmod.Mission.from_message(msg)
        if same_mission(new, self.ctrl.mission):
            return []  # our own announcement
        return self.adopt_mission(new, missionmod.PathTracker(new, self.cfg.max_lead_m))

    def adopt_mission(self, new: missionmod.Mission, tracker: missionmod.PathTracker) -> list[Notice]:
        """Swap in a prepared mission and its tracker whole."""
        self.ctrl.mission, self.ctrl.tracker = new, tracker
        self.counters["missions"] += 1
        return [Notice("mission", f"new mission {new.name!r}: {len(new.waypoints)} points, {new.speed_m_s} m/s")]

    # --- timers ------------------------------------------------------------------------------
    def check_wheels(self, now: int) -> Output:
        """No wheel sample for wheel_timeout_s: command zero (the io_bridge watchdog does too)."""
        st, ctrl = self.st, self.ctrl
        if st.wheel_ns is None or st.mode == "stale" and st.reason.startswith("no io/wheels"):
            return Output()
        age = now - st.wheel_ns
        if age <= self._wheel_timeout:
            return Output()
        out = Output(command=MotorCommand(stamp=0, seq=0, left_v=0.0, right_v=0.0, enable=False))
        ctrl.hold(ctrl.last.left_est, ctrl.last.right_est, estimated=True)  # zero applied from now on
        out.notices = self.set_mode("stale", f"no io/wheels for {age / 1e6:.0f} ms")
        if st.last_wheels is not None:
            out.state = self.motion_state(st.last_wheels)
        return out

    def check_power(self, now: int) -> list[Notice]:
        """No io/power for power_timeout_s: limit commands by the nominal pack voltage (Table 4)
        rather than a bus voltage that may no longer hold."""
        st, cfg = self.st, self.cfg
        if st.power_ns is None or now - st.power_ns <= self._power_timeout \
                or st.bus_v == cfg.nominal_bus_v:
            return []
        st.bus_v = cfg.nominal_bus_v
        return [Notice("power_stale", f"no io/power for {cfg.power_timeout_s:g} s: limiting commands "
                       f"by the nominal {cfg.nominal_bus_v:g} V", "warning")]

    # --- outputs -----------------------------------------------------------------------------
    def motion_state(self, w: WheelSpeeds) -> MotionState:
        ctrl, st = self.ctrl, self.st
        r, odo, tr = ctrl.last, ctrl.odo, ctrl.tracker
        return MotionState(
            stamp=0, seq=0, controller=self.cfg.controller, mode=st.mode, left_ref=r.left_ref, right_ref=r.right_ref,
            left_meas=w.left_rad_s, right_meas=w.right_rad_s, left_est=r.left_est, right_est=r.right_est,
            left_v=r.left_v, right_v=r.right_v, x_m=odo.x, y_m=odo.y, theta_rad=wrap_angle(odo.theta),
            ref_x_m=ctrl.ref_xy[0], ref_y_m=ctrl.ref_xy[1], cross_track_m=tr.cross_track,
            distance_m=odo.distance, progress=tr.progress, goal_reached=tr.done,
            stale_reason=st.reason[:200] if st.mode in ("stale", "idle") else "")

    # --- progress across restarts ------------------------------------------------------------
    def restore(self, p: progressmod.Progress) -> Notice:
        """Carry on where the robot was when the service stopped mid-mission."""
        ctrl = self.ctrl
        tr, odo = ctrl.tracker, ctrl.odo
        tr.s_ref, tr.s_robot, tr.done = p.s_ref, p.s_robot, p.done
        odo.x, odo.y, odo.theta, odo.distance = p.x, p.y, p.theta, p.distance
        ctrl.have_position = True
        return Notice("resumed_mission", f"mission {ctrl.mission.name!r} resumed at {100 * tr.progress:.1f} %",
                      "warning")

    def progress(self, mission_id: str, now: int) -> progressmod.Progress:
        tr, odo = self.ctrl.tracker, self.ctrl.odo
        return progressmod.Progress(mission=mission_id, s_ref=tr.s_ref, s_robot=tr.s_robot, x=odo.x, y=odo.y,
                                    theta=odo.theta, distance=odo.distance, done=tr.done, stamp=now)


def same_mission(a: missionmod.Mission, b: missionmod.Mission) -> bool:
    return (a.name, a.speed_m_s, a.goal_tolerance_m, a.laps) == (b.name, b.speed_m_s, b.goal_tolerance_m, b.laps) \
        and a.waypoints.shape == b.waypoints.shape and bool((abs(a.waypoints - b.waypoints) < 1e-9).all())
