"""Load-current streams for training and evaluation: the thesis grid and field-like loads beyond it.

Every stream is endless and seeded; ``take(n)`` returns the next ``n`` currents (A, discharging
positive, one per Ts = 0.01 s, each the average over its interval).

Kinds:
- ``grid``: a thesis-grid profile (profiles.py: constant / square / sine / triangle, 1…10 A,
  0.01…1000 Hz).
- ``drive``: a model of the robot's drive, shaped on the closed-loop current of the whole robot
  (experiments/drive_cycle.py: ≈ 2.2 A mean, σ ≈ 0.35 A of coloured fluctuation, turns up to
  ≈ 1.8× for a few seconds, stops at the end of a lap with a start spike): a cruise level with an
  Ornstein–Uhlenbeck fluctuation (σ 10–25 % of the level, τ 0.3–3 s), turns (1.2–1.8× for 1–6 s),
  stops (electronics only, 0.2–0.6 A for 2–40 s) each followed by a motor-start spike (1.5–3× the
  level decaying with τ 0.1–0.5 s), segments of 3–60 s whose level wanders ±25 %.
- ``closedloop``: a recorded closed-loop current of the whole robot (Plant + motion controller),
  tiled from a random offset and scaled to the requested mean.
- ``telegraph``: random telegraph load, two levels with exponential dwell times (mean 1–30 s).
- ``ramp``: piecewise-linear ramps between random levels (10–300 s each, 0.2–1.2× the level).
- ``rest``: a drive load interrupted by rests (0–0.1 A for 30–900 s, every 5–30 min): after a rest
  the RC branches have relaxed and the terminal voltage has recovered.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

from services.collapse_detector.profiles import TS, Profile, sampled_currents

KINDS = ("grid", "drive", "closedloop", "telegraph", "ramp", "rest")


@dataclass(frozen=True)
class LoadSpec:
    kind: str
    level_a: float  # mean-ish level (drive, closedloop, ramp, rest) or the ON level (telegraph)
    seed: int
    profile: Profile | None = None  # kind "grid"
    recording: tuple[float, ...] | None = field(default=None, repr=False)  # kind "closedloop"


class LoadStream:
    """The endless current of one :class:`LoadSpec`."""

    def __init__(self, spec: LoadSpec) -> None:
        if spec.kind not in KINDS:
            raise ValueError(f"unknown load kind {spec.kind!r} (expected one of {', '.join(KINDS)})")
        self.s = spec
        self.rng = np.random.default_rng(spec.seed)
        self.k = 0
        self.buf = np.empty(0)
        self.ou = 0.0
        if spec.kind == "closedloop":
            rec = np.asarray(spec.recording, dtype=np.float64)
            self.rec = rec * (spec.level_a / rec.mean())
            self.rec_k = int(self.rng.integers(len(rec)))
        if spec.kind == "telegraph":
            self.mean_dwell = self.rng.uniform(1.0, 30.0)
            self.low = self.rng.uniform(0.0, 0.3) * spec.level_a
            self.on = bool(self.rng.integers(2))
        if spec.kind == "ramp":
            self.ramp_from = spec.level_a * self.rng.uniform(0.2, 1.2)
        if spec.kind == "rest":
            self.next_rest = self.rng.uniform(300.0, 1800.0) / TS

    def take(self, n: int) -> np.ndarray:
        s = self.s
        if s.kind == "grid":
            out = sampled_currents([s.profile], self.k, n)[0]
        elif s.kind == "closedloop":
            idx = (self.rec_k + self.k + np.arange(n)) % len(self.rec)
            out = self.rec[idx]
        else:
            while len(self.buf) < n:
                self.buf = np.concatenate([self.buf, self._segment()])
            out, self.buf = self.buf[:n], self.buf[n:]
        self.k += n
        return out

    # --- segment generators (each returns the next few seconds) ---------------------------------------
    def _segment(self) -> np.ndarray:
        kind = self.s.kind
        if kind == "drive":
            return self._drive()
        if kind == "telegraph":
            seg = np.full(max(1, int(self.rng.exponential(self.mean_dwell) / TS)),
                          self.s.level_a if self.on else self.low)
            self.on = not self.on
            return seg
        if kind == "ramp":
            n = int(self.rng.uniform(10.0, 300.0) / TS)
            to = self.s.level_a * self.rng.uniform(0.2, 1.2)
            seg = np.linspace(self.ramp_from, to, n, endpoint=False)
            self.ramp_from = to
            return seg
        # rest: drive until the next rest is due, then rest
        seg = self._drive()
        self.next_rest -= len(seg)
        if self.next_rest <= 0:
            rest = np.full(int(self.rng.uniform(30.0, 900.0) / TS), self.rng.uniform(0.0, 0.1))
            self.next_rest = self.rng.uniform(300.0, 1800.0) / TS
            seg = np.concatenate([seg, rest])
        return seg

    def _drive(self) -> np.ndarray:
        r, lvl0 = self.rng, self.s.level_a
        u = r.random()
        if u < 0.08:  # stop, then a motor-start spike at the beginning of the next segment
            n = int(r.uniform(2.0, 40.0) / TS)
            return np.full(n, r.uniform(0.2, 0.6))
        n = int(r.uniform(3.0, 60.0) / TS)
        level = lvl0 * r.uniform(0.75, 1.25)
        if u < 0.3:  # a turn
            level *= r.uniform(1.2, 1.8)
            n = int(r.uniform(1.0, 6.0) / TS)
        # Ornstein–Uhlenbeck fluctuation: x_{k+1} = a x_k + σ √(1 − a²) w_k, a = exp(−Ts/τ)
        a = np.exp(-TS / r.uniform(0.3, 3.0))
        sigma = r.uniform(0.10, 0.25) * level
        x, _ = lfilter([sigma * np.sqrt(1 - a * a)], [1.0, -a], r.standard_normal(n), zi=[a * self.ou * sigma])
        self.ou = float(x[-1]) / sigma if sigma > 0 else 0.0
        seg = level + x
        if r.random() < 0.15:  # start spike after a stop or a direction change
            k = np.arange(min(n, int(2.0 / TS)))
            seg[: len(k)] += level * r.uniform(0.5, 2.0) * np.exp(-k * TS / r.uniform(0.1, 0.5))
        return np.clip(seg, 0.0, None)


DRIVE_CYCLE = Path(__file__).resolve().parent / "models" / "drive_cycle.npz"


def record_closed_loop(seconds: float, skip_s: float = 0.0) -> np.ndarray:
    """The battery current of the whole robot (simulated plant + motion controller, battery only)
    over ``seconds`` after ``skip_s``: the robot's drive cycle, recorded by experiments/drive_cycle.py
    and shipped beside the models (the detector never runs the simulator itself)."""
    with np.load(DRIVE_CYCLE) as f:
        i, ts = f["current_a"], float(f["ts_s"])
    if abs(ts - TS) > 1e-12:
        raise ValueError(f"{DRIVE_CYCLE}: recorded at {ts} s, the detector samples at {TS} s")
    a, b = int(round(skip_s / TS)), int(round((skip_s + seconds) / TS))
    if b > len(i):
        raise ValueError(f"{DRIVE_CYCLE}: {len(i) * TS:.0f} s recorded, {skip_s + seconds:.0f} s asked for")
    return np.array(i[a:b])
