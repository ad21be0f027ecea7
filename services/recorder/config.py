"""[recorder] section: what is recorded where, chunking, flushing and splitting."""

from __future__ import annotations

from pydantic import Field, field_validator

from common.config import StrictModel


class RecorderConfig(StrictModel):
    """[recorder] section of the robot TOML (deploy/robot.toml)."""

    out: str = Field(default="recordings/{robot}-{utc}.mcap",
                     description="output file; {robot} and {utc} (YYYYmmddTHHMMSSZ) are filled in")
    keys: list[str] = Field(default_factory=lambda: ["hpr/**"], min_length=1)
    exclude: list[str] = Field(default_factory=list)
    chunk_kb: int = Field(default=1024, gt=0, le=64 * 1024, description="chunk size before compression")
    flush_period_s: float = Field(default=0.5, gt=0.0, le=1.0, description="chunk close + fsync period")
    split_size_mb: float = Field(default=0.0, ge=0.0, le=1e6, description="start a new file past this size (0: never)")
    split_duration_s: float = Field(default=0.0, ge=0.0, le=1e7,
                                    description="start a new file after this long (0: never)")
    fsync: bool = True
    foxglove: bool = True
    max_queue: int = Field(default=200_000, gt=0, le=10_000_000,
                           description="samples buffered before drops are counted")
    duration_s: float = Field(default=0.0, ge=0.0, le=1e9, description="stop after this long (0: until SIGTERM)")

    @field_validator("keys", "exclude")
    @classmethod
    def _valid_exprs(cls, v: list[str]) -> list[str]:
        import zenoh

        for expr in v:
            try:
                zenoh.KeyExpr(expr)
            except Exception:
                raise ValueError(f"{expr!r} is not a valid Zenoh key expression") from None
        return v
