"""Remaining lifetime from a straight-line fit of SOC over time (thesis eq. 83, Table 10).

Eq. 83: ``SOC_2 − SOC_1 = a·(T_2 − T_1)``. The thesis fits the slope a to the whole SOC record of
a test and solves for T_2 at SOC_2 = 0 from SOC_1 = 1, T_1 = 0 (full lifetime, Table 10). Online
we fit a by least squares to the last ``window_s`` of SOC (decimated to one point per
``sample_period_s``), and solve eq. 83 from the current SOC (SOC_1 = SOC now, T_1 = now) to
SOC_2 = 0: the hours left at the present rate of discharge.

Note on Table 10: its slopes are per MINUTE (1/0.0054 min = 3.09 h ≈ the 3.069 h listed); the
battery + FC row (a = 0.0011 → 15.2 h) does not match its listed 12.804 h, the other three rows
agree within 1 %.
"""

from __future__ import annotations

from collections import deque

import numpy as np

SECONDS_PER_HOUR = 3600.0


def lifetime_from_slope(slope_per_h: float, soc_start: float = 1.0, soc_end: float = 0.0) -> float | None:
    """Eq. 83, SOC_2 − SOC_1 = a·(T_2 − T_1), solved for T_2 − T_1 [h] given a in SOC per hour (None if a ≥ 0)."""
    if slope_per_h >= 0.0:
        return None
    return (soc_end - soc_start) / slope_per_h


def fit_slope(ts: list[float] | deque, ys: list[float] | deque) -> float | None:
    """Least-squares slope of y over t (None with fewer than 2 distinct times).

    Vectorised: the power manager fits its whole window (up to 600 points) for every power/state at
    10 Hz; three Python sums over it took ≈ 0.4 ms, the numpy dot products ≈ 0.04 ms."""
    n = len(ts)
    if n < 2:
        return None
    t = np.fromiter(ts, dtype=float, count=n)
    y = np.fromiter(ys, dtype=float, count=n)
    tc = t - t[0]
    tc -= tc.mean()
    stt = float(tc @ tc)
    if stt <= 0.0:
        return None
    return float(tc @ (y - y.mean())) / stt


class LifetimeEstimator:
    """Windowed least-squares fit of SOC(t) → hours until SOC 0 (eq. 83)."""

    def __init__(self, window_s: float = 600.0, sample_period_s: float = 1.0, min_span_s: float = 30.0,
                 max_hours: float = 1e5) -> None:
        if window_s <= 0 or sample_period_s <= 0 or min_span_s < 0:
            raise ValueError("window_s and sample_period_s must be > 0, min_span_s ≥ 0")
        self.window_s = window_s
        self.sample_period_s = sample_period_s
        self.min_span_s = min_span_s
        self.max_hours = max_hours
        self._t: deque[float] = deque()
        self._soc: deque[float] = deque()

    def reset(self) -> None:
        """Forget the fit (the discharge regime changed: new pack, new configuration, SOC reset)."""
        self._t.clear()
        self._soc.clear()

    def add(self, t_s: float, soc: float) -> None:
        if self._t and t_s < self._t[-1]:
            self.reset()  # time went backwards (a new simulator run): start over
        if self._t and t_s - self._t[-1] < self.sample_period_s:
            return
        self._t.append(t_s)
        self._soc.append(soc)
        while self._t and self._t[0] < t_s - self.window_s:
            self._t.popleft()
            self._soc.popleft()

    @property
    def span_s(self) -> float:
        return self._t[-1] - self._t[0] if self._t else 0.0

    def slope_per_h(self) -> float | None:
        """Fitted a of eq. 83 in SOC per hour (None until ``min_span_s`` of data)."""
        if self.span_s < self.min_span_s:
            return None
        a = fit_slope(self._t, self._soc)
        return None if a is None else a * SECONDS_PER_HOUR

    def remaining_h(self, soc_now: float | None = None) -> float | None:
        """Hours from now until SOC 0 at the fitted rate (None when not discharging)."""
        a = self.slope_per_h()
        if a is None or not self._soc:
            return None
        soc = self._soc[-1] if soc_now is None else soc_now
        hours = lifetime_from_slope(a, soc_start=soc, soc_end=0.0)
        return None if hours is None else min(hours, self.max_hours)
