"""A tiny service for exercising the runner: answers every wheel sample with a motor command.

Run: python -m tests.example_service --rendezvous tcp/127.0.0.1:PORT [--robot ID]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from common import config as cfgmod
from common import keys
from common.messages import MotorCommand, WheelSpeeds
from common.runner import ServiceContext, ServiceDef, ServiceError, fail, run


def main(ctx: ServiceContext) -> None:
    if ctx.config is not None and ctx.config.device:
        raise ServiceError(f"device {ctx.config.device}: no such device")
    cmd = ctx.publisher(keys.MOTOR_CMD)

    def on_wheels(msg: WheelSpeeds, _key: str) -> None:
        ctx.counters["wheels"] += 1
        cmd.put(MotorCommand(stamp=msg.stamp, seq=0, left_v=msg.left_rad_s / 10, right_v=msg.right_rad_s / 10,
                             answers_seq=msg.seq, answers_step=msg.step))

    ctx.subscribe(keys.WHEELS, on_wheels)


class ExampleConfig(cfgmod.StrictModel):
    device: str = ""


SERVICE = ServiceDef(name="example", main=main, config_model=ExampleConfig,
                     description="echo wheel speeds as motor commands", reads=(keys.WHEELS,), writes=(keys.MOTOR_CMD,))


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--rendezvous", required=True)
    p.add_argument("--robot", default="t1")
    p.add_argument("--config")
    p.add_argument("--name", default=SERVICE.name, help="service name (one instance per name and robot)")
    a = p.parse_args()
    try:
        cfg = cfgmod.load(a.config, [f'bus.rendezvous="{a.rendezvous}"', f'robot.id="{a.robot}"'])
        sys.exit(run(dataclasses.replace(SERVICE, name=a.name), cfg))
    except (cfgmod.ConfigError, ServiceError) as exc:
        sys.exit(fail("example", exc))
