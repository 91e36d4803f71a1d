"""Electricity tariffs for simulation: flat, day/night (time of use) or hourly from a file.

A tariff is what :class:`controller.kpis.CostWeights` takes as ``w_e``: one price, or
hourly prices applied periodically from 00:00 on 1 January (24 values: a daily tariff;
8760: a year). ``day-night`` keeps the mean price of the flat ``w_e``: nights
(23:00–07:00) at half of it, days at 1.25 times it (8·0.5 + 16·1.25 = 24).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

NIGHT_HOURS = frozenset(range(23, 24)) | frozenset(range(0, 7))
NIGHT_FACTOR, DAY_FACTOR = 0.5, 1.25


class TariffError(ValueError):
    """A tariff name or file that cannot be used; the message says why."""


def day_night(w_e: float) -> tuple[float, ...]:
    """24 hourly prices ($/kWh) with the mean ``w_e``: cheap nights, dearer days."""
    return tuple(w_e * (NIGHT_FACTOR if h in NIGHT_HOURS else DAY_FACTOR) for h in range(24))


def load_tariff(spec: str, w_e: float) -> float | tuple[float, ...]:
    """``flat`` (the price ``w_e``), ``day-night`` or a file of hourly prices: a JSON list
    or one number per line, 24 (a day) or 8760 (a year) values in [-1, 10] $/kWh."""
    if spec == "flat":
        return float(w_e)
    if spec == "day-night":
        return day_night(w_e)
    path = Path(spec)
    if not path.is_file():
        raise TariffError(f"expected flat, day-night or a prices file, got {spec!r}")
    text = path.read_text(encoding="utf-8").strip()
    try:
        raw = json.loads(text) if text.startswith("[") else [float(x) for x in text.split()]
        values: NDArray[np.float64] = np.asarray(raw, dtype=float)
    except (ValueError, TypeError) as exc:
        raise TariffError(f"{spec}: not a list of numbers ({exc})") from None
    if values.ndim != 1 or values.size not in (24, 8760):
        raise TariffError(f"{spec}: need 24 or 8760 hourly prices, got {values.size}")
    if not all(math.isfinite(v) and -1.0 <= v <= 10.0 for v in values):
        raise TariffError(f"{spec}: prices must be finite and within [-1, 10] $/kWh")
    return tuple(float(v) for v in values)


def cheap_hour_share(t_h: NDArray[np.float64], power_kw: NDArray[np.float64], w_e: object) -> float:
    """Share of the energy used in hours priced below the tariff's mean (NaN if none used).

    ``t_h`` (N,) clock hours of equal steps, ``power_kw`` (N,) power over each step."""
    prices = np.atleast_1d(np.asarray(w_e, dtype=float))
    price = prices[np.mod(np.floor(t_h + 1e-9).astype(np.int64), prices.size)]
    total = float(power_kw.sum())
    cheap = price < prices.mean() - 1e-12
    return float(power_kw[cheap].sum() / total) if total > 0 else float("nan")
