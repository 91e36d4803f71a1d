"""Response models of ``GET …/savings`` (:mod:`service.savings` builds the body)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class SavingsFigures(BaseModel):
    bill_usd: float = Field(
        description="Energy at the hourly prices, plus w_d per local day's peak where w_d > 0."
    )
    energy_kwh: float
    backup_kwh: float
    discomfort_degc_h: float = Field(
        description="Hourly-mean indoor temperature against the target, less the comfort band."
    )


class SavingsRow(SavingsFigures):
    start: str = Field(description="ISO 8601 with the building's offset.")
    end: str
    baseline: SavingsFigures | None = Field(
        description="The previous controller on the same weather (estimated); null before "
        "bldgctl took over."
    )
    savings_usd: float | None
    savings_pct: float | None
    savings_pct_band: list[float] | None = Field(
        description="[lo, hi], 90 %; null when the model has no standard errors and there "
        "is no thermostat history to measure its error on."
    )


class SavingsPeriod(SavingsRow):
    phase: Literal["baseline_history", "controlled", "mixed"]
    coverage: float = Field(description="Share of the period's 5-minute slots with readings.")


class HistoryError(BaseModel):
    bias_pct: float
    scatter_pct: float
    days: int


class SavingsReport(BaseModel):
    building_id: str
    period: Literal["day", "month"]
    currency: Literal["USD"]
    method: str
    took_over_at: str | None = Field(description="The first hour of an MPC plan.")
    param_version: int
    bias_corrected: bool
    history_error: HistoryError | None = Field(
        description="The estimate's error on the thermostat history (daily bills)."
    )
    periods: list[SavingsPeriod]
    totals: SavingsRow = Field(description="Over the controlled hours of the window.")
