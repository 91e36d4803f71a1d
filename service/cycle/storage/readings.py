"""Plausibility of the indoor readings a plan starts from.

A thermostat that stopped updating (the same value to the last digit for hours) or a
sensor that jumps faster than any house can heat or cool would start the MPC from a
temperature that is not the room's. Such an hour falls back to the comfort schedule
with the reason, rather than trusting the reading.

Rules, on the samples of the last :data:`WINDOW_S` before the hour:

* *stuck*: at least :data:`STUCK_S` of samples, spanning that long, all with exactly
  the same ``t_in_c`` while the heating or the weather changed (real rooms move by a
  resolution step within hours when anything drives them);
* *jump*: in the last two hours, two consecutive samples at most 30 minutes apart
  whose indoor temperatures differ by more than ``max(JUMP_C, RATE_C_PER_H · Δt)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from itertools import pairwise

import numpy as np
from numpy.typing import NDArray

from controller.resample import HourlySeries
from service.core.timeutil import iso
from service.repo.telemetry import Sample

WINDOW_S = 6 * 3600
STUCK_S = 6 * 3600 - 15 * 60  # six hours of samples, allowing for a late first one
JUMP_C = 3.0
RATE_C_PER_H = 8.0
JUMP_WINDOW_S = 2 * 3600  # a jump older than this no longer affects the start state
_GAP_S = 30 * 60


def stuck_hours(series: HourlySeries) -> NDArray[np.bool_]:
    """(H,) hours inside a stuck run: the *stuck* rule on hourly means. At least
    ``STUCK_S`` of consecutive covered hours with exactly the same mean ``t_in_c`` while
    the weather or the heating changed (a frozen reading gives the same mean every hour).
    """
    power = series.channel("p_hp_kw") + series.channel("p_bh_kw")
    return stuck_hours_many(
        series.channel("t_in_c")[None], series.channel("t_out_c")[None], power[None],
        series.missing[None],
    )[0]  # fmt: skip


def stuck_hours_many(
    t_in_c: NDArray[np.float64],
    t_out_c: NDArray[np.float64],
    power_kw: NDArray[np.float64],
    missing: NDArray[np.bool_],
) -> NDArray[np.bool_]:
    """:func:`stuck_hours` of B series at once, arrays (B, H); vectorised over both.

    A run is a maximal stretch of covered hours whose mean ``t_in_c`` equals the previous
    hour's exactly (equality is transitive, so every hour equals the run's first). It is
    stuck when it spans at least ``STUCK_S`` and its drivers, (outdoor °C to 0.1, power
    kW to 0.01), are not all the same: some hour's drivers differ from the previous
    hour's (NaN differs from everything).
    """
    nb, nh = missing.shape
    out = np.zeros((nb, nh), dtype=bool)
    if nh == 0:
        return out
    covered = ~missing
    same = np.zeros((nb, nh), dtype=bool)  # hour k continues the run of hour k − 1
    same[:, 1:] = covered[:, 1:] & covered[:, :-1] & (t_in_c[:, 1:] == t_in_c[:, :-1])
    out_r, power_r = np.round(t_out_c, 1), np.round(power_kw, 2)
    changed = np.zeros((nb, nh), dtype=bool)  # drivers differ from the previous hour
    changed[:, 1:] = (out_r[:, 1:] != out_r[:, :-1]) | (power_r[:, 1:] != power_r[:, :-1])
    # Run id per hour: a new run starts wherever ``same`` is False.
    run = np.cumsum(~same, axis=1) + (np.arange(nb) * (nh + 1))[:, None]
    flat = run.ravel()
    length = np.bincount(flat)
    drivers = np.bincount(flat, weights=(changed & same).ravel()) > 0
    starts = ~same  # the first hour of each run
    first_covered = np.zeros(length.shape[0], dtype=bool)
    first_covered[flat[starts.ravel()]] = covered.ravel()[starts.ravel()]
    stuck = first_covered & (length * 3600 >= STUCK_S) & drivers
    return stuck[run]


def without_stuck_hours(series: HourlySeries) -> HourlySeries:
    """The series with stuck hours marked missing: learning never fits a frozen reading
    (nor judges a model by one)."""
    stuck = stuck_hours(series)
    return replace(series, missing=series.missing | stuck) if stuck.any() else series


def reading_problem(samples: Sequence[Sample]) -> str | None:
    """Why the recent samples (oldest first) cannot be trusted, or None."""
    if len(samples) >= 2:
        span = int(samples[-1][0]) - int(samples[0][0])
        # The drivers are only rounded when the readings are constant over the span.
        constant = span >= STUCK_S and len({float(s[1]) for s in samples}) == 1
        drivers = (
            {(round(float(s[2]), 1), round(float(s[4]) + float(s[5]), 2)) for s in samples}
            if constant
            else set()
        )
        if len(drivers) > 1:
            return (
                f"the indoor temperature has not changed from {float(samples[0][1]):g} °C "
                f"for {span / 3600:.1f} h while heating and weather changed: the "
                "thermostat looks stuck"
            )
    recent = [s for s in samples if int(s[0]) >= int(samples[-1][0]) - JUMP_WINDOW_S]
    for prev, cur in pairwise(recent):
        dt_s = int(cur[0]) - int(prev[0])
        if dt_s <= 0 or dt_s > _GAP_S:
            continue
        jump = abs(float(cur[1]) - float(prev[1]))
        if jump > max(JUMP_C, RATE_C_PER_H * dt_s / 3600):
            return (
                f"the indoor temperature jumped from {float(prev[1]):g} to {float(cur[1]):g} °C "
                f"in {dt_s // 60} min at {iso(int(cur[0]))}, faster than a house can change"
            )
    return None
