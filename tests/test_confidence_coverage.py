"""The stated 95 % intervals of θ_state hold the truth at their nominal rate: over 50
simulated thermostat histories (houses drawn inside the physical bounds, 3–14 days,
sensor noise and 0.1 °C rounding) the true value of each parameter lies inside its
interval in at least 90 % of the fits (controller.experiments.coverage; the full study
is bench/coverage.py)."""

from __future__ import annotations

import torch

from controller.experiments.coverage import coverage_study
from controller.params import STATE_NAMES, ParamBounds


def test_stated_intervals_cover_the_truth_in_at_least_90_percent_of_50_fits() -> None:
    result, ident = coverage_study(50, seed=3)
    rates = result.rates()
    assert all(rates[n] >= 0.9 for n in STATE_NAMES), rates
    low, high = ParamBounds().low_high(torch.float64)
    assert bool(((result.ci_low >= low) & (result.ci_high <= high)).all())
    assert bool(
        (result.ci_low <= result.estimate).all() and (result.estimate <= result.ci_high).all()
    )
    # The intervals say something: most well-excited parameters are pinned down, and a
    # parameter that is not determined gets the whole bound range.
    assert result.identified_rates()["T_m"] >= 0.5
    assert ident.determined is not None
    undetermined = ~ident.determined
    assert bool((result.ci_low[undetermined] == low.expand_as(result.ci_low)[undetermined]).all())
    assert bool((result.days >= 3).all() and (result.days <= 14).all())
