"""Algorithm 1 (thesis §4.1.4) per pack, streaming and offline, with the VT and CT baselines.

Algorithm 1: collect terminal-voltage samples; when a window of N = 200 is complete, compute
the feature, run the network, raise the alarm when output 1 ≥ γ (line 9), then advance the
window by N − 1 samples (lines 14–15). Baselines (thesis §4.1, models.md): VT — alarm at the
first voltage sample below 22 V; CT — alarm when the Coulomb-counted SOC
soc0 − ∫ i dt / (3600 · C) falls to 10 %. All three alarms latch until :meth:`PackMonitor.reset`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.collapse_detector.features import trace_windows, window_starts
from services.collapse_detector.model import Detector

VT_V = 22.0  # thesis VT (models.md)
CT_SOC = 0.10  # thesis CT (models.md)
GAMMA = 0.2  # thesis γ on the first output (0.3 in the switch-over test)


@dataclass
class WindowResult:
    window: int
    feature: float
    output1: float
    output2: float
    alarm: bool
    vt_alarm: bool
    ct_alarm: bool
    soc_cc: float
    voltage: float


class PackMonitor:
    """Streaming Algorithm 1 for one pack (the service's per-pack state)."""

    def __init__(self, detector: Detector, capacity_ah: float = 6.6, initial_soc: float = 1.0,
                 gamma: float = GAMMA, vt_v: float = VT_V, ct_soc: float = CT_SOC) -> None:
        self.det = detector
        self.n = detector.settings.window
        self.stride = detector.settings.stride
        self.capacity_as = 3600.0 * capacity_ah
        self.gamma, self.vt_v, self.ct_soc = gamma, vt_v, ct_soc
        self.reset(initial_soc)

    def reset(self, soc: float = 1.0) -> None:
        """A fresh (or recharged) pack: clear the window, the latches and the Coulomb counter."""
        self.v = np.zeros(self.n)
        self.i = np.zeros(self.n)
        self.count = 0  # samples in the current window
        self.window = 0
        self.soc_cc = float(soc)
        self.alarm = self.vt_alarm = self.ct_alarm = False
        self.last: WindowResult | None = None

    def add(self, voltage: float, current: float, dt: float) -> WindowResult | None:
        """One sample (V, A discharging positive, s since the previous); the window result when one completes."""
        self.soc_cc -= current * dt / self.capacity_as
        if voltage < self.vt_v:
            self.vt_alarm = True
        if self.soc_cc <= self.ct_soc:
            self.ct_alarm = True
        self.v[self.count] = voltage
        self.i[self.count] = current
        self.count += 1
        if self.count < self.n:
            return None
        f, out = self.det.window_outputs(self.v[None, :], self.i[None, :])
        o1, o2 = float(out[0, 0]), float(out[0, 1])
        if o1 >= self.gamma:
            self.alarm = True
        res = WindowResult(self.window, float(f[0, self.det.settings.names.index("fft_0.78")]), o1, o2,
                           self.alarm, self.vt_alarm, self.ct_alarm, min(max(self.soc_cc, 0.0), 1.0), voltage)
        # Algorithm 1 lines 14–15: the next window starts N − 1 samples later (shares the last sample)
        keep = self.n - self.stride
        if keep > 0:
            self.v[:keep] = self.v[self.stride :]
            self.i[:keep] = self.i[self.stride :]
        self.count = max(keep, 0)
        self.window += 1
        self.last = res
        return res


DT_NOMINAL_S = 0.01  # io/power at 100 Hz (docs/bus.md; docs/sim.md, lockstep protocol)
DT_MAX_S = 0.1  # a gap longer than this counts as one nominal sample (no charge invented across outages)


class PowerSampleDetector:
    """Both packs' :class:`PackMonitor` fed from bus power samples: Δt from the stamps, samples not
    newer than the last one rejected (``stale``), a ``CollapseAlarm`` per completed window.
    The collapse_detector service and the whole-robot harness (services/stack/closedloop.py) share it."""

    def __init__(self, detector: Detector, capacity_ah: float = 6.6, initial_soc: float = 1.0,
                 gamma: float = GAMMA, vt_v: float = VT_V, ct_soc: float = CT_SOC) -> None:
        from common.messages import PACKS

        self.gamma = gamma
        self.model_name = detector.name[:100]
        self.monitors = {p: PackMonitor(detector, capacity_ah, initial_soc, gamma, vt_v, ct_soc) for p in PACKS}
        self.last_stamp: dict[str, int | None] = {p: None for p in PACKS}
        self.stale = 0

    def reset(self, pack: str, soc: float) -> None:
        self.monitors[pack].reset(soc)
        self.last_stamp[pack] = None

    def on_power(self, msg) -> list:
        """``msg``: a common.messages.PowerSample; returns the CollapseAlarm messages it completes."""
        from common.messages import CollapseAlarm

        newest = max((t for t in self.last_stamp.values() if t is not None), default=None)
        if newest is not None and msg.stamp <= newest:
            self.stale += 1  # replayed/foreign sample: would corrupt the windows
            return []
        out = []
        for pack, mon in self.monitors.items():
            src = getattr(msg, pack)
            prev = self.last_stamp[pack]
            dt = DT_NOMINAL_S if prev is None else (msg.stamp - prev) * 1e-9
            if not (0.0 < dt <= DT_MAX_S):
                dt = DT_NOMINAL_S
            self.last_stamp[pack] = msg.stamp
            res = mon.add(src.voltage, src.current, dt)
            if res is not None:
                out.append(CollapseAlarm(
                    stamp=msg.stamp, seq=0, pack=pack, window=res.window, feature=min(res.feature, 1e9),
                    output1=res.output1, output2=res.output2, gamma=self.gamma, alarm=res.alarm,
                    vt_alarm=res.vt_alarm, ct_alarm=res.ct_alarm, soc_cc=res.soc_cc, voltage=src.voltage,
                    model=self.model_name))
        return out


@dataclass
class TraceResult:
    ann_alarm_t: float | None
    ann_alarm_index: int | None
    output_max: float
    vt_alarm_t: float | None
    vt_alarm_index: int | None
    ct_alarm_t: float | None
    ct_alarm_index: int | None
    outputs: np.ndarray  # [W, 2]
    window_end: np.ndarray  # sample index of each window's last sample

    def as_json(self) -> dict:
        return {"ann": {"alarm_t": self.ann_alarm_t, "output_max": self.output_max},
                "vt": {"alarm_t": self.vt_alarm_t}, "ct": {"alarm_t": self.ct_alarm_t}}


def _first(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def detect_trace(detector: Detector, t: np.ndarray, v: np.ndarray, i: np.ndarray, capacity_ah: float = 6.6,
                 initial_soc: float = 1.0, gamma: float = GAMMA, vt_v: float = VT_V,
                 ct_soc: float = CT_SOC) -> TraceResult:
    """Algorithm 1 and the baselines over a whole trace at once (same decisions as :class:`PackMonitor`)."""
    s = detector.settings
    wv = trace_windows(v, s)
    wi = trace_windows(i, s)
    ends = window_starts(len(v), s) + s.window - 1
    if len(wv):
        _, out = detector.window_outputs(wv, wi)
    else:
        out = np.empty((0, 2))
    k_ann = _first(out[:, 0] >= gamma) if len(out) else None
    ann_idx = int(ends[k_ann]) if k_ann is not None else None
    vt_idx = _first(v < vt_v)
    # Coulomb counting with the sample spacing: the first sample's current counts over one nominal step
    dts = np.diff(t, prepend=t[0] - (t[1] - t[0] if len(t) > 1 else s.ts))
    soc_cc = initial_soc - np.cumsum(i * dts) / (3600.0 * capacity_ah)
    ct_idx = _first(soc_cc <= ct_soc)

    def at(ix: int | None) -> float | None:
        return None if ix is None else float(t[ix])

    return TraceResult(at(ann_idx), ann_idx, float(out[:, 0].max()) if len(out) else 0.0, at(vt_idx), vt_idx,
                       at(ct_idx), ct_idx, out, ends)


def alarm_class(soc_at_alarm: float | None, ta_high: float = 0.10, ta_low: float = 0.07) -> str:
    """FA above 10 % SOC, TA from 10 % down to 7 %, LA below 7 % or no alarm (thesis §4.1, models.md)."""
    if soc_at_alarm is None or soc_at_alarm < ta_low:
        return "LA"
    return "FA" if soc_at_alarm > ta_high else "TA"
