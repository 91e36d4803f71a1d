"""5-minute telemetry → hourly means with coverage (numpy only, no database).

The service calls this on ingest and the training CLI calls it on CSV files, so both see
exactly the same hours.

Derivations and details: docs/model.md, "Resampling".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controller.units import HOUR_S, STEP_S

CHANNELS: tuple[str, ...] = ("t_in_c", "t_out_c", "q_sol_wm2", "p_hp_kw", "p_bh_kw")
SLOTS_PER_HOUR = HOUR_S // STEP_S
DEFAULT_MIN_COVERAGE = 0.75


class ResampleError(ValueError):
    """Inputs of inconsistent shape or an invalid coverage threshold."""


@dataclass(frozen=True)
class HourlySeries:
    """Hourly means on a dense grid of H hours.

    Attributes
    ----------
    hour_ts : (H,) int64
        Start of each hour, UTC epoch seconds (multiples of 3600).
    values : (H, 5) float64
        Means in :data:`CHANNELS` order; NaN where the hour is missing.
    coverage : (H,) float64
        Distinct 5-minute slots present / 12, in [0, 1].
    n_samples : (H,) int64
        Distinct samples in the hour.
    missing : (H,) bool
        Coverage below the threshold.
    defrost : (H,) bool
        Any sample of the hour flagged as defrost.
    """

    hour_ts: NDArray[np.int64]
    values: NDArray[np.float64]
    coverage: NDArray[np.float64]
    n_samples: NDArray[np.int64]
    missing: NDArray[np.bool_]
    defrost: NDArray[np.bool_]

    def __len__(self) -> int:
        return int(self.hour_ts.shape[0])

    def channel(self, name: str) -> NDArray[np.float64]:
        """The (H,) column of one channel of :data:`CHANNELS`."""
        return self.values[:, CHANNELS.index(name)]


def _dedupe(
    ts: NDArray[np.int64], values: NDArray[np.float64], defrost: NDArray[np.bool_]
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
    # Sort by (ts, values..., defrost) so the kept row per timestamp does not depend on
    # arrival order; NaN sorts last in numpy, so it is deterministic too.
    keys = [defrost.astype(np.int64)] + [values[:, j] for j in reversed(range(values.shape[1]))]
    order = np.lexsort([*keys, ts])
    ts, values, defrost = ts[order], values[order], defrost[order]
    first = np.ones(ts.shape[0], dtype=bool)
    first[1:] = ts[1:] != ts[:-1]
    return ts[first], values[first], defrost[first]


def resample_hourly(
    ts_s: ArrayLike,
    values: ArrayLike,
    *,
    defrost: ArrayLike | None = None,
    min_coverage: float = DEFAULT_MIN_COVERAGE,
    start_hour_s: int | None = None,
    end_hour_s: int | None = None,
) -> HourlySeries:
    """Resample 5-minute samples to hourly means on a dense hour grid.

    Parameters
    ----------
    ts_s : (N,) int
        Sample timestamps, UTC epoch seconds, in any order, duplicates allowed.
    values : (N, 5) float
        Samples in :data:`CHANNELS` order (°C, °C, W/m², kW, kW).
    defrost : (N,) bool, optional
        Defrost flag per sample (default all False).
    min_coverage : float
        Coverage below which an hour is missing, in [0, 1] (default 0.75).
    start_hour_s, end_hour_s : int, optional
        Grid [start, end) in epoch seconds, floored to the hour; default from the hour of
        the first sample to the hour after the last. Samples outside are ignored.

    Returns
    -------
    HourlySeries
        H = (end − start) / 3600 hours, empty when there are no samples and no span.
    """
    ts = np.asarray(ts_s, dtype=np.int64).reshape(-1)
    vals = np.asarray(values, dtype=np.float64)
    if vals.ndim != 2 or vals.shape != (ts.shape[0], len(CHANNELS)):
        raise ResampleError(f"values must have shape ({ts.shape[0]}, 5), got {vals.shape}")
    flags = (
        np.zeros(ts.shape[0], dtype=bool)
        if defrost is None
        else np.asarray(defrost, dtype=bool).reshape(-1)
    )
    if flags.shape[0] != ts.shape[0]:
        raise ResampleError(f"defrost must have shape ({ts.shape[0]},), got {flags.shape}")
    if not 0.0 <= min_coverage <= 1.0:
        raise ResampleError(f"min_coverage must lie in [0, 1], got {min_coverage}")

    ts, vals, flags = _dedupe(ts, vals, flags)
    if start_hour_s is None:
        start = int(ts.min() // HOUR_S * HOUR_S) if ts.size else 0
    else:
        start = int(start_hour_s) // HOUR_S * HOUR_S
    if end_hour_s is None:
        end = int(ts.max() // HOUR_S * HOUR_S + HOUR_S) if ts.size else start
    else:
        end = -(-int(end_hour_s) // HOUR_S) * HOUR_S
    n_hours = max(0, (end - start) // HOUR_S)

    inside = (ts >= start) & (ts < start + n_hours * HOUR_S)
    ts, vals, flags = ts[inside], vals[inside], flags[inside]
    hour_idx = (ts - start) // HOUR_S

    n_samples = np.bincount(hour_idx, minlength=n_hours).astype(np.int64)
    sums = np.zeros((n_hours, len(CHANNELS)))
    np.add.at(sums, hour_idx, vals)
    slots = np.unique(ts // STEP_S)
    slot_counts = np.bincount((slots * STEP_S - start) // HOUR_S, minlength=n_hours)
    coverage = np.minimum(slot_counts / SLOTS_PER_HOUR, 1.0)
    defrost_h = np.zeros(n_hours, dtype=bool)
    np.logical_or.at(defrost_h, hour_idx, flags)

    missing = (coverage < min_coverage) | (n_samples == 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = sums / n_samples[:, None]
    means[missing] = np.nan
    return HourlySeries(
        hour_ts=start + HOUR_S * np.arange(n_hours, dtype=np.int64),
        values=means,
        coverage=coverage.astype(np.float64),
        n_samples=n_samples,
        missing=missing,
        defrost=defrost_h,
    )
