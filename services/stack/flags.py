"""Validation of the `hpr up` flags before anything starts: one-line errors naming the flag.

The services validate their own sections again; checking here means a bad number never starts
half a stack (and never reaches a child as a restart loop).
"""

from __future__ import annotations

import math

from common.config import ConfigError, parse_initial_soc
from common.keys import check_id
from services.sim.faults import MAX_TIME_S, parse_fault

MAX_SPEED = 1000.0  # real-time factor bound of the [sim] section (services/sim/config.py)


def check_positive_time(flag: str, value: float | None) -> None:
    """A mission or wall time: finite, > 0 and at most :data:`services.sim.faults.MAX_TIME_S`."""
    if value is not None and not (math.isfinite(value) and 0.0 < value <= MAX_TIME_S):
        raise ValueError(f"{flag} {value:g}: must be a time in (0, {MAX_TIME_S:g}] s")


def check_up_flags(*, duration_s: float | None, wall_timeout_s: float | None, speed: str, initial_soc: list[str],
                   faults: list[str], robot: str, seed: int) -> None:
    """Raise ValueError (one line) for the first bad `hpr up` flag."""
    check_positive_time("--duration", duration_s)
    check_positive_time("--wall-timeout", wall_timeout_s)
    if speed != "max":
        try:
            factor = float(speed)
        except ValueError:
            raise ValueError(f"--speed {speed!r}: 'max' or a real-time factor") from None
        if not 0.0 < factor <= MAX_SPEED:  # NaN fails too
            raise ValueError(f"--speed {speed!r}: a real-time factor must be in (0, {MAX_SPEED:g}]")
    for item in initial_soc:
        try:
            parse_initial_soc(item)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
    for spec in faults:
        parse_fault(spec)
    check_id(robot, "--robot")
    if seed < 0:  # numpy's default_rng (the simulator's noise) takes any non-negative integer
        raise ValueError(f"--seed {seed}: must be ≥ 0")
