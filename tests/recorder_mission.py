"""A synthetic but physically consistent mission for the recorder/replay/report tests and benchmark.

The robot (r = 0.09 m, L = 0.59 m, thesis Table 1, ``models.robot``) drives a circle of radius R
at v, so the wheel speeds are (v ± ωL/2)/r with ω = v/R (eq. 58–59). Sources are in passive
parallel (every source sits at the bus voltage) and their currents add up to the load current
exactly, so the report's energy per source must sum to the load energy. The primary pack starts
near 10 % SOC and is Coulomb-counted (eq. 82) from 6.6 Ah (thesis Table 4); its terminal voltage
is the Chen & Rincón-Mora pack at rest, E_o − R_s·I (``models.battery.quasi_static_voltage``).
When its SOC falls below 10 % the synthetic detector raises the alarm and the power manager
switches to the backup pack (power/events "switch_over").
The lockstep order of the simulator is kept: sim/clock, GPS, io/power, io/relays, io/wheels, then
motion/cmd and motion/state.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

from common import keys
from common import messages as m
from common.geodesy import DEFAULT_ORIGIN
from models.battery import DEFAULT_PACK, quasi_static_voltage
from models.coulomb import SECONDS_PER_HOUR, soc_step
from models.robot import CONTROL_PERIOD_S, ENCODER_COUNTS_PER_REV, WHEEL_RADIUS_M, WHEEL_SEPARATION_M

WHEEL_R = WHEEL_RADIUS_M
TRACK_L = WHEEL_SEPARATION_M
CAPACITY_C = DEFAULT_PACK.capacity_as  # eq. 1 for the Table 4 pack
DT = CONTROL_PERIOD_S


@dataclass
class Truth:
    """What the generator knows exactly (for the tests)."""

    duration_s: float = 0.0
    distance_m: float = 0.0
    cross_track_rms_m: float = 0.0
    charge_ah: dict | None = None
    energy_wh: dict | None = None
    load_wh: float = 0.0
    switch_over_s: float | None = None
    soc_start: dict | None = None
    soc_end: dict | None = None
    count: int = 0


def mission(duration_s: float = 40.0, robot: str = "r1", radius_m: float = 5.0, speed_m_s: float = 0.5,
            soc1: float = 0.1015, configuration: str = "battery+sc+fc", t0_ns: int = 0,
            truth: Truth | None = None) -> Iterator[tuple[str, m.Message]]:
    """``(key, message)`` in publication order, stamps from ``t0_ns`` at 10 ms per step."""
    truth = truth if truth is not None else Truth()
    steps = int(round(duration_s / DT))
    omega = speed_m_s / radius_m
    soc = {"battery1": soc1, "battery2": 1.0}
    energy = {s: 0.0 for s in m.SOURCES}
    charge = {s: 0.0 for s in m.SOURCES}
    truth.charge_ah, truth.energy_wh = charge, energy
    truth.soc_start = dict(soc)
    active = "battery1"
    alarm = {"battery1": False, "battery2": False}
    vt = dict(alarm)
    ct = dict(alarm)
    fc_i = 0.0
    k_fc = DT / 3.0  # fuel-cell current first-order lag, τ ≈ 3 s (docs/models.md "PEM fuel cell")
    use_sc = "sc" in configuration
    use_fc = "fc" in configuration
    seqs: dict[str, int] = {}
    sq_ct = 0.0

    def key(topic: keys.Topic, **params: str) -> str:
        return topic.key(robot, **params)

    def nxt(k: str) -> int:
        seqs[k] = seqs.get(k, -1) + 1
        return seqs[k]

    wps = [m.Waypoint(e_m=radius_m * math.sin(a), n_m=radius_m * (1 - math.cos(a)))
           for a in (2 * math.pi * i / 36 for i in range(37))]
    kk = key(keys.MISSION)
    yield kk, m.MissionPath(stamp=t0_ns, seq=nxt(kk), name="circle", waypoints=wps, speed_m_s=speed_m_s)
    prev_relays = None
    for k in range(steps):
        t = k * DT
        stamp = t0_ns + int(round(t * 1e9))
        ramp = min(1.0, t / 2.0)  # 2 s acceleration
        v = speed_m_s * ramp
        s_path = speed_m_s * (t - 1.0) if t >= 2.0 else speed_m_s * t * t / 4.0  # ∫v dt
        theta = s_path / radius_m
        lateral = 0.05 * math.sin(0.7 * t)  # the robot weaves ±5 cm about the path
        ref_x, ref_y = radius_m * math.sin(theta), radius_m * (1 - math.cos(theta))
        x = ref_x - lateral * math.sin(theta)
        y = ref_y + lateral * math.cos(theta)
        w_r = (v + omega * ramp * TRACK_L / 2) / WHEEL_R
        w_l = (v - omega * ramp * TRACK_L / 2) / WHEEL_R
        kk = key(keys.SIM_CLOCK)
        yield kk, m.Clock(stamp=stamp, seq=nxt(kk), step=k, dt_s=DT, lockstep=True)
        if k % 20 == 0:  # GPS at 5 Hz
            lat, lon, alt = DEFAULT_ORIGIN.enu_to_lla(x, y, 0.0)
            for topic, msg in (
                (keys.GPS_FIX, m.GpsFix(stamp=stamp, seq=0, lat_deg=lat, lon_deg=lon, alt_m=alt, fix_type=3,
                                        satellites=9, pdop=1.3, valid=True, source="sim", accuracy_m=1.5)),
                (keys.GPS_ENU, m.EnuPosition(stamp=stamp, seq=0, e_m=x, n_m=y, u_m=0.0, valid=True,
                                             origin_lat_deg=DEFAULT_ORIGIN.lat0_deg,
                                             origin_lon_deg=DEFAULT_ORIGIN.lon0_deg, origin_alt_m=0.0)),
                (keys.GPS_HEADING, m.Heading(stamp=stamp, seq=0, yaw_rad=theta, valid=True)),
            ):
                kk = key(topic)
                msg.seq = nxt(kk)
                yield kk, msg
        # Power: load from the motors; FC lags, SC takes the acceleration transient, battery the rest.
        load = 1.2 + 0.12 * (abs(w_l) + abs(w_r)) + (2.5 if t < 2.0 else 0.0)
        fc_target = min(0.6 * load, 3.0) if use_fc else 0.0
        fc_i += k_fc * (fc_target - fc_i)
        sc_i = (2.0 if t < 2.0 else -0.3 * math.exp(-(t - 2.0) / 3.0)) if use_sc else 0.0
        batt_i = load - fc_i - sc_i
        bus_v = quasi_static_voltage(soc[active], batt_i)
        cur = {"battery1": batt_i if active == "battery1" else 0.0,
               "battery2": batt_i if active == "battery2" else 0.0, "supercap": sc_i, "fuel_cell": fc_i}
        volts = {"battery1": bus_v if active == "battery1" else quasi_static_voltage(soc["battery1"], 0.0),
                 "battery2": bus_v if active == "battery2" else quasi_static_voltage(soc["battery2"], 0.0),
                 "supercap": bus_v if use_sc else 0.0, "fuel_cell": bus_v if use_fc else 0.0}
        readings = {s: m.SourceReading(voltage=volts[s], current=cur[s]) for s in m.SOURCES}
        for s in m.SOURCES:
            if k > 0:
                charge[s] += cur[s] * DT / SECONDS_PER_HOUR
                energy[s] += cur[s] * readings[s].voltage * DT / SECONDS_PER_HOUR
        if k > 0:
            truth.load_wh += bus_v * load * DT / SECONDS_PER_HOUR
        kk = key(keys.POWER)
        yield kk, m.PowerSample(stamp=stamp, seq=nxt(kk), bus_v=bus_v, load_a=load, **readings,
                                motor_left_a=0.06 * abs(w_l), motor_right_a=0.06 * abs(w_r))
        relays = (active == "battery1", active == "battery2", use_sc, use_fc)
        if k % 10 == 0 or relays != prev_relays:
            kk = key(keys.RELAYS)
            yield kk, m.RelayState(stamp=stamp, seq=nxt(kk), battery1=relays[0], battery2=relays[1],
                                   supercap=relays[2], fuel_cell=relays[3])
            prev_relays = relays
        kk = key(keys.WHEELS)
        yield kk, m.WheelSpeeds(stamp=stamp, seq=nxt(kk), left_rad_s=w_l, right_rad_s=w_r,
                                left_counts=round(w_l * DT * ENCODER_COUNTS_PER_REV / (2 * math.pi)),
                                right_counts=round(w_r * DT * ENCODER_COUNTS_PER_REV / (2 * math.pi)), dt_s=DT, step=k)
        kk = key(keys.MOTOR_CMD)
        yield kk, m.MotorCommand(stamp=stamp, seq=nxt(kk), left_v=w_l / 0.81, right_v=w_r / 0.81,
                                 answers_seq=k, answers_step=k)
        noise = 0.08 * math.sin(37.0 * t)
        kk = key(keys.MOTION_STATE)
        yield kk, m.MotionState(stamp=stamp, seq=nxt(kk), controller="gpc", mode="driving", left_ref=w_l,
                                right_ref=w_r, left_meas=w_l + noise, right_meas=w_r - noise,
                                left_est=w_l + 0.2 * noise, right_est=w_r - 0.2 * noise, left_v=w_l / 0.81,
                                right_v=w_r / 0.81, x_m=x, y_m=y, theta_rad=theta, ref_x_m=ref_x, ref_y_m=ref_y,
                                cross_track_m=abs(lateral), distance_m=s_path,
                                progress=min(1.0, s_path / (2 * math.pi * radius_m)))
        sq_ct += lateral ** 2
        # Coulomb counting (eq. 82) on the packs.
        for p in m.PACKS:
            soc[p] = soc_step(soc[p], cur[p], DT, CAPACITY_C)
        if k % 10 == 0:
            rate = batt_i / CAPACITY_C  # SOC per s
            life = soc["battery1"] + soc["battery2"]
            kk = key(keys.POWER_STATE)
            yield kk, m.PowerState(
                stamp=stamp, seq=nxt(kk), configuration=configuration, active_pack=active,
                **{p: m.SourceState(present=True, connected=active == p, voltage=readings[p].voltage, current=cur[p],
                                    soc=soc[p], charge_ah=charge[p], energy_wh=energy[p]) for p in m.PACKS},
                supercap=m.SourceState(present=use_sc, connected=use_sc, voltage=readings["supercap"].voltage,
                                       current=sc_i, energy_wh=energy["supercap"]),
                fuel_cell=m.SourceState(present=use_fc, connected=use_fc, voltage=readings["fuel_cell"].voltage,
                                        current=fc_i, energy_wh=energy["fuel_cell"]),
                bus_v=bus_v, lifetime_h=life / rate / SECONDS_PER_HOUR if rate > 0 else None)
        if k % 199 == 198:  # one detector window (N − 1 samples, docs/models.md "collapse detection")
            for p in m.PACKS:
                out1 = 1.0 / (1.0 + math.exp(min(50.0, (soc[p] - 0.0995) * 3000.0)))
                alarm[p] = alarm[p] or out1 > 0.2
                vt[p] = vt[p] or (p == active and bus_v < 22.0)
                ct[p] = ct[p] or soc[p] < 0.1
                kk = key(keys.COLLAPSE, pack=p)
                yield kk, m.CollapseAlarm(stamp=stamp, seq=nxt(kk), pack=p, window=k // 199, feature=0.4 + out1,
                                          output1=out1, output2=1.0 - out1, gamma=0.2, alarm=alarm[p],
                                          vt_alarm=vt[p], ct_alarm=ct[p], soc_cc=max(0.0, soc[p]),
                                          voltage=readings[p].voltage)
            if alarm["battery1"] and active == "battery1":
                active = "battery2"
                truth.switch_over_s = t
                kk = key(keys.POWER_EVENTS)
                yield kk, m.Event(stamp=stamp, seq=nxt(kk), service="power_manager", level="warning",
                                  kind="switch_over", text="collapse alarm on battery1: switching to battery2",
                                  data={"from": "battery1", "to": "battery2"})
    truth.duration_s = (steps - 1) * DT
    truth.distance_m = speed_m_s * ((steps - 1) * DT - 1.0)
    truth.cross_track_rms_m = math.sqrt(sq_ct / steps)
    truth.soc_end = dict(soc)
    truth.count = sum(n + 1 for n in seqs.values())
