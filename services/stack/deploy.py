"""Render the systemd units that run the stack on the robot (deploy/).

One unit per service (``hpr-<service>.service``) and ``hpr.target`` grouping the robot's
services. Units run as a dedicated user in the ``dialout`` group (serial ports), restart on
failure, and are hardened (read-only system, no new privileges, private /tmp, …). The power
manager gets ``StateDirectory=hpr`` so its state of charge survives restarts and reboots.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

# Robot services, in start order (the drivers first: the others wait for their data).
ROBOT_SERVICES = ("gps", "io_bridge", "motion", "power_manager", "collapse_detector", "recorder")
DESCRIPTIONS = {
    "gps": "MIDG II INS/GPS driver (gps/fix, gps/enu, gps/heading)",
    "io_bridge": "Arduino Mega link: encoders, power sensors, relays, H-bridges",
    "motion": "IOSFL path following over GPC + Kalman filter wheel control",
    "power_manager": "source configuration, state of charge, lifetime, backup switch-over",
    "collapse_detector": "battery terminal-voltage collapse detection (FFT + ANN)",
    "recorder": "record every bus message to MCAP",
    "sim": "hardware simulator (bench hosts only)",
}
DEVICE_SERVICES = {"gps": "hpr-midg", "io_bridge": "hpr-arduino"}  # udev symlinks (deploy/99-hpr.rules)


@dataclass(frozen=True)
class Install:
    venv: Path                     # the virtualenv holding the `hpr` entry point
    config: Path = Path("/etc/hpr/robot.toml")
    zenoh_config: Path | None = None
    user: str = "hpr"
    group: str = "hpr"
    record_dir: Path = Path("/var/lib/hpr/recordings")

    @property
    def hpr(self) -> Path:
        return self.venv / "bin" / "hpr"


def unit(service: str, inst: Install) -> str:
    args = [str(inst.hpr), "run", service, "--config", str(inst.config)]
    if inst.zenoh_config:
        args += ["--zenoh-config", str(inst.zenoh_config)]
    extra: list[str] = []
    after = ["network-online.target"]
    if service == "power_manager":
        args += ["--state-dir", "/var/lib/hpr"]
        extra.append("StateDirectory=hpr")
    if service == "recorder":
        # hourly files named by robot and start time (the recorder never overwrites a file)
        args += ["--out", str(inst.record_dir / "{robot}-{utc}.mcap"), "--split-duration", "3600"]
        extra.append("StateDirectory=hpr hpr/recordings")
    if service in DEVICE_SERVICES:
        dev = f"dev-{DEVICE_SERVICES[service]}.device"
        after.append(dev)
        extra.append(f"# {dev} exists through TAG+=\"systemd\" in deploy/99-hpr.rules; the service reopens")
        extra.append("# the port itself after an unplug, so it does not bind to (stop with) the device unit.")
    lines = [
        "[Unit]",
        f"Description=hpr {service}: {DESCRIPTIONS[service]}",
        "Documentation=file:///usr/share/doc/hpr/README.md",
        f"After={' '.join(after)}",
        "Wants=network-online.target",
        "PartOf=hpr.target",
        "StartLimitIntervalSec=60",
        "StartLimitBurst=10",
        "",
        "[Service]",
        "Type=simple",
        f"ExecStart={' '.join(args)}",
        "Restart=on-failure",
        "RestartSec=1",
        "TimeoutStopSec=5",
        "KillMode=mixed",
        f"User={inst.user}",
        f"Group={inst.group}",
        "SupplementaryGroups=dialout",
        "Environment=PYTHONUNBUFFERED=1",
        *extra,
        "# Hardening",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "ProtectHome=read-only",
        "PrivateTmp=yes",
        "ProtectKernelTunables=yes",
        "ProtectKernelModules=yes",
        "ProtectControlGroups=yes",
        "RestrictSUIDSGID=yes",
        "LockPersonality=yes",
        "RestrictRealtime=no",
        "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK",
        "CapabilityBoundingSet=",
        "",
        "[Install]",
        "WantedBy=hpr.target",
        "",
    ]
    return "\n".join(lines)


def target() -> str:
    wants = " ".join(f"hpr-{s}.service" for s in ROBOT_SERVICES)
    return "\n".join([
        "[Unit]",
        "Description=hpr: the hybrid-power robot stack",
        f"Wants={wants}",
        "After=network-online.target",
        "",
        "[Install]",
        "WantedBy=multi-user.target",
        "",
    ])


def sysusers(inst: Install) -> str:
    return f"u {inst.user} - \"hpr robot stack\" /var/lib/hpr\nm {inst.user} dialout\n"


def render(inst: Install, services: tuple[str, ...] = ROBOT_SERVICES) -> dict[str, str]:
    """File name → content for every unit, the target and the sysusers.d entry."""
    files = {f"hpr-{s}.service": unit(s, inst) for s in services}
    files["hpr.target"] = target()
    files["hpr.sysusers.conf"] = sysusers(inst)
    return files


def install(prefix: Path, inst: Install, services: tuple[str, ...] = ROBOT_SERVICES) -> list[Path]:
    prefix.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in render(inst, services).items():
        path = prefix / name
        path.write_text(text)
        written.append(path)
    return written
