"""Synthetic inputs for the power-manager tests (no plant): samples, relay states, alarms."""

from __future__ import annotations

from common.messages import CollapseAlarm, PowerSample, RelayState, SourceReading

MS = 1_000_000


def sample(t_ms: float, *, b1=(24.0, 0.0), b2=(24.5, 0.0), sc=(0.0, 0.0), fc=(0.0, 0.0), bus_v=None,
           load_a=None) -> PowerSample:
    """A PowerSample at t_ms with (voltage, current) per source; bus and load follow by default."""
    srcs = {"battery1": b1, "battery2": b2, "supercap": sc, "fuel_cell": fc}
    if load_a is None:
        load_a = sum(i for _v, i in srcs.values())
    if bus_v is None:
        bus_v = max(v for v, i in srcs.values() if i > 0) if any(i > 0 for _v, i in srcs.values()) else b1[0]
    return PowerSample(stamp=int(t_ms * MS), seq=0, bus_v=bus_v, load_a=load_a,
                       **{k: SourceReading(voltage=v, current=i) for k, (v, i) in srcs.items()})


def relays(t_ms: float, closed: set[str] | frozenset[str], faults: int = 0) -> RelayState:
    return RelayState(stamp=int(t_ms * MS), seq=0, faults=faults,
                      **{s: s in closed for s in ("battery1", "battery2", "supercap", "fuel_cell")})


def alarm(t_ms: float, pack: str = "battery1", *, ann=True, vt=False, ct=False, window: int = 0) -> CollapseAlarm:
    return CollapseAlarm(stamp=int(t_ms * MS), seq=0, pack=pack, window=window, feature=1.0, output1=0.9,
                         output2=0.1, gamma=0.3, alarm=ann, vt_alarm=vt, ct_alarm=ct, soc_cc=0.08, voltage=21.0)
