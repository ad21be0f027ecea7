"""[collapse_detector] section: the model, Algorithm 1's threshold and the VT/CT/KF baselines."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from common.config import StrictModel
from services.collapse_detector.detect import CT_SOC, GAMMA, VT_V


class CollapseConfig(StrictModel):
    model: Path | None = Field(default=None, description="weight file (.pt); default: the shipped model")
    gamma: float = Field(default=GAMMA, ge=0.0, le=1.0, description="threshold on ANN output 1 (thesis: 0.2)")
    capacity_ah: float = Field(default=6.6, gt=0.0, le=1000.0, description="rated pack capacity for CT (Table 4)")
    initial_soc: float = Field(default=1.0, ge=0.0, le=1.0,
                               description="SOC assumed for CT/KF until power/state reports the pack")
    vt_v: float = Field(default=VT_V, gt=0.0, le=100.0, description="VT baseline threshold (thesis: 22 V)")
    ct_soc: float = Field(default=CT_SOC, ge=0.0, le=1.0, description="CT baseline threshold (thesis: 10 %)")
