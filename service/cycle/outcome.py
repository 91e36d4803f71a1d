"""What one cycle did for one building and hour (:class:`CycleOutcome`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal


@dataclass(frozen=True)
class CycleOutcome:
    """What one cycle did for one building and hour (see docs of the interface)."""

    building_id: str
    hour_ts: int
    source: Literal["mpc", "fallback"]
    reason: str
    phases_s: dict[str, float]
    param_version: int | None
    learning: dict[str, Any]
    action: dict[str, Any] = field(repr=False)

    def action_json(self) -> dict[str, Any]:
        """The body GET /v1/buildings/{id}/action?at=hour_ts returns for this hour."""
        return dict(self.action)

    @property
    def total_s(self) -> float:
        return sum(self.phases_s.values())


__all__ = ["CycleOutcome"]
