"""Choosing the model structure per building by held-out multi-step prediction."""

from __future__ import annotations

import torch

from controller.learning.structure import choose_structure, fit_structure
from controller.learning.two_node import C_M_BOUNDS_KWH_PER_C, TwoNodeParams
from controller.model.params import ParamBounds, ThermalParams
from tests.helpers.two_node import simulate

TRUE = {"C": 2.0, "R_m": 1.0, "R_out": 5.0, "T_m": 17.0, "eta": 0.95, "alpha": 3.0}
START = {"C": 3.0, "R_m": 1.5, "R_out": 4.0, "T_m": 20.0, "eta": 0.9, "alpha": 2.0}


def test_each_building_gets_the_structure_its_history_shows() -> None:
    # Building 0 has a mass with its own dynamics (C_m = 60 kWh/°C), building 1 a constant
    # mass temperature: one batch, one call.
    truth = TwoNodeParams(
        ThermalParams.from_dicts([TRUE, TRUE]), torch.tensor([1 / 60.0, 0.0], dtype=torch.float64)
    )
    data, _ = simulate(truth, 336, gains_kw=0.3, noise_c=0.1)
    choice = choose_structure(data, ThermalParams.from_dicts([START, START]))
    assert choice.structure == ["two-node", "2R1C"]
    held = choice.heldout_mse_c2
    assert held[0]["two-node"] is not None and held[0]["2R1C"] is not None
    assert held[0]["two-node"] < 0.5 * held[0]["2R1C"]
    assert "two-node" in choice.reason[0] and "2R1C" in choice.reason[1]
    c_m = choice.params.c_m_kwh_per_c
    assert c_m[1] is None and c_m[0] is not None and 30.0 < c_m[0] < 120.0
    assert ParamBounds().contains(choice.params.base).all()
    assert choice.to_json(0)["structure"] == "two-node"
    assert "C_m" in choice.identifiability[0] and "C_m" not in choice.identifiability[1]


def test_fit_keeps_every_parameter_inside_its_physical_range() -> None:
    truth = TwoNodeParams(ThermalParams.from_dicts([TRUE]), torch.tensor([1 / 60.0]).double())
    data, _ = simulate(truth, 96, gains_kw=0.0, noise_c=0.1)
    # A start far outside the plausible region still ends inside the bounds.
    wild = {**START, "C": 55.0, "R_out": 0.4, "eta": 0.06}
    fit = fit_structure(data, ThermalParams.from_dicts([wild]), "two-node")
    assert bool(ParamBounds().contains(fit.params.base).all())
    low, high = C_M_BOUNDS_KWH_PER_C
    c_m = fit.params.c_m_kwh_per_c[0]
    assert c_m is not None and low <= c_m <= high
