"""`hpr up`: the whole stack on one host (with the simulator) or on the robot.

Every service runs as its own process (``hpr run <service>``) over the loopback Zenoh network,
supervised (a crashed service is restarted with back-off). This process joins the same network
as a monitor: it shows a progress line, ends the run when the mission is done or the duration
has passed, stops every child and prints the summary.

Access control is on in both modes (docs/security.md). On the robot every process loads the
robot's Zenoh config (``[bus] zenoh_config``) with its own provisioned identity. With the simulator
this process makes throwaway credentials in the run folder, and its own session — the operator —
is the router that holds the rendezvous: services link to each other over mutual TLS, while a plain
client or peer at the rendezvous sees all traffic and changes nothing. Before anything starts, a
stack already live for the same robot id at the rendezvous is a one-line refusal.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common import bus as busmod
from common import config as cfgmod
from common import keys, security
from common import messages as m
from common.cli import service_names
from common.clock import seconds
from common.runner import ServiceError
from services.stack.summary import MissionSummary, format_text
from services.stack.supervisor import ChildSpec, Supervisor

SIM_SERVICES = ("power_manager", "collapse_detector", "motion", "sim")
DEVICE_SERVICES = ("gps", "io_bridge")
ROBOT_SERVICES = ("gps", "io_bridge", "power_manager", "collapse_detector", "motion")
START_TIMEOUT_S = 60.0  # imports (torch) and Zenoh start-up take a few seconds per service
# A running stack's services are linked to the rendezvous holder within milliseconds of its tokens
# reaching it; 2 s covers a loaded host (measured: first token seen after 20–300 ms on 2 busy cores).
STACK_CHECK_S = 2.0
VIEWER_ZENOH = "zenoh-viewer.json5"  # the viewer's config under --sim: a TLS client of the router


@dataclass
class UpOptions:
    sim: bool = True
    sources: str = "battery+sc+fc"
    mission: str | None = None
    controller: str = "gpc"
    duration_s: float | None = None
    speed: str = "max"
    devices: str | None = None
    record: str | None = None
    view: int | None = None  # Foxglove WebSocket port of the viewer (None: no viewer)
    faults: list[str] = field(default_factory=list)
    initial_soc: list[str] = field(default_factory=list)
    config: str | None = None
    robot: str = "r1"
    rendezvous: str = field(default_factory=lambda: os.environ.get("HPR_RENDEZVOUS") or busmod.DEFAULT_RENDEZVOUS)
    seed: int = 1
    json: bool = False
    wall_timeout_s: float | None = None
    run_dir: Path | None = None
    progress: bool = True
    extra: dict[str, list[str]] = field(default_factory=dict)  # service → extra CLI args


def hpr_argv(service: str) -> list[str]:
    return [sys.executable, "-m", "common.cli", "run", service]


def child_specs(o: UpOptions, run_dir: Path, zenoh_config: Path | None = None) -> list[ChildSpec]:
    common_args = ["--robot", o.robot, "--rendezvous", o.rendezvous]
    if o.config:
        common_args += ["--config", o.config]
    if zenoh_config is not None:
        common_args += ["--zenoh-config", str(zenoh_config)]
    clock = ["--clock", "sim"] if o.sim else []
    specs: list[ChildSpec] = []
    names = list(SIM_SERVICES if o.sim else ROBOT_SERVICES)
    if o.sim and o.devices == "emulated":
        names = ["gps", "io_bridge", *names]
    if o.record:
        names.insert(0, "recorder")
    if o.view is not None:
        names.append("viewer")
    missing = [n for n in names if n not in service_names()]
    if missing:
        raise ServiceError(f"service(s) not available in this install: {', '.join(missing)}")
    for name in names:
        args = hpr_argv(name) + common_args
        if name != "sim":
            args += clock
        if name == "sim":
            args += ["--speed", o.speed, "--sources", o.sources, "--seed", str(o.seed), "--state-dir",
                     str(run_dir / "state")]
            for f in o.faults:
                args += ["--fault", f]
            for s in o.initial_soc:
                args += ["--initial-soc", s]
            if o.devices == "emulated":
                args += ["--devices", "emulated", "--device-dir", str(run_dir / "dev")]
        elif name == "motion":
            args += ["--controller", o.controller, "--state-dir", str(run_dir / "state")]
            if o.mission:
                args += ["--mission", o.mission]
        elif name == "power_manager":
            args += ["--sources", o.sources, "--state-dir", str(run_dir / "state")]
            # the simulator's packs start full unless told otherwise: the power manager starts from the same
            for s in (["battery1=1.0", "battery2=1.0"] if o.sim else []) + o.initial_soc:
                args += ["--initial-soc", s]
        elif name == "collapse_detector":
            for s in o.initial_soc:  # the CT baseline counts from the active pack's initial SOC
                if s.startswith("battery1="):
                    args += ["--set", f"collapse_detector.initial_soc={s.split('=', 1)[1]}"]
        elif name == "recorder":
            args += ["--out", o.record]
        elif name == "viewer":
            args += ["--port", str(o.view)]
            viewer_conf = run_dir / VIEWER_ZENOH
            if o.sim and viewer_conf.is_file():  # a client of hpr up's router: the router fans out to it,
                args[args.index("--zenoh-config") + 1] = str(viewer_conf)  # not every publisher
        elif name in DEVICE_SERVICES and o.devices == "emulated":
            args += ["--port", str(run_dir / "dev" / ("midg" if name == "gps" else "arduino"))]
            if name == "io_bridge":  # the emulated board counts simulated time: stamps and steps from it
                args += ["--set", "io_bridge.sim_steps=true"]
        args += o.extra.get(name, [])
        specs.append(ChildSpec(name=name, argv=args))
    return specs


class Monitor:
    """Listens to the stack's outputs and folds them into a :class:`MissionSummary`."""

    def __init__(self, session, robot: str) -> None:
        self.summary = MissionSummary()
        self.lock = threading.Lock()
        self.sim_ns = 0
        self.first_clock_wall: float | None = None
        self.first_clock_ns = 0
        self.done = threading.Event()
        self.bus = busmod.Bus(session, robot)

        def guarded(fn):
            def call(msg, _key):
                with self.lock:
                    fn(msg)
            return call

        s = self.summary
        self.bus.subscribe(keys.MOTION_STATE, guarded(self._on_motion))
        self.bus.subscribe(keys.POWER_STATE, guarded(s.on_power_state))
        self.bus.subscribe(keys.COLLAPSE, guarded(s.on_collapse))
        self.bus.subscribe(keys.POWER_EVENTS, guarded(s.on_event))
        self.bus.subscribe(keys.SIM_CLOCK, guarded(self._on_clock))

    def _on_motion(self, st: m.MotionState) -> None:
        self.summary.on_motion(st)
        if st.goal_reached:
            self.done.set()

    def _on_clock(self, c: m.Clock) -> None:
        if self.first_clock_wall is None:
            self.first_clock_wall = time.monotonic()
            self.first_clock_ns = c.stamp
        self.sim_ns = c.stamp

    def sim_time_s(self) -> float:
        return seconds(self.sim_ns - self.first_clock_ns) if self.first_clock_wall is not None else 0.0

    def real_time_factor(self) -> float:
        if self.first_clock_wall is None:
            return 0.0
        wall = time.monotonic() - self.first_clock_wall
        return self.sim_time_s() / wall if wall > 0 else 0.0

    def progress_line(self) -> str:
        with self.lock:
            soc = " ".join(f"{k} {v * 100:5.1f}%" for k, v in self.summary.soc.items() if v is not None)
            return (f"t {self.sim_time_s():8.1f} s | SOC {soc or '–'} | distance {self.summary.distance_m:7.1f} m"
                    f" | x{self.real_time_factor():5.1f}")

    def close(self) -> None:
        self.bus.close()


def refuse_second_stack(robot: str, rendezvous: str, timeout_s: float = STACK_CHECK_S) -> None:
    """ServiceError if services of ``robot`` are already live at ``rendezvous`` (seen as any observer)."""
    probe = busmod.observer_session(rendezvous)
    if probe is None:  # nobody listens there: no stack on this rendezvous
        return
    try:
        live = busmod.live_tokens(probe, keys.health_pattern(robot), timeout_s)
    finally:
        probe.close()
    if live:
        names = ", ".join(k.rsplit("/", 1)[-1] for k in live)
        raise ServiceError(f"robot {robot} already has a running stack at {rendezvous} ({names} live); "
                           "stop it first or use another --robot")


def _free_port() -> int:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


def sim_bus(run_dir: Path, rendezvous: str) -> tuple[Path, Path]:
    """Throwaway credentials and Zenoh configs for one simulated run: (services' config, operator router's)."""
    if not rendezvous.startswith("tcp/"):
        raise ServiceError(f"rendezvous {rendezvous}: with --sim it is the observers' plain tcp/HOST:PORT endpoint")
    creds = run_dir / "credentials"
    security.provision(creds, days=security.CERT_DAYS_THROWAWAY)
    secure = f"tls/127.0.0.1:{_free_port()}"
    note = f"hpr up --sim: services link over mutual TLS at {secure}; observers connect to {rendezvous}"
    services = security.write_config(run_dir / "zenoh.json5", security.secure_config(
        creds, [secure, "tls/127.0.0.1:0"], [secure]), note)
    # the router also connects to the rendezvous: if an observer bound it first, the router links to it
    # (read-only, as any anonymous link) instead of leaving it alone with an empty bus
    router = security.write_config(run_dir / "zenoh-router.json5", security.secure_config(
        creds, [secure], [rendezvous], observer=rendezvous, mode="router"), note)
    security.write_config(run_dir / VIEWER_ZENOH, security.secure_config(creds, [], [secure], mode="client"), note)
    return services, router


def up(o: UpOptions) -> dict:
    """Run the stack until the mission ends; returns the summary dict."""
    refuse_second_stack(o.robot, o.rendezvous)
    run_dir = o.run_dir or Path(tempfile.mkdtemp(prefix="hpr-up-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    if o.sim:
        zconf, own_conf = sim_bus(run_dir, o.rendezvous)
    else:  # the robot: its own secure config, with the identities provisioned on it
        zconf = cfgmod.load(o.config).bus.zenoh_config
        if zconf is None:
            raise ServiceError(f"{o.config or '<defaults>'}: [bus] zenoh_config is required on the robot "
                               "(the secure deploy/zenoh/robot.json5, docs/security.md)")
        own_conf = zconf
    specs = child_specs(o, run_dir, zconf)
    try:
        session = busmod.open_session(own_conf, o.rendezvous, identity=security.OPERATOR)
    except (FileNotFoundError, ValueError) as exc:
        raise ServiceError(str(exc)) from None
    monitor = Monitor(session, o.robot)
    sup = Supervisor(specs, run_dir / "logs")
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    wall_start = time.monotonic()
    last_progress = 0.0
    try:
        # everything but the simulator first; the world starts once every service listens (else the
        # first seconds of a lockstep run, faster than real time, would go unseen by the slow starters).
        # Emulated devices come last: their serial ports are the simulator's pseudo-terminals.
        late = {"sim", *(DEVICE_SERVICES if o.devices == "emulated" else ())}
        first = [s.name for s in specs if s.name not in late]
        for name in first:
            sup.start(name)
        waiting = list(first)
        deadline = time.monotonic() + START_TIMEOUT_S
        while waiting and time.monotonic() < deadline and not stop.is_set():
            sup.poll()
            waiting = [n for n in waiting if not busmod.wait_for_liveliness(
                session, keys.health_token(o.robot, n), 0.05)]
        if waiting:
            print(f"hpr up: {', '.join(waiting)} not up after {START_TIMEOUT_S:.0f} s; starting anyway "
                  f"(logs in {run_dir / 'logs'})", file=sys.stderr)
        for name in sorted((n for n in sup.children if n not in first), key=lambda n: n != "sim"):
            sup.start(name)  # the simulator first: it creates the emulated devices' ports
        while not stop.is_set() and not monitor.done.is_set():
            sup.poll()
            if o.duration_s is not None and monitor.sim_time_s() >= o.duration_s:
                break
            if o.wall_timeout_s is not None and time.monotonic() - wall_start > o.wall_timeout_s:
                print(f"hpr up: wall-clock timeout after {o.wall_timeout_s:.0f} s", file=sys.stderr)
                break
            now = time.monotonic()
            if o.progress and now - last_progress >= 1.0:
                last_progress = now
                end = "\r" if sys.stderr.isatty() else "\n"
                print(monitor.progress_line(), end=end, file=sys.stderr, flush=True)
            stop.wait(0.1)
        rtf = monitor.real_time_factor()
    finally:
        sup.stop_all(order=[s.name for s in reversed(specs)])
        for s, h in previous.items():
            signal.signal(s, h)
        if o.progress and sys.stderr.isatty():
            print(file=sys.stderr)
        monitor.close()
        session.close()
    with monitor.lock:
        result = monitor.summary.as_dict(real_time_factor=rtf, restarts=dict(sup.restarts))
    result["run_dir"] = str(run_dir)
    return result


def print_summary(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result))
    else:
        print(format_text(result))
