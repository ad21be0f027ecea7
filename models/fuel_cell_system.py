"""The fuel-cell SYSTEM around the stack: controller cycles, parasitic load, hydrogen supply (docs/models.md).

A Horizon/Aerostak-class stack does not run bare. Its controller (docs/models.md "Fuel-cell system"):

- starts the stack: for ``startup_s`` after it is connected (S4 closed) the stack delivers nothing
  and the packs carry the bus;
- short-circuits the stack for ``short_circuit_s`` every ``short_circuit_period_s`` (membrane
  conditioning): during the short the stack delivers nothing to the bus (its isolation blocks) and
  passes ``short_circuit_a`` through the short, which consumes hydrogen;
- purges the anode every ``purge_period_s``: each purge vents ``purge_loss_fraction`` of the
  hydrogen consumed since the previous purge;
- powers itself and the stack's fan from the stack: P_aux = controller_w + fan_w, a current
  P_aux/V the stack carries on top of what it gives the bus;
- shuts the stack down below 20 V (Table 5) and when the supply pressure falls below the stack's
  0.55 bar minimum (Table 5).

The hydrogen supply is a compressed cylinder (pressure ∝ remaining mass, ideal gas) or a metal-hydride
canister (a flat plateau pressure that falls to zero over the last ``knee_fraction``). Hydrogen use
is Faraday's law on the stack current (``models.coulomb.hydrogen_g_per_coulomb``, 35 cells) plus
the purge losses.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from common.config import StrictModel
from models.coulomb import H2_G_PER_MOL, hydrogen_grams

MIN_H2_BAR = 0.55  # thesis Table 5: Aerostak minimum hydrogen pressure
STP_LITRES_PER_MOL = 22.414  # ideal-gas molar volume at 0 °C, 1.01325 bar ("standard litres", docs/models.md)


def grams_from_standard_litres(litres: float) -> float:
    """M7: mass of H2 in ``litres`` standard litres (0 °C, 1 atm): L / 22.414 L/mol · 2.01588 g/mol [g]."""
    return litres / STP_LITRES_PER_MOL * H2_G_PER_MOL


class HydrogenSupplyParams(StrictModel):
    """Hydrogen store feeding the stack (the thesis names none; docs/models.md "Fuel-cell system")."""

    kind: str = Field(default="cylinder", pattern=r"^(cylinder|hydride)$")
    capacity_g: float | None = Field(default=None, gt=0.0, le=10_000.0,
                                     description="usable H2 mass; give this or capacity_sl (default 50 g)")
    capacity_sl: float | None = Field(default=None, gt=0.0, le=100_000.0,
                                      description="the same in standard litres (0 °C, 1 atm)")
    initial_fraction: float = Field(default=1.0, ge=0.0, le=1.0, description="fill at the start")
    full_pressure_bar: float = Field(default=300.0, gt=0.0, le=1000.0,
                                     description="cylinder: pressure when full (300 bar composite cylinder)")
    plateau_bar: float = Field(default=10.0, gt=0.0, le=100.0,
                               description="hydride: plateau pressure at room temperature")
    knee_fraction: float = Field(default=0.1, gt=0.0, le=1.0,
                                 description="hydride: below this fill the pressure falls linearly to 0")

    @model_validator(mode="after")
    def _one_capacity(self) -> HydrogenSupplyParams:
        if self.capacity_g is not None and self.capacity_sl is not None:
            raise ValueError("give capacity_g or capacity_sl, not both")
        return self

    @property
    def grams(self) -> float:
        """Capacity in grams (from capacity_sl if that is given; 50 g by default)."""
        if self.capacity_sl is not None:
            return grams_from_standard_litres(self.capacity_sl)
        return 50.0 if self.capacity_g is None else self.capacity_g


def supply_pressure_bar(remaining_g: float, p: HydrogenSupplyParams) -> float:
    """M5: supply pressure at ``remaining_g`` of hydrogen left [bar].

    Cylinder: ideal gas at constant temperature, p = p_full·m/m_full. Hydride: the plateau pressure
    down to ``knee_fraction`` of the capacity, then linear to 0 at empty.
    """
    f = remaining_g / p.grams if remaining_g > 0.0 else 0.0
    if p.kind == "cylinder":
        return p.full_pressure_bar * f
    return p.plateau_bar if f >= p.knee_fraction else p.plateau_bar * f / p.knee_fraction


def residual_grams(p: HydrogenSupplyParams, min_bar: float = MIN_H2_BAR) -> float:
    """Hydrogen left in the supply when its pressure reaches ``min_bar`` (eq. M5 inverted) [g]."""
    if p.kind == "cylinder":
        return p.grams * min_bar / p.full_pressure_bar
    return p.grams * p.knee_fraction * min(1.0, min_bar / p.plateau_bar)


def usable_grams(p: HydrogenSupplyParams, min_bar: float = MIN_H2_BAR) -> float:
    """Hydrogen that can be drawn before the supply pressure falls below ``min_bar`` [g]."""
    return max(0.0, p.grams * p.initial_fraction - residual_grams(p, min_bar))


class FuelCellSystemParams(StrictModel):
    """Controller behaviour of a Horizon/Aerostak-class system (datasheet-style; docs/models.md)."""

    startup_s: float = Field(default=30.0, ge=0.0, le=600.0,
                             description="from S4 closed to power on the bus (datasheet: within ~30 s)")
    short_circuit_period_s: float = Field(default=10.0, gt=0.0, le=3600.0, description="one short every 10 s")
    short_circuit_s: float = Field(default=0.1, ge=0.0, le=5.0, description="100 ms short (0: off)")
    short_circuit_a: float = Field(default=14.0, ge=0.0, le=100.0,
                                   description="current through the short (the end of the tabulated curve)")
    purge_period_s: float = Field(default=10.0, gt=0.0, le=3600.0, description="anode purge every 10 s")
    purge_loss_fraction: float = Field(default=0.03, ge=0.0, le=0.5,
                                       description="H2 vented per purge / H2 consumed since the last")
    controller_w: float = Field(default=1.5, ge=0.0, le=50.0, description="controller electronics and valves")
    fan_w: float = Field(default=2.0, ge=0.0, le=50.0, description="cathode air / cooling fan")
    min_h2_bar: float = Field(default=MIN_H2_BAR, gt=0.0, le=10.0, description="Table 5: 0.55 bar")

    @model_validator(mode="after")
    def _short_fits(self) -> FuelCellSystemParams:
        if self.short_circuit_s >= self.short_circuit_period_s:
            raise ValueError("short_circuit_s must be shorter than short_circuit_period_s")
        return self

    @property
    def aux_w(self) -> float:
        """Parasitic power the stack supplies to its own controller and fan [W]."""
        return self.controller_w + self.fan_w


FC_SENSOR_FLOOR_A = 0.25  # 5σ of a 20 A LEM channel's ≈ 0.05 A noise (docs/models.md "Sensors"): below it, no current


def system_hydrogen_g(bus_a: float, bus_v: float, dt_s: float, p: FuelCellSystemParams, cells: int,
                      floor_a: float = FC_SENSOR_FLOOR_A) -> float:
    """M14: H2 the running system uses while it gives the bus ``bus_a`` at ``bus_v`` for ``dt_s`` [g], from what
    a bus-side sensor sees: Faraday (M1) on the stack current — the bus's share, the controller and fan
    ((controller_w + fan_w)/V) and the short circuits' average (short_circuit_a·short_circuit_s/period) — plus
    the purges' share (M6, purge_loss_fraction of it). Nothing while the stack gives the bus nothing (off,
    shorted, starting: the start-up's few grams are left out), i.e. below the sensor's noise ``floor_a``."""
    if bus_a <= floor_a or bus_v <= 0.0:
        return 0.0
    i_stack = (bus_a + (p.controller_w + p.fan_w) / bus_v
               + p.short_circuit_a * p.short_circuit_s / p.short_circuit_period_s)
    return hydrogen_grams(i_stack, dt_s, cells) * (1.0 + p.purge_loss_fraction)


def purge_loss_g(consumed_since_purge_g: float, p: FuelCellSystemParams) -> float:
    """M6: hydrogen vented by one purge: purge_loss_fraction × the H2 consumed since the previous purge [g]."""
    return p.purge_loss_fraction * consumed_since_purge_g

