"""The ``[power_manager]`` section of the robot TOML (deploy/robot.toml), with the source of every default."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator

from common.config import StrictModel
from common.messages import Configuration, PackName
from models.battery import PACK_CAPACITY_AH
from models.fuel_cell import LOW_VOLTAGE_SHUTDOWN_V, STACK_CELLS
from models.fuel_cell_system import FuelCellSystemParams
from models.supercap import RATED_V
from services.power_manager.switchover import SwitchSettings


class PowerManagerConfig(StrictModel):
    configuration: Configuration = Field(default="battery", description="source configuration at start (§5.2)")
    override_saved_configuration: bool = Field(
        default=False, description="use `configuration` even if the state file saved another (set by --sources)")
    active_pack: PackName = Field(default="battery1", description="pack used first when no state is saved")
    state_dir: Path | None = Field(default=None, description="default $STATE_DIRECTORY, else ~/.local/state/hpr")

    # Packs: thesis Table 4 (6.6 Ah) and eq. 1 (C_c = 3600·C·f1·f2, f1 = f2 = 1 by default, docs/models.md).
    capacity_ah: float = Field(default=PACK_CAPACITY_AH, gt=0.0, le=1000.0)
    f1: float = Field(default=1.0, gt=0.0, le=2.0, description="cycle-number capacity factor (eq. 1)")
    f2: float = Field(default=1.0, gt=0.0, le=2.0, description="temperature capacity factor (eq. 1)")
    initial_soc: float | None = Field(
        default=None, ge=0.0, le=1.0,
        description="SOC of a pack with no saved state; None = estimate from its voltage (Chen model, docs/models.md)")
    initial_socs: dict[PackName, Annotated[float, Field(ge=0.0, le=1.0)]] = Field(
        default_factory=dict, description="per-pack SOC with no saved state (hpr up --initial-soc PACK=SOC)")
    present_min_v: float = Field(default=5.0, ge=0.0, le=60.0,
                                 description="a source reading below this is absent (MegaMoto 5 V minimum, Table 3)")
    backup_min_soc: float = Field(default=0.10, ge=0.0, le=1.0,
                                  description="backup below this is not switched to (CT threshold, docs/models.md)")

    # Sample plausibility: a pack current beyond the fuse is a sensor fault.
    fuse_a: float = Field(default=60.0, gt=0.0, le=500.0,
                          description="2 × MegaMoto 30 A surge (thesis Table 3): no source can deliver more")
    max_dt_s: float = Field(default=0.1, gt=0.0, le=10.0, description="cap on Δ of eq. 82 across a sample gap")

    # Fuel cell (thesis Table 5: Aerostak 200 W, 35 cells, 20 V low-voltage shutdown); supercap Table 6 (24 V).
    fc_cells: int = Field(default=STACK_CELLS, ge=1, le=1000)
    # the fuel-cell system's controller (the same datasheet figures as the plant's, docs/models.md "Fuel-cell
    # system"): its hydrogen count adds the controller and fan, the short circuits and the purges (eq. M14)
    fc_system: FuelCellSystemParams = Field(default_factory=FuelCellSystemParams)
    fc_min_v: float = Field(default=LOW_VOLTAGE_SHUTDOWN_V, ge=0.0, le=60.0)
    sc_rated_v: float = Field(default=RATED_V, gt=0.0, le=100.0)

    # Switch-over on a collapse alarm (thesis §5.3.2, Algorithm 1; VT/CT baselines docs/models.md).
    trigger: Literal["ann", "vt", "ct"] = "ann"
    debounce_count: int = Field(default=2, ge=1, le=100, description="consecutive alarmed windows (≈ 2 s each)")
    min_dwell_s: float = Field(default=2.0, ge=0.0, le=3600.0, description="minimum time between relay transitions")
    retry_holdoff_s: float = Field(default=5.0, ge=0.0, le=3600.0)
    max_retries: int = Field(default=3, ge=1, le=100)
    relay_timeout_s: float = Field(default=0.2, gt=0.0, le=10.0, description="relay feedback expected within 200 ms")
    confirm_timeout_s: float = Field(default=1.0, gt=0.0, le=60.0)
    confirm_samples: int = Field(default=3, ge=1, le=1000)
    confirm_current_a: float = Field(default=0.2, ge=0.0, le=100.0)
    bus_min_v: float = Field(default=20.0, ge=0.0, le=60.0,
                             description="healthy bus during switch-over (FC low-voltage shutdown 20 V, Table 5)")
    live_min_v: float = Field(default=5.0, ge=0.0, le=60.0,
                              description="a source this high can still feed the H-bridges (MegaMoto 5–28 V, Table 3)")

    # Outputs.
    state_period_s: float = Field(default=0.1, gt=0.0, le=60.0, description="power/state at 10 Hz")
    relay_resend_s: float = Field(default=1.0, gt=0.0, le=60.0)
    save_period_s: float = Field(default=2.0, gt=0.0, le=3600.0, description="wall seconds between state saves")
    save_soc_delta: float = Field(default=0.002, gt=0.0, le=1.0, description="save sooner once any SOC moved this much")
    lifetime_window_s: float = Field(default=600.0, gt=0.0, le=86400.0)
    lifetime_min_span_s: float = Field(default=30.0, ge=0.0, le=86400.0)
    lifetime_includes_backup: bool = Field(default=True, description="add the backup pack's charge at the same rate")

    @field_validator("initial_socs")
    @classmethod
    def _socs_in_range(cls, v: dict[str, float]) -> dict[str, float]:
        for pack, soc in v.items():
            if not 0.0 <= soc <= 1.0:
                raise ValueError(f"initial SOC of {pack} must lie in [0, 1] (got {soc})")
        return v

    def switch_settings(self) -> SwitchSettings:
        return SwitchSettings(relay_timeout_s=self.relay_timeout_s, confirm_timeout_s=self.confirm_timeout_s,
                              confirm_samples=self.confirm_samples, confirm_current_a=self.confirm_current_a,
                              bus_min_v=self.bus_min_v, live_min_v=self.live_min_v)
