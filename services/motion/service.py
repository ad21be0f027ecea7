"""motion service: GPC + KF wheel control under IOSFL path following (thesis Fig. 44).

Reads   io/wheels (WheelSpeeds)      → one motion/cmd per sample, first thing in the handler
        gps/enu (EnuPosition)        → position for IOSFL (stale after gps_timeout_s)
        gps/heading (Heading)        → MIDG yaw, used when [motion.iosfl] heading = "midg"
        power/state (PowerState)     → bus voltage, the command limit ±min(V_bus, driver limit)
        motion/mission (MissionPath) → replaces the active mission
Writes  motion/cmd (MotorCommand)    answers_seq/answers_step = the wheel sample's seq/step
        motion/state (MotionState)   every state_period_s of service-clock time
        motion/mission (MissionPath) the active mission, at start and every mission_period_s
Stale: no wheel sample for wheel_timeout_s or no GPS for gps_timeout_s (service clock) → zero volts,
mode "stale", reason in diagnostics and motion/state; control resumes when the inputs return.
"""

from __future__ import annotations

import argparse
import gc
import threading

import zenoh

from common import keys
from common.messages import (
    EnuPosition,
    Heading,
    MotionState,
    MotorCommand,
    PowerState,
    WheelSpeeds,
)
from common.runner import ServiceContext, ServiceDef, ServiceError
from services.motion import mission as missionmod
from services.motion import progress as progressmod
from services.motion.config import MotionSection
from services.motion.controller import MotionController, wrap_angle

NS = 1_000_000_000
MAX_PENDING_FIXES = 20  # GPS fixes waiting for a wheel sample (2 s at 10 Hz): older ones are superseded


def main(ctx: ServiceContext) -> None:
    cfg: MotionSection = ctx.config
    try:
        active = missionmod.load(cfg.mission)
    except missionmod.MissionError as exc:
        raise ServiceError(str(exc)) from None
    ctrl = MotionController(cfg, active)
    restored = progressmod.load(cfg.state_dir, active) if cfg.state_dir else None
    if restored is not None:  # a restart mid-mission: carry on where the robot is
        tr = ctrl.tracker
        tr.s_ref, tr.s_robot, tr.done = restored.s_ref, restored.s_robot, restored.done
        ctrl.odo.x, ctrl.odo.y, ctrl.odo.theta = restored.x, restored.y, restored.theta
        ctrl.odo.distance = restored.distance
        ctrl.have_position = True
        ctx.event("resumed_mission", f"mission {active.name!r} resumed at {100 * tr.progress:.1f} %", level="warning")
    cmd_pub = ctx.publisher(keys.MOTOR_CMD)
    state_pub = ctx.publisher(keys.MOTION_STATE)
    mission_pub = ctx.publisher(keys.MISSION)
    st = {"gps_ns": None, "wheel_ns": None, "power_state_ns": None, "bus_v": cfg.nominal_bus_v,
          "state_ns": None, "gps_stamp": None, "heading_known": False, "mode": "idle",
          "reason": "waiting for io/wheels and gps/enu",
          "last_wheels": None}
    pending_fixes: list[tuple[int, float, float]] = []
    wheel_timeout = int(cfg.wheel_timeout_s * NS)
    gps_timeout = int(cfg.gps_timeout_s * NS)

    def set_mode(mode: str, reason: str) -> None:
        if (mode, reason) != (st["mode"], st["reason"]):
            if mode == "stale":
                ctx.counters["stale_events"] += 1
                ctx.event("stale", reason, level="warning")
            elif st["mode"] == "stale":
                ctx.event("resumed", f"inputs back ({mode})")
            if mode == "done":
                ctx.event("goal_reached", f"mission {ctrl.mission.name!r} done")
        st["mode"], st["reason"] = mode, reason
        ctx.state = "stale" if mode == "stale" else "ok"
        ctx.message = reason if mode in ("stale", "idle") else f"{mode}: mission {ctrl.mission.name}"

    def gps_problem(now: int) -> str:
        if st["gps_ns"] is None:
            return "waiting for gps/enu"
        age = now - st["gps_ns"]
        return f"no gps/enu for {age / 1e9:.2f} s" if age > gps_timeout else ""

    def on_wheels(msg: WheelSpeeds, _key: str) -> None:
        last = st["last_wheels"]
        if last is not None and msg.stamp <= last.stamp:
            ctx.counters["wheels_stale_rejected"] += 1  # replayed/foreign sample older than the last one
            return
        now = ctx.clock.now_ns()
        st["wheel_ns"] = now
        ctx.counters["wheels"] += 1
        apply_fixes(msg.stamp)
        problem = gps_problem(now)
        if ctrl.done:
            res, mode = ctrl.hold(msg.left_rad_s, msg.right_rad_s, msg.dt_s), "done"
        elif problem:
            res, mode = ctrl.hold(msg.left_rad_s, msg.right_rad_s, msg.dt_s), ("idle" if st["gps_ns"] is None
                                                                                else "stale")
        else:
            res = ctrl.step(msg.left_rad_s, msg.right_rad_s, msg.dt_s, st["bus_v"])
            mode = "done" if ctrl.done else "driving"
        cmd_pub.put(MotorCommand(stamp=0, seq=0, left_v=res.left_v, right_v=res.right_v, answers_seq=msg.seq,
                                 answers_step=msg.step, enable=mode == "driving"))
        set_mode(mode, problem if mode in ("stale", "idle") else "")
        st["last_wheels"] = msg
        if st["state_ns"] is None or now - st["state_ns"] >= int(cfg.state_period_s * NS):
            st["state_ns"] = now
            publish_state(msg)

    def publish_state(w: WheelSpeeds) -> None:
        r = ctrl.last
        odo, tr = ctrl.odo, ctrl.tracker
        state_pub.put(MotionState(
            stamp=0, seq=0, controller=cfg.controller, mode=st["mode"], left_ref=r.left_ref, right_ref=r.right_ref,
            left_meas=w.left_rad_s, right_meas=w.right_rad_s, left_est=r.left_est, right_est=r.right_est,
            left_v=r.left_v, right_v=r.right_v, x_m=odo.x, y_m=odo.y, theta_rad=wrap_angle(odo.theta),
            ref_x_m=ctrl.ref_xy[0], ref_y_m=ctrl.ref_xy[1], cross_track_m=tr.cross_track,
            distance_m=odo.distance, progress=tr.progress, goal_reached=tr.done,
            stale_reason=st["reason"][:200] if st["mode"] in ("stale", "idle") else ""))

    def check_power_state() -> None:
        """No power/state for power_state_timeout_s: limit commands by the nominal pack voltage (Table 4)
        rather than a bus voltage that may no longer hold (io/power is not read: 100 Hz for a 10 Hz need)."""
        ps = st["power_state_ns"]
        if ps is not None and ctx.clock.now_ns() - ps > int(cfg.power_state_timeout_s * NS) \
                and st["bus_v"] != cfg.nominal_bus_v:
            st["bus_v"] = cfg.nominal_bus_v
            ctx.event("power_state_stale", f"no power/state for {cfg.power_state_timeout_s:g} s: limiting commands "
                      f"by the nominal {cfg.nominal_bus_v:g} V", level="warning")

    def check_wheels() -> None:
        """No wheel sample for wheel_timeout_s: command zero (the io_bridge watchdog does too)."""
        if st["wheel_ns"] is None or st["mode"] == "stale" and st["reason"].startswith("no io/wheels"):
            return
        age = ctx.clock.now_ns() - st["wheel_ns"]
        if age > wheel_timeout:
            cmd_pub.put(MotorCommand(stamp=0, seq=0, left_v=0.0, right_v=0.0, enable=False))
            last = st["last_wheels"]
            ctrl.hold(ctrl.last.left_est, ctrl.last.right_est, estimated=True)  # zero applied from now on
            set_mode("stale", f"no io/wheels for {age / 1e6:.0f} ms")
            if last is not None:
                publish_state(last)

    def on_enu(msg: EnuPosition, _key: str) -> None:
        if not msg.valid:
            ctx.counters["gps_invalid"] += 1
            return
        if st["gps_stamp"] is not None and msg.stamp <= st["gps_stamp"]:
            ctx.counters["gps_stale_rejected"] += 1
            return
        st["gps_stamp"] = msg.stamp
        st["gps_ns"] = ctx.clock.now_ns()
        pending_fixes.append((msg.stamp, msg.e_m, msg.n_m))
        del pending_fixes[:-MAX_PENDING_FIXES]

    def apply_fixes(before_ns: int) -> None:
        """Fixes stamped before this wheel sample, in stamp order: the same fixes at the same step
        whatever the order Zenoh's threads delivered them in (a lockstep run stays repeatable)."""
        while pending_fixes and pending_fixes[0][0] < before_ns:
            _t, e, n = pending_fixes.pop(0)
            ctrl.on_position(e, n)

    def on_heading(msg: Heading, _key: str) -> None:
        if not msg.valid:
            return
        if not st["heading_known"]:
            # odometry heading (eq. 54) is relative: the INS yaw anchors it at start and after a restart
            st["heading_known"] = True
            ctrl.odo.theta = msg.yaw_rad
            ctx.event("heading", f"heading initialised from the MIDG yaw: {msg.yaw_rad:.3f} rad")
        ctrl.on_heading(msg.yaw_rad)

    def save_progress() -> None:
        tr, odo = ctrl.tracker, ctrl.odo
        progressmod.save(cfg.state_dir, progressmod.Progress(
            mission=mission_id, s_ref=tr.s_ref, s_robot=tr.s_robot, x=odo.x, y=odo.y, theta=odo.theta,
            distance=odo.distance, done=tr.done, stamp=ctx.clock.now_ns()))

    def on_power_state(msg: PowerState, _key: str) -> None:
        st["power_state_ns"] = ctx.clock.now_ns()
        st["bus_v"] = msg.bus_v

    intake = missionmod.MissionIntake(cfg.max_lead_m, lambda: ctrl.mission)  # prepares off the control loop
    announced = {"msg": ctrl.mission.to_message()}

    def on_mission(sample) -> None:
        intake.submit(sample.payload.to_bytes(), str(sample.encoding))  # O(1): decoded on the intake's thread

    def adopt_mission() -> None:
        for why in intake.take_errors():
            ctx.counters["missions_rejected"] += 1
            ctx.event("mission_rejected", why, level="warning")
        ready = intake.take()
        if ready is not None:  # swapped in whole: the tracker was built on the intake's thread
            ctrl.mission, ctrl.tracker, announced["msg"] = ready.mission, ready.tracker, ready.message
            ctx.counters["missions"] += 1
            ctx.event("mission", f"new mission {ready.mission.name!r}: {len(ready.mission.waypoints)} points, "
                                 f"{ready.mission.speed_m_s} m/s")

    # Handlers run inline in Zenoh's receiving thread: the motor command leaves without waking the service
    # loop (one thread hand-over less per 10 ms step, the lockstep simulator's critical path). One lock
    # serialises every handler and timer, so the control logic still sees one event at a time.
    lock = threading.Lock()

    def serialized(fn):
        def call(*args):
            with lock:
                return fn(*args)
        return call

    ctx.subscribe(keys.WHEELS, serialized(on_wheels), inline=True)
    ctx.subscribe(keys.GPS_ENU, serialized(on_enu), inline=True)
    ctx.subscribe(keys.GPS_HEADING, serialized(on_heading), inline=True)
    ctx.subscribe(keys.POWER_STATE, serialized(on_power_state), inline=True)
    mission_sub = ctx.session.declare_subscriber(  # raw, others' only: our own announcements never come back
        keys.MISSION.key(ctx.robot), on_mission, allowed_origin=zenoh.Locality.REMOTE)
    ctx.on_close(mission_sub.undeclare)
    ctx.every(0.05, serialized(adopt_mission))
    ctx.on_close(intake.close)
    ctx.every(cfg.wheel_timeout_s / 2.0, serialized(check_wheels))
    ctx.every(cfg.power_state_timeout_s / 2.0, serialized(check_power_state))
    if cfg.state_dir is not None:
        mission_id = progressmod.mission_id(active)
        ctx.every(cfg.progress_period_s, serialized(save_progress), sim_time=False)
        ctx.on_close(serialized(save_progress))
    def announce() -> None:  # a shallow copy (the waypoints are shared): our own stamp and seq on each
        mission_pub.put(announced["msg"].model_copy(update={"stamp": 0, "seq": 0}))

    ctx.every(cfg.mission_period_s, announce, sim_time=False)
    announce()
    set_mode("idle", st["reason"])
    gc.collect()
    gc.freeze()  # start-up objects (gains, mission, numpy) need no more GC passes: shorter pauses at 100 Hz
    ctx.log.info("controller %s on the %s motor, mission %r (%d points, %.2f m/s, %.1f m)", cfg.controller,
                 cfg.motor, active.name, len(active.waypoints), active.speed_m_s, ctrl.tracker.length)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", choices=["gpc", "pi-cc", "pid-zn"], help="wheel speed controller")
    p.add_argument("--mission", metavar="FILE", help="mission JSON (ENU or lat/lon waypoints)")
    p.add_argument("--no-kf", action="store_true", help="control on the raw encoder speed (no Kalman filter)")
    p.add_argument("--state-dir", help="where mission progress is kept across restarts")


def apply_arguments(section: MotionSection, args: argparse.Namespace) -> MotionSection:
    data = section.model_dump()
    if args.controller:
        data["controller"] = args.controller
    if args.mission:
        data["mission"] = args.mission
    if args.no_kf:
        data["kalman"]["enabled"] = False
    if args.state_dir:
        data["state_dir"] = args.state_dir
    return MotionSection.model_validate(data)


SERVICE = ServiceDef(name="motion", main=main, config_model=MotionSection, add_arguments=add_arguments,
                     apply_arguments=apply_arguments,
                     description="GPC + Kalman filter wheel control under IOSFL path following")
