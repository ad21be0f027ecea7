"""Sensor models: encoders, 10-bit ADC channels behind the current/voltage sensors, MIDG II GPS and yaw.

Everything the robot's ``io_bridge`` and ``gps`` services would report is produced here from the
true plant state, with the same quantisation the hardware has (models.md "Sensors"):

- Encoders: 1024 P/R incremental, ×4 decoding → 4096 counts/rev (Table 1), counts per 10 ms;
  the speed is counts·2π/4096/Δ (0.153 rad/s per count at Δ = 0.01 s).
- Current (sources): LEM LA-25 NP / HXS 20-NP, Vout = 2.5 V + 0.625 V·I/I_PN (I_PN = 10 A wiring:
  ±40 A over 0…5 V), ±12.5 mV offset; Arduino Mega 10-bit ADC, 5 V reference.
- Current (motors): the MegaMoto current-sense output, 0.0745 V/A (Table 3), magnitude only.
- Voltage: resistive divider 8:1 into the ADC (0…40 V full scale: covers the 32 V fuel cell).
- GPS: MIDG II LLA (up to 50 Hz, 10 Hz default), white position noise σ (configurable), fix type
  3 (3D) with satellites and PDOP, invalid with fix type 0 during an outage; yaw (NAV_SENSOR) with
  white noise.

Noise comes from one seeded numpy generator, drawn in blocks into a Python list so that a step
costs list look-ups rather than generator calls (the per-step budget is ~20 µs).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from common.config import StrictModel

COUNTS_PER_REV = 4096  # 1024 P/R × 4 (Table 1)
ADC_COUNTS = 1024  # 10-bit Arduino Mega 2560 ADC
ADC_VREF = 5.0


class SensorParams(StrictModel):
    current_ipn_a: float = Field(default=10.0, gt=0.0, description="LEM I_PN wiring (models.md: 5, 10 or 20 A)")
    current_gain_v: float = Field(default=0.625, gt=0.0, description="LEM: 0.625 V at I_PN (models.md)")
    current_offset_v: float = Field(default=0.0, description="sensor offset, within ±0.0125 V (models.md)")
    current_noise_v: float = Field(default=0.003, ge=0.0, description="σ at the ADC input (≈ 0.6 LSB)")
    motor_sense_v_per_a: float = Field(default=0.0745, gt=0.0, description="MegaMoto, Table 3")
    divider_ratio: float = Field(default=8.0, gt=1.0, description="voltage divider: 40 V → 5 V")
    voltage_noise_v: float = Field(default=0.003, ge=0.0, description="σ at the ADC input")
    gps_rate_hz: float = Field(default=10.0, gt=0.0, le=50.0, description="MIDG II up to 50 Hz")
    gps_sigma_m: float = Field(default=0.3, ge=0.0, description="horizontal σ per axis")
    gps_sigma_alt_m: float = Field(default=0.6, ge=0.0)
    gps_satellites: int = Field(default=9, ge=0, le=32)
    gps_pdop: float = Field(default=1.6, ge=0.0)
    yaw_sigma_rad: float = Field(default=0.01, ge=0.0, description="≈ 0.6°")


class NoiseBank:
    """Standard normal samples from a seeded generator, served from a list refilled in blocks."""

    __slots__ = ("_rng", "_buf", "_k", "_block")

    def __init__(self, seed: int, block: int = 8192) -> None:
        self._rng = np.random.default_rng(seed)
        self._block = block
        self._buf: list[float] = []
        self._k = 0

    def take(self, n: int) -> list[float]:
        """``n`` consecutive samples (same stream as ``normal``)."""
        k = self._k
        if k + n > len(self._buf):
            self._buf = self._buf[k:] + self._rng.standard_normal(self._block).tolist()
            k = 0
        self._k = k + n
        return self._buf[k:k + n]

    def normal(self) -> float:
        k = self._k
        if k >= len(self._buf):
            self._buf = self._rng.standard_normal(self._block).tolist()
            k = 0
        self._k = k + 1
        return self._buf[k]


def adc_quantise(volts: float) -> int:
    """10-bit ADC at 5 V reference: counts 0…1023."""
    c = int(volts * (ADC_COUNTS / ADC_VREF))
    return 0 if c < 0 else ADC_COUNTS - 1 if c >= ADC_COUNTS else c


class Encoder:
    """Incremental encoder, ×4 decoding: integer counts of wheel angle; reports counts per period."""

    __slots__ = ("angle", "_last_count", "failed")

    def __init__(self) -> None:
        self.angle = 0.0
        self._last_count = 0
        self.failed = False

    def step(self, mean_speed: float, dt: float) -> int:
        self.angle += mean_speed * dt
        count = math.floor(self.angle * (COUNTS_PER_REV / (2.0 * math.pi)))
        delta = count - self._last_count
        self._last_count = count
        return 0 if self.failed else delta


class ChannelFaults:
    """Per-channel additive bias, extra noise σ and dropout (reading stuck at 0 V at the ADC)."""

    __slots__ = ("bias", "sigma", "dropout")

    def __init__(self) -> None:
        self.bias = 0.0
        self.sigma = 0.0
        self.dropout = False


CHANNELS = (
    "battery1_v", "battery1_i", "battery2_v", "battery2_i", "supercap_v", "supercap_i",
    "fuel_cell_v", "fuel_cell_i", "bus_v", "motor_left_i", "motor_right_i", "gps", "yaw",
    "encoder_left", "encoder_right",
)


# Channels read every step, in this order, by Adc.read (sensors.CHANNELS names).
ADC_CHANNELS = (
    "battery1_v", "battery2_v", "supercap_v", "fuel_cell_v",
    "battery1_i", "battery2_i", "supercap_i", "fuel_cell_i",
    "bus_v", "motor_left_i", "motor_right_i",
)


class Adc:
    """Converts true volts/amps to what the Arduino sketch reports (quantised, noisy, faulted).

    Pin voltage per channel: voltage sensors V/ratio; current sensors 2.5 V + 0.625 V·I/I_PN (+ offset);
    MegaMoto sense 0.0745 V/A·|I|. Then noise (σ at the pin), per-channel fault bias/σ/dropout, the
    10-bit quantiser, and the io_bridge's nominal inverse transfer function (centre of the LSB).
    """

    def __init__(self, params: SensorParams, noise: NoiseBank) -> None:
        self.p = params
        self.noise = noise
        self.faults: dict[str, ChannelFaults] = {name: ChannelFaults() for name in CHANNELS}
        i_gain = params.current_gain_v / params.current_ipn_a  # V per A at the pin
        v_gain = 1.0 / params.divider_ratio
        m_gain = params.motor_sense_v_per_a
        lsb = ADC_VREF / ADC_COUNTS
        spec = {  # (pin gain, pin offset actual, pin offset nominal, σ, half-LSB)
            "v": (v_gain, 0.0, 0.0, params.voltage_noise_v, 0.5),
            "i": (i_gain, 2.5 + params.current_offset_v, 2.5, params.current_noise_v, 0.5),
            "m": (m_gain, 0.0, 0.0, params.current_noise_v, 0.0),
        }
        self._chan = []
        for name in ADC_CHANNELS:
            kind = "m" if name.startswith("motor") else name[-1]
            gain, off, off_nom, sigma, half = spec[kind]
            # back conversion x = (c + half)·lsb/gain − off_nom/gain
            self._chan.append((gain, off, sigma, self.faults[name], lsb / gain, half, off_nom / gain))

    def read(self, values: list[float] | tuple[float, ...]) -> list[float]:
        """Sensed engineering values for the true ``values`` in ADC_CHANNELS order (motor currents ≥ 0)."""
        normals = self.noise.take(len(ADC_CHANNELS))
        out = []
        scale = ADC_COUNTS / ADC_VREF
        top = ADC_COUNTS - 1
        for (gain, off, sigma, cf, back, half, back_off), x, z in zip(self._chan, values, normals, strict=True):
            if cf.dropout:
                c = 0
            else:
                c = int((off + gain * x + cf.bias + (sigma + cf.sigma) * z) * scale)
                c = 0 if c < 0 else top if c > top else c
            out.append((c + half) * back - back_off)
        return out

    def read_counts(self, values: list[float] | tuple[float, ...]) -> list[int]:
        """Raw 10-bit counts for ``values`` in ADC_CHANNELS order (for the emulated Arduino)."""
        normals = self.noise.take(len(ADC_CHANNELS))
        out = []
        for (gain, off, sigma, cf, _b, _h, _o), x, z in zip(self._chan, values, normals, strict=True):
            out.append(0 if cf.dropout else adc_quantise(off + gain * x + cf.bias + (sigma + cf.sigma) * z))
        return out
