"""Learning that recovers: re-identification after a structural change of the house."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from controller.agent.config import AgentConfig
from controller.agent.recovery import learn_hour, reidentify
from controller.learning.data import HourlyData
from controller.learning.two_node import TwoNodeParams, discretise_two_node
from controller.model.params import ThermalParams
from tests.helpers.two_node import COP, weather

F64 = torch.float64
OLD = {"C": 2.0, "R_m": 1.0, "R_out": 5.0, "T_m": 17.0, "eta": 0.95, "alpha": 3.0}
# A renovation: a heavier, leakier house whose mass now has its own dynamics.
NEW = {**OLD, "R_out": 2.5, "C": 2.5}
NEW_C_M = 40.0


def _history(before_h: int, after_h: int, seed: int = 3) -> HourlyData:
    """Hourly readings of the old house, then of the changed one, under random heating."""
    rng = np.random.default_rng(seed)
    n = before_h + after_h
    t_out, q_sol = weather(n, seed)
    t = torch.tensor(t_out, dtype=F64)[None]
    q = torch.tensor(q_sol, dtype=F64)[None]
    u = np.stack([rng.uniform(0, 3, n), rng.uniform(0, 1, n) ** 3], -1)[None]
    old = TwoNodeParams(ThermalParams.from_dicts([OLD]), torch.zeros(1, dtype=F64))
    new = TwoNodeParams(ThermalParams.from_dicts([NEW]), torch.tensor([1 / NEW_C_M], dtype=F64))
    dyn_old = discretise_two_node(old, t, q, 1.0, COP)
    dyn_new = discretise_two_node(new, t, q, 1.0, COP)
    z = torch.tensor([[19.0, 17.0]], dtype=F64)
    gains = torch.tensor([0.3], dtype=F64)
    readings = []
    for k in range(n):
        readings.append(float(z[0, 0]) + float(rng.normal(0, 0.1)))
        dyn = dyn_old if k < before_h else dyn_new
        z = dyn.step(z, k, torch.tensor(u[:, k]), gains)
    return HourlyData.create(
        t_in_c=torch.tensor([readings], dtype=F64), t_out_c=t, q_sol_wm2=q,
        u_kw=torch.tensor(u, dtype=F64),
    )  # fmt: skip


@pytest.mark.slow
def test_recovery_returns_to_mpc_after_a_structural_change() -> None:
    """The old 2R1C model predicts the changed house at 1–3.5 °C²; once a day of the new
    house is in the history a refit passes the guard's test and MPC resumes."""
    before, after = 240, 96
    data = _history(before, after)
    cfg = AgentConfig()
    last = TwoNodeParams(ThermalParams.from_dicts([OLD]), torch.zeros(1, dtype=F64))
    rejections = torch.zeros(1, dtype=torch.int64)
    fallback_hours, recovered_at = 0, None
    for hour in range(before + 12, before + after):
        out = learn_hour(last, data.take_hours(0, hour), 96, rejections, cfg, cop=COP)
        last, rejections = out.params, out.rejections
        fallback_hours += int(out.fallback[0])
        if bool(out.recovered[0]):
            recovered_at = hour
            assert "re-identified" in out.reason[0]
            break
    assert recovered_at is not None and recovered_at - before <= 36
    assert fallback_hours <= 24
    # Back to MPC: the hours after it are learned without a fallback.
    for hour in range(recovered_at + 1, recovered_at + 4):
        out = learn_hour(last, data.take_hours(0, hour), 96, rejections, cfg, cop=COP)
        last, rejections = out.params, out.rejections
        assert not bool(out.fallback[0])


def test_reidentification_failure_names_the_step() -> None:
    data = _history(30, 0)
    rec = reidentify(data, ThermalParams.from_dicts([OLD]), 0.5)
    assert not bool(rec.recovered[0])
    assert rec.reason[0].startswith("re-identification failed at the data: too little history")
