"""The stated 95 % intervals of θ_state hold the truth at their nominal rate: over 50
simulated thermostat histories (houses drawn inside the physical bounds, 3–14 days,
sensor noise and 0.1 °C rounding) the true value of each parameter lies inside its
interval in at least 90 % of the fits (controller.experiments.coverage; the full study
is bench/confidence_coverage.py)."""

from __future__ import annotations

import torch

from controller.experiments.coverage import coverage_study
from controller.model.params import STATE_NAMES, ParamBounds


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


def test_params_words_state_the_interval_and_an_undetermined_parameter_as_such() -> None:
    from service.api.routers.params import _confidence

    fair = {"value": 0.8, "rel_se": 0.2, "identified": True, "at_bound": False,
            "ci95": [0.55, 1.05], "determined": True}  # fmt: skip
    assert _confidence(fair) == "fair (±20 %; 95 % interval 0.55–1.05)"
    loose = {**fair, "rel_se": 0.9, "identified": False, "determined": False,
             "ci95": [0.05, 1.05]}  # fmt: skip
    assert _confidence(loose) == "not determined by the data yet (anywhere in its bounds 0.05–1.05)"
    old = {"value": 0.8, "rel_se": 0.2, "identified": True, "at_bound": False}  # no ci95 stored
    assert _confidence(old) == "fair (±20 %)"
