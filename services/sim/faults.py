"""Injectable faults with start times (and optional durations), parsed from config or the CLI.

Spec string (``--fault`` / ``[sim] faults = [...]``)::

    <kind>:start=<s>[,duration=<s>][,<param>=<value>...]

Kinds and their parameters:

=====================  ========================================================================
``pack_fade``          ``pack`` (battery1|battery2), ``factor`` (remaining capacity fraction, 0.8)
``pack_resistance``    ``pack``, ``factor`` (series/transient resistance multiplier, 2.0)
``sensor_bias``        ``channel`` (see sensors.CHANNELS; not the encoders), ``value`` (V at the ADC
                       pin; rad for yaw; m on both E and N for gps)
``sensor_noise``       ``channel``, ``sigma`` (same units)
``sensor_dropout``     ``channel`` (ADC channels read 0 counts; gps: no fix; yaw: invalid;
                       encoder_left/right: no counts)
``gps_outage``         (none): no fix, fix type 0, ``valid`` false
``stuck_relay``        ``relay`` (battery1|battery2|supercap|fuel_cell), ``state`` (open|closed)
``encoder_failure``    ``wheel`` (left|right): counts stay at 0
``fc_h2_out``          (none): the hydrogen supply is lost, the stack shuts down
``motor_driver``       ``wheel`` (left|right): the H-bridge output is disabled (armature open)
=====================  ========================================================================

``start`` defaults to 0 s (the run's first step). A fault is active on [start, start + duration);
without a duration it lasts until the run ends. Pack capacity fade and hydrogen loss are
irreversible (they act once at start). :func:`describe` says a fault in words, :func:`blocks_mission`
which ones leave the mission unable to finish; docs/faults.md has an example of each kind.

Every number is bounded by what the sensor or the mission can physically show (:func:`value_range`):
``start`` and ``duration`` within :data:`MAX_TIME_S`; an ADC-channel bias within ±V_ref and its σ
within V_ref (beyond, the 10-bit reading only saturates); a yaw bias within ±π and σ ≤ π; a GPS
bias and σ within :data:`MAX_GPS_ERROR_M`. A value outside is a one-line :class:`FaultError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.geodesy import ENU_EXTENT_M
from services.sim.sensors import ADC_CHANNELS, ADC_VREF, CHANNELS

RELAYS = ("battery1", "battery2", "supercap", "fuel_cell")
PACKS = ("battery1", "battery2")
WHEELS = ("left", "right")

_PARAMS: dict[str, dict[str, object]] = {
    # kind: {param: default or a tuple of allowed values (first is the default, None = required)}
    "pack_fade": {"pack": PACKS, "factor": 0.8},
    "pack_resistance": {"pack": PACKS, "factor": 2.0},
    "sensor_bias": {"channel": (None, *CHANNELS), "value": None},
    "sensor_noise": {"channel": (None, *CHANNELS), "sigma": None},
    "sensor_dropout": {"channel": (None, *CHANNELS)},
    "gps_outage": {},
    "stuck_relay": {"relay": (None, *RELAYS), "state": ("open", "closed")},
    "encoder_failure": {"wheel": (None, *WHEELS)},
    "fc_h2_out": {},
    "motor_driver": {"wheel": (None, *WHEELS)},
}
KINDS = tuple(_PARAMS)

# A fault may start at most a year of mission time in, and last at most as long (or forever: no
# duration): far beyond any pack's endurance (hours, thesis §5.2), finite so times stay exact.
MAX_TIME_S = 365.0 * 24 * 3600
# GPS error bound: the extent of the local tangent plane the ENU positions are computed in
# (common/geodesy.py, eq. 73) — beyond any receiver fault that still reports a fix.
MAX_GPS_ERROR_M = ENU_EXTENT_M


def value_range(channel: str) -> tuple[float, float, str]:
    """(bias bound, σ bound, unit) of ``channel``: ±bias and [0, σ]."""
    if channel in ADC_CHANNELS:
        return ADC_VREF, ADC_VREF, "V at the ADC pin (V_ref 5 V)"
    if channel == "yaw":
        return math.pi, math.pi, "rad"
    if channel == "gps":
        return MAX_GPS_ERROR_M, MAX_GPS_ERROR_M, "m"
    raise KeyError(channel)


class FaultError(ValueError):
    """A malformed fault spec (one-line message naming the spec and the field)."""


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    duration_s: float = math.inf
    params: dict[str, object] = field(default_factory=dict)

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s

    @property
    def permanent(self) -> bool:
        """No duration: active until the run ends."""
        return math.isinf(self.duration_s)

    def __str__(self) -> str:
        extra = "".join(f",{k}={v}" for k, v in self.params.items())
        dur = "" if math.isinf(self.duration_s) else f",duration={self.duration_s:g}"
        return f"{self.kind}:start={self.start_s:g}{dur}{extra}"


def parse_fault(spec: str) -> Fault:
    """Parse ``kind:start=…,duration=…,param=…`` (see the module docstring)."""
    kind, _, rest = spec.strip().partition(":")
    if kind not in _PARAMS:
        raise FaultError(f"fault {spec!r}: unknown kind {kind!r} (one of {', '.join(KINDS)})")
    values: dict[str, str] = {}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        name, eq, value = item.partition("=")
        if not eq:
            raise FaultError(f"fault {spec!r}: {item!r} is not name=value")
        values[name.strip()] = value.strip()
    start = _number(spec, "start", values.pop("start", "0"))
    duration = _number(spec, "duration", values.pop("duration", "inf"))
    if not 0.0 <= start <= MAX_TIME_S:
        raise FaultError(f"fault {spec!r}: start={start:g} s must be in [0, {MAX_TIME_S:g}] s")
    if not (0.0 < duration <= MAX_TIME_S or duration == math.inf):
        raise FaultError(f"fault {spec!r}: duration={duration:g} s must be in (0, {MAX_TIME_S:g}] s (omit: forever)")
    params: dict[str, object] = {}
    allowed = _PARAMS[kind]
    for name in values:
        if name not in allowed:
            raise FaultError(f"fault {spec!r}: unknown parameter {name!r} for {kind} "
                             f"(allowed: start, duration{''.join(', ' + a for a in allowed)})")
    for name, rule in allowed.items():
        raw = values.get(name)
        if isinstance(rule, tuple):
            choices = [c for c in rule if c is not None]
            if raw is None:
                if rule[0] is None:
                    raise FaultError(f"fault {spec!r}: {name} is required (one of {', '.join(choices)})")
                raw = rule[0]
            if raw not in choices:
                raise FaultError(f"fault {spec!r}: {name}={raw!r} (one of {', '.join(choices)})")
            params[name] = raw
        else:
            if raw is None:
                if rule is None:
                    raise FaultError(f"fault {spec!r}: {name} is required")
                params[name] = rule
            else:
                params[name] = _number(spec, name, raw)
    if kind in ("sensor_bias", "sensor_noise") and str(params["channel"]).startswith("encoder_"):
        raise FaultError(f"fault {spec!r}: encoders count pulses: only sensor_dropout or encoder_failure apply")
    if kind in ("sensor_bias", "sensor_noise"):
        bias_max, sigma_max, unit = value_range(str(params["channel"]))
        if kind == "sensor_bias" and not -bias_max <= float(params["value"]) <= bias_max:
            raise FaultError(f"fault {spec!r}: value={params['value']:g} must be within ±{bias_max:g} {unit}")
        if kind == "sensor_noise" and not 0.0 <= float(params["sigma"]) <= sigma_max:
            raise FaultError(f"fault {spec!r}: sigma={params['sigma']:g} must be in [0, {sigma_max:g}] {unit}")
    if kind in ("pack_fade", "pack_resistance") and not (0.0 < float(params["factor"]) <= 100.0):
        raise FaultError(f"fault {spec!r}: factor must be in (0, 100]")
    if kind == "pack_fade" and float(params["factor"]) > 1.0:
        raise FaultError(f"fault {spec!r}: a capacity fade factor must be ≤ 1")
    return Fault(kind, start, duration, params)


def _number(spec: str, name: str, raw: str) -> float:
    try:
        value = float(raw)
    except ValueError:
        raise FaultError(f"fault {spec!r}: {name}={raw!r} is not a number") from None
    if math.isnan(value):
        raise FaultError(f"fault {spec!r}: {name} is NaN")
    if math.isinf(value) and name != "duration":
        raise FaultError(f"fault {spec!r}: {name} is infinite")
    return value


# What each kind does, in words (the run summary's "what happened", `hpr up`'s warnings).
WHAT = {
    "pack_fade": "{pack}'s capacity faded to {factor:g} of its own",
    "pack_resistance": "{pack}'s internal resistance ×{factor:g}",
    "sensor_bias": "the {channel} reading offset by {value:g}",
    "sensor_noise": "noise of σ {sigma:g} on the {channel} reading",
    "sensor_dropout": "the {channel} reading lost",
    "gps_outage": "GPS outage (no fix)",
    "stuck_relay": "the {relay} relay stuck {state}",
    "encoder_failure": "the {wheel} wheel's encoder counts nothing",
    "fc_h2_out": "the fuel cell's hydrogen supply ran out (the stack shuts down)",
    "motor_driver": "the {wheel} H-bridge's output disabled",
}
ONCE = ("pack_fade", "fc_h2_out")  # act once at start, for good (the duration does not undo them)


def describe(f: Fault, *, start: bool = True) -> str:
    """``gps_outage from 0 s until the run ends: GPS outage (no fix)``: one fault in words (``start=False``:
    without its start, for a line that already begins with it)."""
    what = WHAT[f.kind].format(**f.params)
    if f.kind in ("sensor_bias", "sensor_noise"):
        what += f" {value_range(str(f.params['channel']))[2]}"
    if f.kind in ONCE:
        return f"{f.kind}{f' at {f.start_s:g} s' if start else ''}: {what}, for good"
    begin = f"from {f.start_s:g} s " if start else ""
    span = (f"{begin}until the run ends" if f.permanent
            else f"{begin}{'to' if start else 'until'} {f.end_s:g} s ({f.duration_s:g} s)")
    return f"{f.kind} {span}: {what}"


def blocks_mission(f: Fault) -> str | None:
    """Why ``f`` keeps the robot from finishing any mission (None when it does not): a GPS fix lost until
    the run ends. Motion holds the wheels without one (services/motion/supervisor.py, "waiting for
    gps/enu"); other faults slow or bend the drive, and a run that stops progressing ends on its own
    (services/stack/summary.py, STALL_S)."""
    if f.permanent and (f.kind == "gps_outage" or (f.kind == "sensor_dropout" and f.params.get("channel") == "gps")):
        return "motion drives only with a GPS fix"
    return None
