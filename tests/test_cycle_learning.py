"""The agent's learning steps (controller.agent.hourly) and the cycle's use of them: guarded online
updates and the rejection rule, the first fit, calibration problems, plan failures.

The house of the rejection tests loses its backup heater's element halfway through the
data (η drops from 1.0 to 0.05): the model in use (η = 0.8) then predicts the newest day
badly, and the older hours, where the backup still heated, pull every update the wrong way.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from numpy.testing import assert_allclose
from sqlalchemy.orm import Session, sessionmaker

from controller.agent import hourly as agent
from controller.learning import HourlyData, RewardWeights, initial_cost_guess
from controller.learning.synthetic import random_actions, random_weather, reactive_thermostat
from controller.model.params import ParamBounds, ThermalParams
from controller.model.thermal import simulate_hours
from controller.units import HOUR_S
from service.cycle.planning.config import agent_config
from service.cycle.scheduling.runner import run_cycle
from service.db.engine import make_engine
from service.db.migrate import upgrade_url
from service.db.models import Building
from service.db.session import make_sessionmaker
from service.repo.buildings import create_building
from service.repo.params import add_param_version
from service.repo.telemetry import add_samples
from tests.helpers.cycle import building_row, fast_settings, versions

T0 = 1_700_000_000 // 86_400 * 86_400  # a UTC midnight


def _house(eta: float) -> ThermalParams:
    return ThermalParams.create(C=3.0, R_m=1.5, R_out=4.0, T_m=20.0, eta=eta, alpha=3.0)


IN_USE, BEFORE, AFTER = _house(0.8), _house(1.0), _house(0.05)
N, BROKEN = 100, 30  # hours of data; the last BROKEN hours without the backup element


def _inputs(hours: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    w = random_weather(1, hours, seed=3)
    u = random_actions(1, hours, seed=3, p_bh_max_kw=6.0, p_bh_on=0.5)
    return w.t_out_c, w.q_sol_wm2, u


def failing_house(after: ThermalParams = AFTER, dt_h: float = 1.0) -> torch.Tensor:
    """Indoor temperature at the start of every ``dt_h`` step (1, N/dt_h + 1)."""
    t_out, q_sol, u = _inputs(N)
    per = round(1 / dt_h)

    def fine(t: torch.Tensor) -> torch.Tensor:
        return t.repeat_interleave(per, dim=1)

    split = (N - BROKEN) * per
    x0 = torch.tensor([20.0], dtype=torch.float64)
    a = simulate_hours(BEFORE, x0, fine(u)[:, :split], fine(t_out)[:, :split],
                       fine(q_sol)[:, :split], dt_h=dt_h)  # fmt: skip
    b = simulate_hours(after, a[:, -1], fine(u)[:, split:], fine(t_out)[:, split:],
                       fine(q_sol)[:, split:], dt_h=dt_h)  # fmt: skip
    return torch.cat([x0[:, None], a, b], dim=1)


def hourly_window(after: ThermalParams = AFTER) -> HourlyData:
    t_out, q_sol, u = _inputs(N)
    x = failing_house(after)[:, :N]
    return HourlyData.create(t_in_c=x, t_out_c=t_out, q_sol_wm2=q_sol, u_kw=u)


def test_rejections_count_only_while_the_model_predicts_badly() -> None:
    cfg = agent.AgentConfig()
    data = hourly_window()
    runs, fallbacks = [], []
    count = torch.tensor([0])
    for k in range(3):
        upd = agent.update_state(IN_USE, data.take_hours(k, N - 2 + k), count, cfg)
        assert not bool(upd.result.accepted[0]) and not bool(upd.skipped[0])
        assert float(upd.result.loss_before[0]) > cfg.rejection_max_mse_c2
        count = upd.rejections
        runs.append(int(count[0]))
        fallbacks.append(bool(upd.fallback[0]))
    assert runs == [1, 2, 3] and fallbacks == [False, True, True]

    # The same failure, but the model in use already knows it: it predicts the newest day
    # well, so a rejected candidate is no sign of trouble and ends the run.
    knows = agent.update_state(AFTER, data.take_hours(0, N - 2), torch.tensor([1]), cfg)
    assert not bool(knows.result.accepted[0])
    assert float(knows.result.loss_before[0]) < 1e-6
    assert int(knows.rejections[0]) == 0 and not bool(knows.fallback[0])
    # Counting every rejection (the literal rule) falls back on the second one.
    literal = agent.AgentConfig(rejection_max_mse_c2=0.0)
    upd = agent.update_state(AFTER, data.take_hours(0, N - 2), torch.tensor([1]), literal)
    assert int(upd.rejections[0]) == 2 and bool(upd.fallback[0])


def test_an_update_without_enough_data_is_skipped_and_keeps_the_run() -> None:
    data = hourly_window()
    mask = data.mask.clone()
    mask[:, : N - 30] = False  # only the held-out part and a few hours left
    sparse = HourlyData.create(
        t_in_c=data.t_in_c, t_out_c=data.t_out_c, q_sol_wm2=data.q_sol_wm2, u_kw=data.u_kw,
        mask=mask,
    )  # fmt: skip
    upd = agent.update_state(IN_USE, sparse, torch.tensor([1]), agent.AgentConfig())
    assert bool(upd.skipped[0]) and int(upd.rejections[0]) == 1
    assert "too little data" in upd.result.reasons[0]
    assert_allclose(upd.params.stack(), IN_USE.stack())


def test_initial_fit_keeps_physics_and_calibrates_against_eq7() -> None:
    hours = 96
    true = ThermalParams.create(C=8.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.95, alpha=3.0)
    w = random_weather(1, hours, seed=1)
    local_h = torch.arange(hours) % 24
    target = torch.where((local_h >= 6) & (local_h < 22), 21.0, 18.0).to(torch.float64)[None]
    x, u = reactive_thermostat(true, w, target, p_bh_max_kw=6.0)
    data = HourlyData.create(t_in_c=x[:, :hours], t_out_c=w.t_out_c, q_sol_wm2=w.q_sol_wm2, u_kw=u)
    cfg = agent_config(fast_settings("sqlite://"))
    u_max = torch.tensor([[3.0, 6.0]], dtype=torch.float64)
    fit = agent.initial_fit(data, target, u_max, RewardWeights(), cfg)
    assert bool(ParamBounds().contains(fit.model.params)[0])
    loss = fit.losses[0]
    # θ_state never predicts worse than the warm start it came from.
    assert loss["state_multi_step_c2"] <= loss["warm_start_state_c2"] + 1e-12
    assert loss["state_multi_step_c2"] < 0.01  # noise-free data of the model's own form
    assert loss["calibration_reward_after_usd"] >= loss["calibration_reward_before_usd"]
    assert loss["calibration_problems"] == cfg.calibration_windows
    assert set(fit.identifiability[0]) == {"C", "R_m", "R_out", "T_m", "eta", "alpha"}
    assert_allclose(fit.model.cost.stack(), fit.model.calibration.raw.exp())


def test_calibration_problems_are_the_newest_windows_of_each_building() -> None:
    data = hourly_window()
    two = HourlyData.create(
        t_in_c=data.t_in_c.repeat(2, 1), t_out_c=data.t_out_c.repeat(2, 1),
        q_sol_wm2=data.q_sol_wm2.repeat(2, 1), u_kw=data.u_kw.repeat(2, 1, 1),
    )  # fmt: skip
    target = torch.full_like(two.t_in_c, 20.0)
    cfg = agent.AgentConfig(calibration_windows=3, calibration_stride_h=12)
    problems = agent.calibration_problems(two, target, torch.tensor([[3.0, 6.0]] * 2), cfg)
    assert problems.building.tolist() == [0, 0, 0, 1, 1, 1]
    # Windows start every 12 h (0, 12, …, 72): the three newest start at 48, 60 and 72.
    assert_allclose(problems.x0_c[:3], two.t_in_c[0, [48, 60, 72]])
    assert problems.t_out_c.shape == (6, 24)


def test_plan_failures_are_agent_errors() -> None:
    cost = initial_cost_guess(RewardWeights(), torch.tensor([[3.0, 6.0]]))
    model = agent.AgentModel(IN_USE, agent.CalibrationState.start(cost))
    t = torch.zeros(1, 24, dtype=torch.float64)
    problem = agent.hour_problem(
        torch.tensor([float("nan")], dtype=torch.float64), t, t, t + 20.0,
        torch.tensor([[3.0, 6.0]], dtype=torch.float64),
    )  # fmt: skip
    with pytest.raises(agent.AgentError, match="x0_c"):
        agent.plan(model, problem)


@pytest.fixture
def failing_db(tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    """A fitted building (online mode, η = 0.8 in use) whose house lost its backup element
    30 hours before the end of its telemetry."""
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    upgrade_url(url)
    engine = make_engine(url)
    factory = make_sessionmaker(engine)
    t_out, q_sol, u = _inputs(N)
    x = failing_house(dt_h=1 / 12)[0].numpy()
    samples = [
        (T0 + 300 * k, float(x[k]), float(t_out[0, k // 12]), float(q_sol[0, k // 12]),
         float(u[0, k // 12, 0]), float(u[0, k // 12, 1]), False)
        for k in range(12 * N)
    ]  # fmt: skip
    cost = initial_cost_guess(RewardWeights(), torch.tensor([[3.0, 6.0]], dtype=torch.float64))
    with factory() as s:
        create_building(s, building_id="b", name="b", timezone="UTC", p_hp_max_kw=3.0,
                        p_bh_max_kw=6.0)  # fmt: skip
        add_samples(s, building_id="b", samples=samples, received_ts=0)
        v = add_param_version(
            s, building_id="b", theta_state=IN_USE.to_dicts()[0], theta_cost=cost.to_dicts()[0],
            reason="initial-fit",
        )  # fmt: skip
        v.learned_until_ts = T0 + 96 * HOUR_S
        b = s.get(Building, "b")
        assert b is not None
        b.learned_until_ts = T0 + 96 * HOUR_S
        b.calibration_needed = False
        s.commit()
    yield factory
    engine.dispose()


def test_rejected_twice_while_predicting_badly_falls_back(
    failing_db: sessionmaker[Session],
) -> None:
    factory = failing_db
    settings = fast_settings("sqlite://")
    first = run_cycle(factory, building_id="b", at_ts=T0 + 98 * HOUR_S, settings=settings)
    update = first.learning["online_update"]
    assert update["status"] == "rejected" and update["rejections_in_a_row"] == 1
    assert first.source == "mpc"  # one rejection is not yet a reason to stop
    second = run_cycle(factory, building_id="b", at_ts=T0 + 99 * HOUR_S, settings=settings)
    assert second.source == "fallback", second.reason
    assert "learning rejected 2 times in a row" in second.reason
    assert second.learning["fallback_kind"] == "learning-rejected"
    b = building_row(factory, "b")
    assert (b.online_rejections, b.learned_until_ts) == (2, T0 + 98 * HOUR_S)
    # A re-run of the hour learns nothing and falls back again.
    again = run_cycle(factory, building_id="b", at_ts=T0 + 99 * HOUR_S, settings=settings)
    assert again.source == "fallback" and "online_update" not in again.learning
    # Only the first hour stepped θ_cost (online mode); the fallback hours changed nothing.
    assert [v.reason for v in versions(factory, "b")] == ["initial-fit", "online-calibration"]
