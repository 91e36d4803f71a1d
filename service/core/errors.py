"""Typed errors of the service layer; the API maps each one to a problem response."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FieldError:
    """One invalid field: ``field`` is a path like ``samples[3].t_in_c``."""

    field: str
    rule: str

    def as_dict(self) -> dict[str, str]:
        return {"field": self.field, "rule": self.rule}


class ServiceError(Exception):
    """Base of the errors below."""


class NotFoundError(ServiceError):
    """The named object does not exist."""


class ConflictError(ServiceError):
    """The request contradicts stored state (e.g. a building id already taken)."""


class InvalidError(ServiceError):
    """Input that fails validation; ``errors`` names each field."""

    def __init__(self, detail: str, errors: list[FieldError] | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.errors = errors or []
