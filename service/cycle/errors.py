"""Typed failures of the hourly cycle; each becomes the stored reason of a fallback plan.

A cycle step that cannot go on raises one of these; the runner stores the comfort-schedule
fallback for the hour with ``str(exc)`` as its reason (a plain sentence for operators)
and logs it. Nothing else about the building's other hours, or other buildings, changes.
"""

from __future__ import annotations


class CycleError(Exception):
    """Base: a step of the cycle failed for this building and hour."""

    kind = "cycle-error"


class NotEnoughHistoryError(CycleError):
    """Too few covered hours for the first fit, and no parameters to plan with."""

    kind = "not-enough-history"


class NoModelError(CycleError):
    """No parameter version can be used for this hour."""

    kind = "no-model"


class FitError(CycleError):
    """The initial fit or a recalibration failed (unusable data or impossible physics)."""

    kind = "fit-failed"


class LearningRejectedError(CycleError):
    """The online update was rejected too often in a row while the model predicts badly."""

    kind = "learning-rejected"


class StaleTemperatureError(CycleError):
    """No indoor temperature recent enough to start the plan from."""

    kind = "no-fresh-temperature"


class ForecastMissingError(CycleError):
    """Neither a stored forecast nor persistence covers the planning horizon."""

    kind = "no-forecast"


class SolverError(CycleError):
    """The MPC failed, or returned non-finite values."""

    kind = "solver-failed"


class UnexpectedError(CycleError):
    """Any other exception of a cycle step (a bug or a database problem), logged in full."""

    kind = "internal-error"


class ImplausibleReadingError(CycleError):
    """The indoor readings are stale (stuck) or jump in a way no house can."""

    kind = "implausible-temperature"
