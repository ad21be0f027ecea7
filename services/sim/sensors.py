"""Sensor models: encoders, 10-bit ADC channels behind the current/voltage sensors, MIDG II GPS and yaw.

Everything the robot's ``io_bridge`` and ``gps`` services would report is produced here from the
true plant state, with the same quantisation the hardware has (docs/models.md "Sensors"):

- Encoders: 1024 P/R incremental, ×4 decoding → 4096 counts/rev (Table 1, ``models.robot``), counts per 10 ms;
  the speed is counts·2π/4096/Δ (0.153 rad/s per count at Δ = 0.01 s).
- ADC channels: exactly the io_bridge's calibration (services/io_bridge/calibration.py, the
  [io_bridge.calibration] section): LEM LA-25 NP / HXS 20-NP Vout = 2.5 V + 0.625 V·I/I_PN
  (I_PN 20 A wiring), MegaMoto sense 0.0745 V/A (|I| only, Table 3), 56 k/10 k dividers (33 V full
  scale), Arduino Mega 10-bit ADC at 5 V rounding to the nearest count — so the io/power values
  the sim publishes are the ones io_bridge would compute from the same physical quantities.
- GPS: MIDG II LLA (up to 50 Hz, 10 Hz default). The MIDG reports an INS-filtered solution
  (NAV_PV), whose error is not white from sample to sample but wanders slowly: modelled as a
  first-order Gauss–Markov process per axis (σ ``gps_sigma_m``, correlation time ``gps_tau_s``)
  plus a small white part (``gps_white_m``). Fix type 3 (3D) with satellites and PDOP, invalid with
  fix type 0 during an outage; yaw (NAV_SENSOR) with white noise.

Noise comes from one seeded numpy generator, drawn in blocks into a Python list so that a step
costs list look-ups rather than generator calls (the per-step budget is ~20 µs).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from common.config import StrictModel
from models.robot import ENCODER_COUNTS_PER_REV

ADC_COUNTS = 1024  # 10-bit Arduino Mega 2560 ADC
ADC_VREF = 5.0


LEM_OFFSET_V = 0.0125  # LEM LA-25 NP / HXS 20-NP: offset within ±12.5 mV at the output (docs/models.md "Sensors")


class CurrentSensorError(StrictModel):
    """One Hall current sensor's true error, referred to the measured current: reading = (1 + gain)·I + offset.

    The LEM datasheet bound ±12.5 mV at 0.625 V per I_PN is ±0.4 A on a 20 A channel; larger values
    are allowed (a faulty or mis-trimmed sensor), up to ±5 A and ±50 % gain.
    """

    offset_a: float = Field(default=0.0, ge=-5.0, le=5.0, description="A, at zero current")
    gain_error: float = Field(default=0.0, ge=-0.5, le=0.5, description="relative, e.g. 0.01 = reads 1 % high")


class CurrentSensorErrors(StrictModel):
    """Per-channel current-sensor errors (the Hall channels of the io_bridge calibration)."""

    battery1_i: CurrentSensorError = CurrentSensorError()
    battery2_i: CurrentSensorError = CurrentSensorError()
    supercap_i: CurrentSensorError = CurrentSensorError()
    fuel_cell_i: CurrentSensorError = CurrentSensorError()
    load_i: CurrentSensorError = CurrentSensorError()


class SensorParams(StrictModel):
    """Noise and the sensors' true errors; the transfer functions are the io_bridge calibration's."""

    current_offset_v: float = Field(default=0.0, ge=-LEM_OFFSET_V, le=LEM_OFFSET_V,
                                    description="true offset at the pin of every Hall sensor, within ±12.5 mV")
    current_errors: CurrentSensorErrors = Field(default_factory=CurrentSensorErrors,
                                                description="per-channel offset [A] and gain error")
    # σ bounds: the ADC span (V_ref 5 V), the GPS error bound of faults.py (10 km), half a turn for yaw.
    current_noise_v: float = Field(default=0.003, ge=0.0, le=5.0, description="σ at the ADC input (≈ 0.6 LSB)")
    voltage_noise_v: float = Field(default=0.003, ge=0.0, le=5.0, description="σ at the ADC input")
    gps_rate_hz: float = Field(default=10.0, gt=0.0, le=50.0, description="MIDG II up to 50 Hz")
    gps_sigma_m: float = Field(default=0.3, ge=0.0, le=10_000.0,
                               description="horizontal σ per axis of the slowly wandering error")
    gps_tau_s: float = Field(default=10.0, gt=0.0, le=1e6, description="correlation time of that error (Gauss–Markov)")
    gps_white_m: float = Field(default=0.02, ge=0.0, le=10_000.0, description="white noise σ per axis on top")
    gps_sigma_alt_m: float = Field(default=0.6, ge=0.0, le=10_000.0)
    gps_satellites: int = Field(default=9, ge=0, le=32)
    gps_pdop: float = Field(default=1.6, ge=0.0, le=655.35)  # MIDG II GPS_PV PDOP: u16 × 0.01
    yaw_sigma_rad: float = Field(default=0.01, ge=0.0, le=math.pi, description="≈ 0.6°")


class NoiseBank:
    """Standard normal samples from a seeded generator, served from a list refilled in blocks.

    Pickled compactly (the simulator's crash snapshot, services/sim/snapshot.py): instead of the
    unconsumed samples (up to 2 × 8192 floats, 150 KB), the generator's state before each block was
    drawn, so that unpickling draws the same blocks again and the stream continues exactly.
    """

    __slots__ = ("_rng", "_buf", "_k", "_block", "_rows", "_rk", "_rw", "_buf_from", "_rows_from")

    def __init__(self, seed: int, block: int = 8192) -> None:
        self._rng = np.random.default_rng(seed)
        self._block = block
        self._buf: list[float] = []
        self._k = 0
        self._rows: list[list[float]] = []
        self._rk = 0
        self._rw = 0
        # how the current buffers were made: (generator state before the draw, samples carried over)
        self._buf_from: tuple[dict, list[float]] | None = None
        self._rows_from: dict | None = None

    def row(self, n: int) -> list[float]:
        """``n`` samples as one pre-built row (rows of width ``n`` come from a block [B, n]: no slicing).

        Rows are drawn from the same generator as ``normal``/``take``, a block at a time, so the
        whole sequence stays a deterministic function of the seed and the call sequence.
        """
        rows = self._rows
        if self._rk >= len(rows) or self._rw != n:
            self._rows_from = self._rng.bit_generator.state
            self._rows = rows = self._rng.standard_normal((max(1, self._block // n), n)).tolist()
            self._rk = 0
            self._rw = n
        r = rows[self._rk]
        self._rk += 1
        return r

    def take(self, n: int) -> list[float]:
        """``n`` consecutive samples (same stream as ``normal``)."""
        k = self._k
        if k + n > len(self._buf):
            self._refill(self._buf[k:])
            k = 0
        self._k = k + n
        return self._buf[k:k + n]

    def normal(self) -> float:
        k = self._k
        if k >= len(self._buf):
            self._refill([])
            k = 0
        self._k = k + 1
        return self._buf[k]

    def _refill(self, carried: list[float]) -> None:
        self._buf_from = (self._rng.bit_generator.state, carried)
        self._buf = carried + self._rng.standard_normal(self._block).tolist()

    def __getstate__(self) -> dict:
        return {"rng": self._rng.bit_generator.state, "block": self._block, "k": self._k, "rk": self._rk,
                "rw": self._rw, "buf_from": self._buf_from, "rows_from": self._rows_from}

    def __setstate__(self, st: dict) -> None:
        self._block, self._k, self._rk, self._rw = st["block"], st["k"], st["rk"], st["rw"]
        self._buf_from, self._rows_from = st["buf_from"], st["rows_from"]
        self._rng = np.random.default_rng()
        self._buf, self._rows = [], []
        if self._buf_from is not None:  # the same draw again, from the same generator state
            state, carried = self._buf_from
            self._rng.bit_generator.state = state
            self._buf = carried + self._rng.standard_normal(self._block).tolist()
        if self._rows_from is not None:
            self._rng.bit_generator.state = self._rows_from
            self._rows = self._rng.standard_normal((max(1, self._block // self._rw), self._rw)).tolist()
        self._rng.bit_generator.state = st["rng"]


def adc_quantise(volts: float, vref: float = ADC_VREF) -> int:
    """10-bit ADC: nearest count of V·1024/V_ref, 0…1023 (as io_bridge.calibration.volts_to_adc)."""
    c = int(volts * (ADC_COUNTS / vref) + 0.5) if volts > 0.0 else 0
    return ADC_COUNTS - 1 if c >= ADC_COUNTS else c


class Encoder:
    """Incremental encoder, ×4 decoding: integer counts of wheel angle; reports counts per period."""

    __slots__ = ("angle", "_last_count", "failed")

    def __init__(self) -> None:
        self.angle = 0.0
        self._last_count = 0
        self.failed = False

    def step(self, mean_speed: float, dt: float) -> int:
        self.angle += mean_speed * dt
        count = math.floor(self.angle * (ENCODER_COUNTS_PER_REV / (2.0 * math.pi)))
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
    "fuel_cell_v", "fuel_cell_i", "bus_v", "load_i", "motor_left_i", "motor_right_i", "gps", "yaw",
    "encoder_left", "encoder_right",
)


# Channels read every step, in this order, by Adc.read (names of sensors.CHANNELS and of the io_bridge
# calibration's channels).
ADC_CHANNELS = (
    "battery1_v", "battery2_v", "supercap_v", "fuel_cell_v",
    "battery1_i", "battery2_i", "supercap_i", "fuel_cell_i",
    "bus_v", "load_i", "motor_left_i", "motor_right_i",
)


class Adc:
    """Converts true volts/amps to what io_bridge reports (quantised, noisy, faulted).

    Pin voltage per channel from the io_bridge calibration's sensor model (linear: offset + gain·x;
    MegaMoto channels are given |I|), plus noise (σ at the pin), per-channel fault bias/σ/dropout,
    the 10-bit quantiser, and the calibration's nominal inverse (what io_bridge computes).
    """

    def __init__(self, params: SensorParams, noise: NoiseBank, calibration=None) -> None:
        from services.io_bridge.calibration import Calibration, Divider, HallCurrent

        cal = calibration or Calibration()
        self.p = params
        self.noise = noise
        self.calibration = cal
        self.vref = cal.adc_vref
        self.faults: dict[str, ChannelFaults] = {name: ChannelFaults() for name in CHANNELS}
        self._chan = []
        for name in ADC_CHANNELS:
            ch = getattr(cal.channels, name)
            if isinstance(ch, Divider):
                gain, off_nom, sigma = ch.to_volts(1.0), 0.0, params.voltage_noise_v
                off, true_gain = 0.0, gain
            elif isinstance(ch, HallCurrent):
                off_nom = ch.to_volts(0.0)
                gain, sigma = ch.to_volts(1.0) - off_nom, params.current_noise_v
                err: CurrentSensorError = getattr(params.current_errors, name)
                # pin = v_zero + offset + gain·((1 + gain_error)·I + offset_a)
                off = off_nom + params.current_offset_v + gain * err.offset_a
                true_gain = gain * (1.0 + err.gain_error)
            else:  # MegaMoto sense (magnitude)
                gain, off_nom, off, sigma = ch.to_volts(1.0), 0.0, 0.0, params.current_noise_v
                true_gain = gain
            # io_bridge inverts with the nominal gain: x = c·V_ref/1024/gain − off_nom/gain
            back = self.vref / ADC_COUNTS / gain
            self._chan.append((true_gain, off, sigma, self.faults[name], back, off_nom / gain))
        self._chan_faults = [c[3] for c in self._chan]
        self._fast = [(off, gain, sigma, back, -back_off) for gain, off, sigma, _f, back, back_off in self._chan]
        self._scale = ADC_COUNTS / self.vref
        self._any_fault = False

    def update_faults(self) -> None:
        """Call after changing ``faults`` (selects the fast path when no channel is faulted)."""
        self._any_fault = any(f.dropout or f.bias or f.sigma for f in self._chan_faults)

    def read(self, values: list[float] | tuple[float, ...]) -> list[float]:
        """Sensed engineering values for the true ``values`` in ADC_CHANNELS order (motor currents ≥ 0)."""
        normals = self.noise.row(len(ADC_CHANNELS))
        scale = self._scale
        out = []
        if not self._any_fault:
            # fast path (no channel fault): pin = off + gain·x + σ·z; reading = c·back + shift
            for (off, gain, sigma, back, shift), x, z in zip(self._fast, values, normals, strict=True):
                pin = (off + gain * x + sigma * z) * scale + 0.5
                c = int(pin) if pin > 0.0 else 0
                out.append((1023 if c > 1023 else c) * back + shift)
            return out
        for counts, (_g, _o, _s, _f, back, back_off) in zip(self._counts(values, normals), self._chan, strict=True):
            out.append(counts * back - back_off)
        return out

    def _counts(self, values, normals) -> list[int]:
        out = []
        for (gain, off, sigma, cf, _b, _o), x, z in zip(self._chan, values, normals, strict=True):
            out.append(0 if cf.dropout else adc_quantise(off + gain * x + cf.bias + (sigma + cf.sigma) * z, self.vref))
        return out

    def read_counts(self, values: list[float] | tuple[float, ...]) -> dict[str, int]:
        """Raw 10-bit counts per channel name for ``values`` in ADC_CHANNELS order (emulated Arduino)."""
        counts = self._counts(values, self.noise.row(len(ADC_CHANNELS)))
        return dict(zip(ADC_CHANNELS, counts, strict=True))
