"""`--devices emulated`: the plant behind the serial-device emulators (services/sim/emulated_devices.py).

Instead of publishing io/* and gps/*, each step feeds

- the emulated Arduino Mega (io_bridge protocol on a pty): cumulative encoder counts of the true
  wheel angles (io_bridge calibration: 4096 counts/rev), the 12 raw ADC counts of the true source
  voltages/currents through the same sensor models and noise as the bus mode (sensors.Adc), and the
  actual relay contacts (a stuck relay reports its real state);
- the emulated MIDG II (mBin on a pty): NAV_PV (LLA, the noisy simulated fix) and NAV_SENSOR
  (yaw clockwise from North = 90° − θ) at the GPS rate, GPS_PV and STATUS (INS mode 7) at 1 Hz;
  during a GPS outage NAV_PV is flagged invalid and GPS_PV has no fix.

Commands come back from the emulated Arduino: MOTOR (duty 0…1 and direction per side) becomes the
armature voltage duty·dir·V_bus (the MegaMoto chops the bus), RELAYS (bit mask S1…S4) the relay
command. Run ``io_bridge`` against ``arduino_path`` and ``gps`` against ``midg_path``; in lockstep
the sim waits (bounded) for the next MOTOR frame after each sensor frame.
"""

from __future__ import annotations

import math
import threading

from services.sim.plant import Plant, PlantOutputs
from services.sim.sensors import ADC_CHANNELS


def send_midg(midg, plant: Plant, out: PlantOutputs, status_every: int) -> None:
    """What the MIDG II sends after one plant step: NAV_PV and NAV_SENSOR at the GPS rate, GPS_PV and
    STATUS every ``status_every`` steps (nothing in a brown-out: it is powered from the bus)."""
    g = out.gps
    if g is None or out.brownout:
        return
    t_ms = out.step * int(round(plant.dt * 1000))
    valid = g.valid
    th = out.theta_rad
    v = 0.5 * plant.body.p.wheel_radius_m * (out.omega_left + out.omega_right)
    vel = (v * math.cos(th), v * math.sin(th), 0.0)
    lat, lon, alt = (g.lat_deg, g.lon_deg, g.alt_m)
    midg.send_nav_pv(t_ms, lat, lon, alt, vel, pos_valid=valid, vel_valid=valid)
    yaw_deg = (90.0 - math.degrees(out.yaw_rad)) % 360.0
    if out.yaw_valid:
        midg.send_nav_sensor(t_ms, yaw_deg if yaw_deg <= 180.0 else yaw_deg - 360.0)
    if out.step % status_every == 0:
        midg.send_gps_pv(t_ms, lat, lon, alt, vel, satellites=g.satellites if valid else 0,
                         fix_type=g.fix_type, fix_valid=valid, pdop=g.pdop, pos_acc_m=g.accuracy_m)
        midg.send_status(t_ms, mode=7)


class DevicesBridge:
    def __init__(self, plant: Plant, cfg, calibration, arduino_link: str | None = None,
                 midg_link: str | None = None) -> None:
        from services.io_bridge.calibration import encoder_counts
        from services.sim.emulated_devices import EmulatedArduino, EmulatedMidg

        self.plant = plant
        self.cal = calibration
        self._encoder_counts = encoder_counts
        self._lock = threading.Condition()
        self._duty = (0.0, 1, 0.0, 1)
        self._motor_frames = 0
        self._relay_mask: int | None = None
        r = plant.relays
        mask = (1 if r[0] else 0) | (2 if r[1] else 0) | (4 if r[2] else 0) | (8 if r[3] else 0)
        self.arduino = EmulatedArduino(on_motor=self._on_motor, on_relays=self._on_relays, calibration=calibration,
                                       symlink=arduino_link or cfg.arduino_link,
                                       initial_relays=mask)
        self.midg = EmulatedMidg(symlink=midg_link or cfg.midg_link, enu_origin=plant.frame)
        self._pins = [getattr(calibration.channels, name).adc for name in ADC_CHANNELS]
        self._enc = (0, 0)
        self._status_every = max(1, round(1.0 / plant.dt))

    @property
    def arduino_path(self) -> str:
        return self.arduino.path

    @property
    def midg_path(self) -> str:
        return self.midg.path

    # --- commands (emulator reader thread) -----------------------------------------------------
    def _on_motor(self, duty_l: float, dir_l: int, duty_r: float, dir_r: int) -> None:
        with self._lock:
            self._duty = (duty_l, dir_l, duty_r, dir_r)
            self._motor_frames += 1
            self._lock.notify_all()

    def _on_relays(self, mask: int) -> None:
        with self._lock:
            self._relay_mask = mask

    def motor_frames(self) -> int:
        with self._lock:
            return self._motor_frames

    def wait_motor(self, after: int, timeout: float) -> bool:
        with self._lock:
            return self._lock.wait_for(lambda: self._motor_frames > after, timeout)

    def volts(self) -> tuple[float, float]:
        """Armature voltages from the applied duty: the MegaMoto switches the bus (last step's V_bus)."""
        with self._lock:
            dl, sl, dr, sr = self._duty
        v = self.plant.bus_v
        return dl * sl * v, dr * sr * v

    def take_relays(self) -> tuple[bool, bool, bool, bool] | None:
        with self._lock:
            mask, self._relay_mask = self._relay_mask, None
        if mask is None:
            return None
        return bool(mask & 1), bool(mask & 2), bool(mask & 4), bool(mask & 8)

    # --- sensors -------------------------------------------------------------------------------
    def feed(self, out: PlantOutputs) -> None:
        plant = self.plant
        t_ms = out.step * int(round(plant.dt * 1000))
        el, er = plant.encoders
        cl, cr = self._encoder_counts(self.cal.encoders, el.angle, er.angle)
        # a failed encoder stops counting (its cumulative count holds)
        self._enc = (self._enc[0] if el.failed else cl, self._enc[1] if er.failed else cr)
        values = (out.pack_v[0], out.pack_v[1], out.sc_v, out.fc_v, out.pack_i[0], out.pack_i[1], out.sc_i,
                  out.fc_i, out.bus_v, out.load_a, abs(out.motor_left_a), abs(out.motor_right_a))
        by_name = plant.adc.read_counts(values)  # the Arduino is USB-powered: it measures in a brown-out too
        counts = [0] * 16
        for name, pin in zip(ADC_CHANNELS, self._pins, strict=True):
            if pin < 16:
                counts[pin] = by_name[name]
        from services.io_bridge.protocol import N_ADC

        r = out.relays
        mask = (1 if r[0] else 0) | (2 if r[1] else 0) | (4 if r[2] else 0) | (8 if r[3] else 0)
        self.arduino.send_sensors(self._enc[0], self._enc[1], counts[:N_ADC], relays=mask, t_ms=t_ms)
        send_midg(self.midg, plant, out, self._status_every)

    def close(self) -> None:
        self.arduino.close()
        self.midg.close()
