"""Remaining lifetime (models.lifetime): thesis eq. 83 against Table 10, the online windowed fit."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from models.lifetime import LifetimeEstimator, fit_slope, lifetime_from_slope

REF = Path(__file__).resolve().parent / "data" / "reference"


def test_lifetime_eq83_reproduces_table10():
    with open(REF / "thesis-table10-lifetime.csv") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        a_per_min = float(row["soc_slope_per_hour"])  # the thesis's slopes are per minute (see lifetime.py)
        t2 = lifetime_from_slope(-a_per_min * 60.0)
        listed = float(row["battery_lifetime_h"])
        if row["configuration"] == "battery+fuel_cell":
            assert abs(t2 - listed) / listed > 0.1  # the thesis's own inconsistency, documented
        else:
            assert t2 == pytest.approx(listed, rel=0.01), row
    assert lifetime_from_slope(0.0) is None


def test_online_lifetime_estimate_recovers_slope_with_noise():
    est = LifetimeEstimator(window_s=600.0, sample_period_s=1.0, min_span_s=30.0)
    slope_per_h = -1 / 3.069  # battery-only test, Table 10
    assert est.remaining_h() is None
    for k in range(0, 900):  # 15 min of 10 Hz samples with ±0.2 % noise
        t = k * 1.0
        noise = 0.002 * math.sin(1.7 * k) * math.cos(0.31 * k)
        est.add(t, 0.95 + slope_per_h * t / 3600 + noise)
    soc_now = 0.95 + slope_per_h * 899 / 3600
    assert est.slope_per_h() == pytest.approx(slope_per_h, rel=0.02)
    assert est.remaining_h(soc_now) == pytest.approx(soc_now * 3.069, rel=0.02)
    flat = LifetimeEstimator(min_span_s=10.0)
    for k in range(60):
        flat.add(float(k), 0.8)
    assert flat.remaining_h() is None  # not discharging: no lifetime


def test_fit_slope_matches_numpy_least_squares():
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0, 3600, 500))
    y = 0.9 - 0.3 * t / 3600 + 0.01 * rng.standard_normal(500)
    assert fit_slope(list(t), list(y)) == pytest.approx(np.polyfit(t, y, 1)[0], rel=1e-9)
    assert fit_slope([1.0], [0.5]) is None
    assert fit_slope([2.0, 2.0], [0.5, 0.4]) is None
