"""Who is calling: the authenticated key's id, role and building scope."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Principal:
    """The authenticated caller: key id (public), role, building scope (None: all)."""

    key_id: str
    role: str
    building_id: str | None

    def may_access(self, building_id: str) -> bool:
        return self.building_id is None or self.building_id == building_id
