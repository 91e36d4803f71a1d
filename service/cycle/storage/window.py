"""How much hourly history one building's cycle reads: the full look-back, or only the
recent hours a steady-state hour uses.

A steady-state hour (fitted, no initial recalibration due) uses, of the history:

* the online update's window: the newest ``cycle_online_window_h`` hours, plus the hour
  before them (:meth:`controller.learning.HourlyData.from_hourly_means` estimates each
  hour's starting temperature from it and the hour itself);
* the stuck-reading rule (:func:`service.cycle.storage.readings.stuck_hours_many`) over those
  hours, which looks at the whole run of equal hourly means an hour belongs to;
* the forecast's persistence: the same hour on the seven days before
  (:func:`service.repo.forecasts.persistence_span`, the newest 168 hours).

The x0, the stale-reading and jump rules and ``/params``' identifiability use the
5-minute samples of the last hours or the online window only, and the first fit, the
``waiting`` count of covered hours and the initial (re)calibration the whole history.
So a steady-state building reads the newest :func:`steady_history_h` hours: the window,
its boundary hour, :data:`STUCK_MARGIN_H` hours more for the stuck rule, and at least the
persistence's seven days (whose rows are read anyway). Any other building reads
``cycle_history_days``.

The stuck rule is exact on the short read unless a run of equal hourly means starts at
its first hour and reaches the online window (a reading frozen for more than
:data:`STUCK_MARGIN_H` hours before the window: the run may be longer, or its drivers may
have changed, before the read): :func:`ambiguous_runs` finds those buildings, and the
caller reads their full history instead.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from controller.units import HOUR_S
from service.core.settings import Settings
from service.db.models import Building
from service.repo.forecasts import PERSISTENCE_DAYS

STUCK_MARGIN_H = 24  # hours read before the window's boundary hour for the stuck rule


def needs_calibration(b: Building) -> bool:
    """The building's weights changed since its last calibration, or one is requested."""
    weights = (float(b.w_c), float(b.w_e), float(b.w_d))
    calibrated = (b.calibrated_w_c, b.calibrated_w_e, b.calibrated_w_d)
    return bool(b.calibration_needed) or calibrated != weights


def needs_full_history(b: Building, *, fitted: bool) -> bool:
    """Whether this hour may run a step that reads the whole history: the first fit (or
    the count of covered hours it waits for), or an initial-mode recalibration."""
    return not fitted or (b.calibration_mode == "initial" and needs_calibration(b))


def full_history_h(settings: Settings) -> int:
    """Hours of the full look-back (``cycle_history_days``)."""
    return settings.cycle.history_days * 24


def steady_history_h(settings: Settings) -> int:
    """Hours a steady-state hour reads (module docstring), at most the full look-back."""
    need = max(settings.cycle.online_window_h + 1 + STUCK_MARGIN_H, PERSISTENCE_DAYS * 24)
    return min(full_history_h(settings), need)


def history_starts(
    buildings: Mapping[str, Building],
    ids: Sequence[str],
    *,
    fitted: set[str],
    hour_ts: int,
    settings: Settings,
) -> dict[str, int]:
    """The first hour (epoch s) of each building's history read for the hour ``hour_ts``."""
    full = hour_ts - full_history_h(settings) * HOUR_S
    short = hour_ts - steady_history_h(settings) * HOUR_S
    return {b: full if needs_full_history(buildings[b], fitted=b in fitted) else short for b in ids}


def ambiguous_runs(
    t_in_c: NDArray[np.float64], missing: NDArray[np.bool_], *, needed_h: int
) -> NDArray[np.bool_]:
    """(B,) whether the run of equal covered hourly means that starts at hour 0 of each
    (B, H) series reaches the newest ``needed_h`` hours (then the stuck rule on these
    hours alone may differ from the rule on a longer series)."""
    nb, nh = missing.shape
    if nh == 0:
        return np.zeros(nb, dtype=bool)
    covered = ~missing
    same = covered[:, 1:] & covered[:, :-1] & (t_in_c[:, 1:] == t_in_c[:, :-1])
    # Length of the leading run: 1 + the number of leading ``same`` hours.
    broken = ~same
    first_break = np.where(broken.any(axis=1), broken.argmax(axis=1), nh - 1)
    length = 1 + first_break
    return covered[:, 0] & (length > nh - needed_h)


__all__ = [
    "STUCK_MARGIN_H",
    "ambiguous_runs",
    "full_history_h",
    "history_starts",
    "needs_calibration",
    "needs_full_history",
    "steady_history_h",
]
