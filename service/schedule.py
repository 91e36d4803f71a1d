"""A building's stored comfort schedule (``buildings.comfort_schedule_c``, JSON) read by
local weekday and hour.

The column holds the wire form of :meth:`controller.model.schedule.ComfortSchedule.to_wire`: a
list of 24 setpoints (every day the same, as before weekly schedules existed, so no
migration is needed) or ``{"mon": [24], …, "sun": [24]}``. These helpers read it without
building a :class:`~controller.model.schedule.ComfortSchedule` on the hot paths (``/action``,
the fallback, the plan's targets).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.model.schedule import WEEKDAYS, ComfortSchedule


def schedule_value_c(raw: Any, weekday: int, hour: int) -> float:
    """The setpoint (°C) of local ``weekday`` (Monday = 0) and ``hour`` (0–23)."""
    if isinstance(raw, Mapping):
        return float(raw[WEEKDAYS[weekday % 7]][hour])
    return float(raw[hour])


def schedule_table_c(raw: Any) -> NDArray[np.float64]:
    """(7, 24) setpoints (°C) by local weekday (Monday = 0) and hour."""
    if isinstance(raw, Mapping):
        return np.asarray([raw[d] for d in WEEKDAYS], dtype=np.float64)
    return np.broadcast_to(np.asarray(raw, dtype=np.float64), (7, 24))


def schedule_of(raw: Any) -> ComfortSchedule:
    """The stored schedule as a :class:`~controller.model.schedule.ComfortSchedule`."""
    return ComfortSchedule.from_wire(raw)
