"""Measurement chain of one pack's voltage and current, vectorised, exactly as io_bridge computes it.

The transfer functions are the io_bridge calibration's (services/io_bridge/calibration.py, the
defaults of the ``battery1_v`` divider and ``battery1_i`` LEM channel): the true quantity becomes a
pin voltage (divider 56 k/10 k; LEM V_out = v_zero + 0.625 V · I / I_PN), Gaussian noise is added
at the pin, the Arduino's 10-bit converter rounds to the nearest count (``volts_to_adc``, clamped
to 0…1023), and io_bridge maps the count back with the *nominal* calibration. What differs per
sensor (drawn per discharge by :func:`draw_chain`):

- LEM zero offset: ±12.5 mV at the pin (docs/models.md "Sensors") → ±0.4 A at the I_PN = 20 A wiring;
- gain error: ±1 % on each channel (LEM LA 25-NP accuracy ±0.5 % of I_PN plus the 1 % divider
  resistors and burden resistor tolerance);
- noise σ at the pin: 0.5…8 mV (the simulator's default of 3 mV ≈ 0.6 LSB in the middle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.io_bridge.calibration import ADC_FULL, ADC_MAX, Calibration

_CAL = Calibration()
_DIV = _CAL.channels.battery1_v
_LEM = _CAL.channels.battery1_i
VREF = _CAL.adc_vref
V_GAIN = _DIV.to_volts(1.0)  # pin volts per pack volt
I_ZERO = _LEM.to_volts(0.0)  # pin volts at zero current (2.5 V)
I_GAIN = _LEM.to_volts(1.0) - I_ZERO  # pin volts per ampere (0.03125 V/A)
V_LSB = VREF / ADC_FULL / V_GAIN  # pack volts per count (≈ 32 mV)
I_LSB = VREF / ADC_FULL / I_GAIN  # amperes per count (≈ 0.156 A)
OFFSET_MAX_V = 0.0125  # LEM zero offset at the pin (docs/models.md "Sensors")
GAIN_ERR_MAX = 0.01  # module docstring
PIN_NOISE_V = (0.0005, 0.008)  # module docstring


@dataclass
class Chain:
    """Per-row sensor imperfections ([R, 1] arrays so they broadcast over samples)."""

    v_gain: np.ndarray
    v_noise: np.ndarray
    i_gain: np.ndarray
    i_offset_v: np.ndarray
    i_noise: np.ndarray

    def rows(self, idx: np.ndarray) -> Chain:
        return Chain(self.v_gain[idx], self.v_noise[idx], self.i_gain[idx], self.i_offset_v[idx], self.i_noise[idx])


def draw_chain(rng: np.random.Generator, n: int) -> Chain:
    """``n`` independent sensor sets, uniform within the tolerances of the module docstring."""
    u = lambda lo, hi: rng.uniform(lo, hi, (n, 1))  # noqa: E731
    return Chain(1.0 + u(-GAIN_ERR_MAX, GAIN_ERR_MAX), u(*PIN_NOISE_V), 1.0 + u(-GAIN_ERR_MAX, GAIN_ERR_MAX),
                 u(-OFFSET_MAX_V, OFFSET_MAX_V), u(*PIN_NOISE_V))


def ideal_chain(n: int, offset_v: float = 0.0, noise_v: float = 0.003) -> Chain:
    one, z = np.ones((n, 1)), np.zeros((n, 1))
    return Chain(one, z + noise_v, one, z + offset_v, z + noise_v)


def _adc(pin: np.ndarray) -> np.ndarray:
    """10-bit conversion, nearest count of V·1024/V_ref clamped to 0…1023 (calibration.volts_to_adc)."""
    return np.clip(np.floor(pin * (ADC_FULL / VREF) + 0.5), 0, ADC_MAX)


def measure(rng: np.random.Generator, v: np.ndarray, i: np.ndarray, chain: Chain) -> tuple[np.ndarray, np.ndarray]:
    """What io_bridge reports for true pack voltage and current [R, T] through the sensors ``chain``."""
    pin_v = v * (V_GAIN * chain.v_gain) + chain.v_noise * rng.standard_normal(v.shape)
    pin_i = I_ZERO + chain.i_offset_v + i * (I_GAIN * chain.i_gain) + chain.i_noise * rng.standard_normal(i.shape)
    return _adc(pin_v) * V_LSB, _adc(pin_i) * I_LSB - I_ZERO / I_GAIN
