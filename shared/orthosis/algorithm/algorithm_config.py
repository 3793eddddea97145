"""Every tunable constant of the algorithm, with the paper's values (or our documented choice)
as defaults. One validated, immutable, JSON-serialisable object per device."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

TICK_RATE_HZ = 100.0
TICK_PERIOD_NS = 10_000_000


class Thresholds(BaseModel):
    """Per-class thresholds L^R, L^O, L^C on the ensemble probability (paper, Sec. IV).

    The paper gives no values; 0.5 is our default (docs/algorithm.md): the ensemble output
    must carry more than half the total mass for the intent to change.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    relax: float = Field(0.5, ge=0.0, le=1.0)
    open: float = Field(0.5, ge=0.0, le=1.0)
    close: float = Field(0.5, ge=0.0, le=1.0)

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.relax, self.open, self.close)


class OracleSettings(BaseModel):
    """Disagreement oracle and ensemble correction constants (paper, Sec. V)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    confident_entropy: float = Field(0.2, ge=0.0, le=1.0, description="E < this: confident")
    unconfident_entropy: float = Field(0.8, ge=0.0, le=1.0, description="E > this: unconfident")
    correction_entropy: float = Field(
        0.6, ge=0.0, le=1.0, description="learners with E < this form the ensemble output"
    )
    pool_size: int = Field(200, ge=1, le=1_000_000, description="pooled samples per update")

    @model_validator(mode="after")
    def _ordered(self) -> OracleSettings:
        if self.confident_entropy > self.unconfident_entropy:
            raise ValueError(
                f"confident_entropy ({self.confident_entropy}) must not exceed "
                f"unconfident_entropy ({self.unconfident_entropy})"
            )
        return self


class AlgorithmConfig(BaseModel):
    """All run-time settings of the streaming step."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    thresholds: Thresholds = Thresholds()
    oracle: OracleSettings = OracleSettings()
    adapt: bool = Field(True, description="run the oracle and update learners (DSSM)")
    median_window_s: float = Field(0.25, gt=0.0, le=10.0)
    covariance_regularisation: float = Field(
        1e-6, ge=0.0, le=1e-6, description="ridge added to each covariance before inversion"
    )
    tick_rate_hz: float = Field(TICK_RATE_HZ, gt=0.0)

    @property
    def median_window_samples(self) -> int:
        """Samples in [T - window, T], both ends included: 26 at 0.25 s and 100 Hz."""
        return round(self.median_window_s * self.tick_rate_hz) + 1
