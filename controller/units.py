"""Units and time constants shared by the controller (and the service above it)."""

HOUR_S = 3600
"""Seconds in an hour: timestamps are integer UTC epoch seconds on an hourly grid."""

STEP_S = 300
"""Seconds in one telemetry sample (the gateway's 5-minute step)."""

__all__ = ["HOUR_S", "STEP_S"]
