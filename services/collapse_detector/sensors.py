"""Measurement chain of the pack voltage and current (models.md "Sensors"), for augmentation and evaluation.

Voltage: divider onto the Arduino Mega's 10-bit ADC at 5 V reference; full scale 30 V assumed for
the 25.2 V pack → LSB 29.3 mV. Current: LEM transducer wired for I_PN = 20 A,
Vout = 2.5 V + 0.625 V · I / I_PN (0.03125 V/A) on the same ADC → LSB 0.156 A, offset ±12.5 mV
(±0.4 A). Gaussian noise is added before quantisation.
"""

from __future__ import annotations

import numpy as np

V_LSB = 30.0 / 1023  # V per count (module docstring)
I_LSB = (5.0 / 1023) / 0.03125  # A per count (module docstring)
I_OFFSET_MAX_A = 0.0125 / 0.03125  # ±12.5 mV offset of the transducer → ±0.4 A


def measure(rng: np.random.Generator, v: np.ndarray, i: np.ndarray, v_noise: np.ndarray, i_noise: np.ndarray,
            i_offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Measured (voltage, current) of true signals [R, T]; noise σ and offset per row ([R, 1])."""
    vm = np.round((v + rng.normal(size=v.shape) * v_noise) / V_LSB) * V_LSB
    im = np.round((i + i_offset + rng.normal(size=i.shape) * i_noise) / I_LSB) * I_LSB
    return vm, im
