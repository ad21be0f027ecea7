"""motion service: GPC + KF wheel control under IOSFL path following (thesis Fig. 44).

Reads   io/wheels (WheelSpeeds)      → one motion/cmd per sample, first thing in the handler
        gps/enu (EnuPosition)        → position for IOSFL (stale after gps_timeout_s)
        gps/heading (Heading)        → MIDG yaw, used when [motion.iosfl] heading = "midg"
        io/power (PowerSample)       → bus voltage, the command limit ±min(V_bus, driver limit): the
                                       newest sample, taken with each wheel sample (ctx.latest)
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

import zenoh

from common import keys
from common.messages import EnuPosition, Heading, WheelSpeeds
from common.runner import ServiceContext, ServiceDef, ServiceError
from services.motion import mission as missionmod
from services.motion import progress as progressmod
from services.motion.config import MotionSection
from services.motion.controller import MotionController
from services.motion.supervisor import Notice, Output, Supervisor


def load_mission(cfg: MotionSection, _robot_config: object = None) -> missionmod.Mission:
    """The configured mission file (or the default loop), checked: the start-up check and main's load."""
    try:
        return missionmod.load(cfg.mission)
    except missionmod.MissionError as exc:
        raise ServiceError(str(exc)) from None


def main(ctx: ServiceContext) -> None:
    cfg: MotionSection = ctx.config
    active = load_mission(cfg)
    ctrl = MotionController(cfg, active)
    sup = Supervisor(cfg, ctrl, ctx.counters)
    cmd_pub = ctx.publisher(keys.MOTOR_CMD)
    state_pub = ctx.publisher(keys.MOTION_STATE)
    mission_pub = ctx.publisher(keys.MISSION)

    def notify(notices: list[Notice]) -> None:
        for n in notices:
            ctx.event(n.kind, n.text, level=n.level)
        ctx.state, ctx.message = sup.health()

    def publish(out: Output) -> None:
        if out.command is not None:
            cmd_pub.put(out.command)  # first: the lockstep simulator waits for it
        notify(out.notices)
        if out.state is not None:
            state_pub.put(out.state)

    power = ctx.latest(keys.POWER)  # the bus voltage, at the wheels' pace: no wake-up per io/power sample

    def on_wheels(msg: WheelSpeeds, _key: str) -> None:
        now = ctx.clock.now_ns()
        sample = power.take()
        if sample is not None:
            sup.on_power(sample, now)
        publish(sup.on_wheels(msg, now))

    def on_enu(msg: EnuPosition, _key: str) -> None:
        sup.on_enu(msg, ctx.clock.now_ns())

    def on_heading(msg: Heading, _key: str) -> None:
        notify(sup.on_heading(msg))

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
            announced["msg"] = ready.message
            notify(sup.adopt_mission(ready.mission, ready.tracker))

    ctx.subscribe(keys.WHEELS, on_wheels)
    ctx.subscribe(keys.GPS_ENU, on_enu)
    ctx.subscribe(keys.GPS_HEADING, on_heading)
    mission_sub = ctx.session.declare_subscriber(  # raw, others' only: our own announcements never come back
        keys.MISSION.key(ctx.robot), on_mission, allowed_origin=zenoh.Locality.REMOTE)
    ctx.on_close(mission_sub.undeclare)
    ctx.every(0.05, adopt_mission)
    ctx.on_close(intake.close)
    ctx.every(cfg.wheel_timeout_s / 2.0, lambda: publish(sup.check_wheels(ctx.clock.now_ns())))
    ctx.every(cfg.power_timeout_s / 2.0, lambda: notify(sup.check_power(ctx.clock.now_ns())))
    if cfg.state_dir is not None:
        state_dir, mission_id = cfg.state_dir, progressmod.mission_id(active)
        restored = progressmod.load(state_dir, active)
        if restored is not None:  # a restart mid-mission: carry on where the robot is
            notify([sup.restore(restored)])

        def save_progress() -> None:
            progressmod.save(state_dir, sup.progress(mission_id, ctx.clock.now_ns()))

        ctx.every(cfg.progress_period_s, save_progress, sim_time=False)
        ctx.on_close(save_progress)

    def announce() -> None:  # a shallow copy (the waypoints are shared): our own stamp and seq on each
        mission_pub.put(announced["msg"].model_copy(update={"stamp": 0, "seq": 0}))

    ctx.every(cfg.mission_period_s, announce)  # service clock: the same steps in every lockstep run
    announce()
    notify(sup.set_mode("idle", sup.st.reason))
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
                     apply_arguments=apply_arguments, check=load_mission,
                     description="GPC + Kalman filter wheel control under IOSFL path following",
                     reads=(keys.WHEELS, keys.GPS_ENU, keys.GPS_HEADING, keys.POWER, keys.MISSION),
                     writes=(keys.MOTOR_CMD, keys.MOTION_STATE, keys.MISSION))
