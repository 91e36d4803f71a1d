"""System identification: recovery, bounds under corrupt data, the paper's failure."""

from __future__ import annotations

import pytest
import torch
from numpy.testing import assert_allclose

from controller.learning import (
    HourlyData,
    LearningError,
    SysIdConfig,
    fit_state,
    fit_state_multistart,
)
from controller.learning.synthetic import random_actions, random_weather, simulate_data
from controller.model.params import BoundedParameterisation, ParamBounds, ThermalParams

TRUE = ThermalParams.create(
    C=[8.0, 4.0],
    R_m=[1.5, 3.0],
    R_out=[5.0, 8.0],
    T_m=[20.0, 18.0],
    eta=[0.95, 0.9],
    alpha=[3.0, 1.5],
)
INIT = ThermalParams.create(C=5.0, R_m=1.0, R_out=4.0, T_m=20.0, eta=0.7, alpha=2.0)
HOURS = 24 * 7


def _data(
    params: ThermalParams,
    seed: int,
    *,
    noise_c: float = 0.0,
    hours: int = HOURS,
    p_bh_on: float = 0.15,
) -> HourlyData:
    b = params.batch_size
    return simulate_data(
        params,
        random_weather(b, hours, seed=seed),
        random_actions(b, hours, seed=seed, p_bh_on=p_bh_on),
        noise_c=noise_c,
        seed=seed,
    )


def test_lm_recovers_true_parameters_from_noiseless_data() -> None:
    data = _data(TRUE, seed=1)
    fit = fit_state(data, INIT, SysIdConfig(optimizer="lm", epochs=40))
    assert_allclose(fit.params.stack().numpy(), TRUE.stack().numpy(), rtol=1e-6)
    assert (fit.loss_multi_step < 1e-12).all()
    assert (fit.loss_one_step < 1e-12).all()
    assert fit.within_bounds.all()


def test_adam_recovers_eta_and_c_tightly() -> None:
    true = TRUE.select([0])
    data = _data(true, seed=1)
    fit = fit_state(data, INIT, SysIdConfig(optimizer="adam", epochs=600, lr=0.05))
    assert_allclose(float(fit.params.C[0]), 8.0, rtol=0.01)
    assert_allclose(float(fit.params.eta[0]), 0.95, rtol=0.03)
    history = fit.loss_history[:, 0]
    assert history.shape == (601,)
    assert float(history[-1]) < 1e-3 * float(history[0])


def test_batched_fit_equals_separate_fits() -> None:
    data = _data(TRUE, seed=2, noise_c=0.05)
    cfg = SysIdConfig(epochs=40)
    both = fit_state(data, INIT, cfg)
    for b in range(2):
        alone = fit_state(data.select([b]), INIT, cfg)
        assert_allclose(alone.params.stack().numpy()[0], both.params.stack().numpy()[b], rtol=1e-9)


def _stuck_sensor(data: HourlyData) -> HourlyData:
    return HourlyData.create(
        t_in_c=torch.full_like(data.t_in_c, 21.0),
        t_out_c=data.t_out_c,
        q_sol_wm2=data.q_sol_wm2,
        u_kw=data.u_kw,
    )


def _heater_does_nothing(seed: int, hours: int = 96) -> HourlyData:
    # The backup heater is logged as running but is disconnected (η = 0 in the house).
    dead = ThermalParams.create(C=8.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.0, alpha=3.0)
    return _data(dead, seed=seed, noise_c=0.05, hours=hours, p_bh_on=0.3)


def _zero_coverage_masked(seed: int) -> HourlyData:
    data = _data(TRUE.select([0]), seed=seed, noise_c=0.05, hours=96)
    mask = torch.ones_like(data.mask)
    mask[:, 30:60] = False
    t_in = data.t_in_c.clone()
    t_in[:, 30:60] = -40.0  # what a gateway with no samples might have written
    u = data.u_kw.clone()
    u[:, 30:60] = float("nan")
    return HourlyData.create(
        t_in_c=t_in, t_out_c=data.t_out_c, q_sol_wm2=data.q_sol_wm2, u_kw=u, mask=mask
    )


CORRUPT = {
    "stuck sensor": lambda: _stuck_sensor(_data(TRUE.select([0]), seed=3, hours=96)),
    "heater does nothing": lambda: _heater_does_nothing(seed=4),
    "zero coverage masked": lambda: _zero_coverage_masked(seed=5),
}
AT_BOUNDS = ThermalParams.create(C=60.0, R_m=0.05, R_out=60.0, T_m=35.0, eta=0.05, alpha=0.0)


@pytest.mark.parametrize("case", sorted(CORRUPT))
@pytest.mark.parametrize("optimizer", ["adam", "lm"])
@pytest.mark.parametrize("start", ["inside", "at bounds"])
def test_bounded_fit_never_leaves_bounds(case: str, optimizer: str, start: str) -> None:
    data = CORRUPT[case]()
    init = INIT if start == "inside" else AT_BOUNDS
    epochs = 100 if optimizer == "adam" else 15
    fit = fit_state(data, init, SysIdConfig(optimizer=optimizer, epochs=epochs, lr=0.2))  # type: ignore[arg-type]
    assert fit.within_bounds.all(), fit.violations
    assert torch.isfinite(fit.loss_multi_step).all()
    low, high = ParamBounds().low_high()
    assert ((fit.params.stack() >= low) & (fit.params.stack() <= high)).all()


@pytest.mark.parametrize("optimizer", ["adam", "lm"])
def test_unconstrained_fit_reproduces_the_papers_failure(optimizer: str) -> None:
    """Low loss, impossible physics: on heater-does-nothing data (η = 0 in the house, a
    value outside the physical range) this seed's unconstrained fit drives η negative
    (heating that cools), while the bounded fit keeps η ≥ 0.05."""
    data = _heater_does_nothing(seed=4, hours=96)
    epochs = 300 if optimizer == "adam" else 30
    cfg = {"optimizer": optimizer, "epochs": epochs}
    unc = fit_state(data, INIT, SysIdConfig(kind="unconstrained", **cfg))  # type: ignore[arg-type]
    bnd = fit_state(data, INIT, SysIdConfig(**cfg))  # type: ignore[arg-type]
    assert float(unc.params.eta[0]) < 0.0
    assert not bool(unc.within_bounds[0])
    assert any(v.startswith("eta=") for v in unc.violations[0])
    assert bool(bnd.within_bounds[0])
    assert float(bnd.params.eta[0]) >= 0.05
    # The impossible fit is at least as good in loss: loss alone cannot tell.
    assert float(unc.loss_multi_step[0]) <= float(bnd.loss_multi_step[0])


@pytest.mark.parametrize("optimizer", ["adam", "lm"])
def test_unconstrained_fit_of_a_stuck_sensor_is_impossible(optimizer: str) -> None:
    data = _stuck_sensor(_data(TRUE.select([0]), seed=3, hours=96))
    epochs = 300 if optimizer == "adam" else 30
    cfg = {"optimizer": optimizer, "epochs": epochs}
    unc = fit_state(data, INIT, SysIdConfig(kind="unconstrained", **cfg))  # type: ignore[arg-type]
    assert not bool(unc.within_bounds[0]), unc.params
    assert unc.violations[0]


def test_prior_pulls_toward_the_reference() -> None:
    data = _stuck_sensor(_data(TRUE.select([0]), seed=3))
    ref = TRUE.select([0])
    free = fit_state(data, ref, SysIdConfig(optimizer="lm", epochs=20))
    held = fit_state(data, ref, SysIdConfig(optimizer="lm", epochs=20, prior_weight=10.0))
    dist_free = (free.params.stack() / ref.stack()).log().abs().max()
    dist_held = (held.params.stack() / ref.stack()).log().abs().max()
    assert float(dist_held) < 0.1 * float(dist_free)


def test_no_valid_transition_is_an_error() -> None:
    data = _data(TRUE.select([0]), seed=1)
    mask = torch.zeros_like(data.mask)
    mask[:, ::2] = True  # no two consecutive observed hours
    sparse = HourlyData.create(
        t_in_c=data.t_in_c,
        t_out_c=data.t_out_c,
        q_sol_wm2=data.q_sol_wm2,
        u_kw=data.u_kw,
        mask=mask,
    )
    with pytest.raises(LearningError, match="no valid"):
        fit_state(sparse, INIT)


@pytest.mark.parametrize(
    "kwargs", [{"lr": 0.0}, {"epochs": -1}, {"window_h": 0}, {"kind": "free"}, {"optimizer": "sgd"}]
)
def test_bad_config_is_an_error(kwargs: dict[str, object]) -> None:
    with pytest.raises(LearningError):
        SysIdConfig(**kwargs)  # type: ignore[arg-type]


def test_multistart_keeps_the_best_start_and_recovers_the_truth() -> None:
    data = _data(TRUE, seed=1, hours=96)
    cfg = SysIdConfig(optimizer="lm", epochs=25)
    best = fit_state_multistart(data, cfg, starts=4)
    centre = BoundedParameterisation().to_params(torch.zeros(2, 6, dtype=torch.float64))
    single = fit_state(data, centre, cfg)
    assert (best.loss_multi_step <= single.loss_multi_step * (1 + 1e-9) + 1e-30).all()
    assert_allclose(best.params.stack().numpy(), TRUE.stack().numpy(), rtol=1e-5)
    again = fit_state_multistart(data, cfg, starts=4)
    assert torch.equal(again.params.stack(), best.params.stack())
