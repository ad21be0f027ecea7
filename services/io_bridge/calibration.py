"""Sensor calibration: raw ADC counts ↔ volts/amps, encoder counts ↔ wheel rad/s (no I/O).

The same functions serve the host (counts → physical) and the device emulator (physical →
counts), so the simulator produces exactly what the real sensors would. Transfer functions
(docs/models.md, "Sensors" and "Power topology"):

- ADC: ATmega2560 10-bit converter, ADC = V_in · 1024 / V_ref (datasheet §26.7), V_ref = 5 V.
- LEM LA-25 NP / HXS 20-NP current sensors: V_out = 2.5 V + 0.625 V · I / I_PN (offset ±12.5 mV
  is what ``v_zero`` calibrates per channel).
- MegaMoto current sense: 0.0745 V/A (thesis Table 3), magnitude only (the sense output cannot
  tell the direction of the armature current).
- Voltage dividers: V_in = V_adc · (R_top + R_bottom) / R_bottom.
- Encoders: 1024 pulses/rev, ×4 quadrature decoding = 4096 counts/rev (thesis Table 1, ``models.robot``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import Field

from common.config import StrictModel
from models.robot import ENCODER_COUNTS_PER_REV
from services.io_bridge.protocol import N_ADC

ADC_FULL = 1024            # 10-bit ADC, ADC = V·1024/V_ref (ATmega2560 datasheet §26.7)
ADC_MAX = ADC_FULL - 1


class HallCurrent(StrictModel):
    """LEM LA-25 NP / HXS 20-NP: V_out = v_zero + v_at_ipn · I / I_PN (docs/models.md, "Sensors")."""

    kind: Literal["hall"] = "hall"
    adc: int = Field(ge=0, lt=16, description="Arduino analog input A<n>")
    i_pn: float = Field(default=20.0, gt=0.0, description="primary nominal current I_PN [A] (5, 10 or 20 by wiring)")
    v_zero: float = Field(default=2.5, ge=0.0, le=5.0, description="output at zero current [V] (2.5 V ± 12.5 mV)")
    v_at_ipn: float = Field(default=0.625, gt=0.0, le=2.5, description="output swing at I_PN [V]")
    invert: bool = Field(default=False, description="sensor mounted against the source→bus direction")

    def to_physical(self, v: float) -> float:
        i = (v - self.v_zero) * self.i_pn / self.v_at_ipn
        return -i if self.invert else i

    def to_volts(self, i: float) -> float:
        i = -i if self.invert else i
        return self.v_zero + self.v_at_ipn * i / self.i_pn


class MegaMotoSense(StrictModel):
    """MegaMoto H-bridge current sense: 0.0745 V/A (thesis Table 3), |I| only."""

    kind: Literal["megamoto"] = "megamoto"
    adc: int = Field(ge=0, lt=16)
    v_per_a: float = Field(default=0.0745, gt=0.0, description="thesis Table 3 (vendor manual: about 0.075)")

    def to_physical(self, v: float) -> float:
        return max(v, 0.0) / self.v_per_a

    def to_volts(self, i: float) -> float:
        return abs(i) * self.v_per_a


class Divider(StrictModel):
    """Resistive voltage divider: V_in = V_adc · (R_top + R_bottom) / R_bottom."""

    kind: Literal["divider"] = "divider"
    adc: int = Field(ge=0, lt=16)
    # 56 kΩ / 10 kΩ: 33 V full scale, so the fuel cell's 32 V open-circuit voltage (Table 5) fits 5 V.
    r_top: float = Field(default=56_000.0, gt=0.0, description="ohm")
    r_bottom: float = Field(default=10_000.0, gt=0.0, description="ohm")

    def to_physical(self, v: float) -> float:
        return v * (self.r_top + self.r_bottom) / self.r_bottom

    def to_volts(self, x: float) -> float:
        return x * self.r_bottom / (self.r_top + self.r_bottom)


Channel = Annotated[HallCurrent | MegaMotoSense | Divider, Field(discriminator="kind")]

# The twelve measured quantities, in the order of the PowerSample fields they feed.
CHANNEL_NAMES = ("battery1_v", "battery1_i", "battery2_v", "battery2_i", "supercap_v", "supercap_i",
                 "fuel_cell_v", "fuel_cell_i", "bus_v", "load_i", "motor_left_i", "motor_right_i")


class Channels(StrictModel):
    """One calibrated channel per measured quantity; default wiring A0…A11 in CHANNEL_NAMES order."""

    battery1_v: Channel = Divider(adc=0)
    battery1_i: Channel = HallCurrent(adc=1)
    battery2_v: Channel = Divider(adc=2)
    battery2_i: Channel = HallCurrent(adc=3)
    supercap_v: Channel = Divider(adc=4)
    # The supercap both delivers and absorbs (regenerative braking): same bipolar sensor.
    supercap_i: Channel = HallCurrent(adc=5)
    fuel_cell_v: Channel = Divider(adc=6)
    fuel_cell_i: Channel = HallCurrent(adc=7)
    bus_v: Channel = Divider(adc=8)
    load_i: Channel = HallCurrent(adc=9)
    motor_left_i: Channel = MegaMotoSense(adc=10)
    motor_right_i: Channel = MegaMotoSense(adc=11)


class Encoders(StrictModel):
    counts_per_rev: int = Field(default=ENCODER_COUNTS_PER_REV, gt=0, description="1024 P/R × 4 (thesis Table 1)")
    gear_ratio: float = Field(default=1.0, gt=0.0, description="encoder revolutions per wheel revolution")
    invert_left: bool = Field(default=False, description="left encoder counts down when the wheel drives forward")
    invert_right: bool = Field(default=False, description="right encoder counts down when the wheel drives forward")


class Calibration(StrictModel):
    adc_vref: float = Field(default=5.0, gt=0.0, le=5.5, description="ADC reference [V] (Mega 2560 at 5 V)")
    channels: Channels = Channels()
    encoders: Encoders = Encoders()


def adc_to_volts(cal: Calibration, counts: int) -> float:
    return counts * cal.adc_vref / ADC_FULL


def volts_to_adc(cal: Calibration, v: float) -> int:
    """The count a 10-bit converter reports for ``v`` at its input (clamped to 0…1023)."""
    if not math.isfinite(v):
        return 0 if v < 0 else ADC_MAX
    return min(max(round(v * ADC_FULL / cal.adc_vref), 0), ADC_MAX)


def physical_from_adc(cal: Calibration, adc: tuple[int, ...] | list[int]) -> dict[str, float]:
    """Raw counts (index = Arduino analog input) → {channel name: volts or amps}."""
    out = {}
    for name in CHANNEL_NAMES:
        ch = getattr(cal.channels, name)
        counts = adc[ch.adc] if ch.adc < len(adc) else 0
        out[name] = ch.to_physical(adc_to_volts(cal, counts))
    return out


@dataclass(frozen=True)
class CompiledChannels:
    """Every channel as ``physical = gain · counts + offset`` (CHANNEL_NAMES order), for the 100 Hz path.

    All three transfer functions are affine in the ADC voltage over 0…V_ref (the MegaMoto's
    max(V, 0) never clips a converter reading), so two evaluations per channel fix them exactly.
    """

    index: tuple[int, ...]
    gain: tuple[float, ...]
    offset: tuple[float, ...]

    def apply(self, adc: tuple[int, ...] | list[int]) -> list[float]:
        n = len(adc)
        return [g * (adc[i] if i < n else 0) + o for i, g, o in zip(self.index, self.gain, self.offset, strict=True)]

    def extremes(self) -> tuple[list[float], list[float]]:
        """Each channel's lowest and highest output over every count a 10-bit converter can report
        (0…ADC_MAX): an affine map takes them at the two ends."""
        ends = [(o, g * ADC_MAX + o) for g, o in zip(self.gain, self.offset, strict=True)]
        return [min(e) for e in ends], [max(e) for e in ends]


def compile_channels(cal: Calibration) -> CompiledChannels:
    index, gain, offset = [], [], []
    for name in CHANNEL_NAMES:
        ch = getattr(cal.channels, name)
        f0 = ch.to_physical(0.0)
        index.append(ch.adc)
        offset.append(f0)
        gain.append((ch.to_physical(cal.adc_vref) - f0) / ADC_FULL)
    return CompiledChannels(tuple(index), tuple(gain), tuple(offset))


def adc_from_physical(cal: Calibration, values: dict[str, float], n_adc: int = N_ADC) -> list[int]:
    """{channel name: volts or amps} → the raw counts the Arduino would read (missing names read 0 V/A).

    Physical inputs beyond a sensor's range saturate at 0 or 1023 as on the real converter.
    """
    unknown = set(values) - set(CHANNEL_NAMES)
    if unknown:
        raise ValueError(f"adc_from_physical: unknown channel(s) {', '.join(sorted(unknown))}")
    counts = [0] * n_adc
    for name in CHANNEL_NAMES:
        ch = getattr(cal.channels, name)
        if ch.adc < n_adc:
            counts[ch.adc] = volts_to_adc(cal, ch.to_volts(values.get(name, 0.0)))
    return counts


def wheel_counts_per_rad(enc: Encoders) -> float:
    return enc.counts_per_rev * enc.gear_ratio / (2.0 * math.pi)


def counts_delta(now: int, before: int) -> int:
    """Difference of two cumulative I4 counters, correct across the 2^32 wrap."""
    return ((now - before + 2**31) % 2**32) - 2**31


def wheel_speeds(enc: Encoders, d_left: int, d_right: int, dt_s: float) -> tuple[float, float]:
    """Encoder count deltas over dt → wheel speeds [rad/s], positive = robot forward."""
    k = wheel_counts_per_rad(enc) * dt_s
    left = d_left / k
    right = d_right / k
    return (-left if enc.invert_left else left), (-right if enc.invert_right else right)


def encoder_counts(enc: Encoders, left_angle_rad: float, right_angle_rad: float) -> tuple[int, int]:
    """Wheel angles (positive = forward) → cumulative encoder counts (for the emulator)."""
    k = wheel_counts_per_rad(enc)
    left = math.floor(left_angle_rad * k)
    right = math.floor(right_angle_rad * k)
    return (-left if enc.invert_left else left), (-right if enc.invert_right else right)
