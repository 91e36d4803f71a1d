"""The windowed multi-step state loss against an independent NumPy rollout."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from controller.learning import HourlyData, LearningError, predict, state_loss
from controller.learning.synthetic import random_actions, random_weather, simulate_data
from controller.model.cop import ConstantCop
from controller.model.params import ThermalParams

TRUE = ThermalParams.create(
    C=[8.0, 4.0],
    R_m=[1.5, 3.0],
    R_out=[5.0, 8.0],
    T_m=[20.0, 18.0],
    eta=[0.95, 0.9],
    alpha=[3.0, 1.5],
)


def _reference_loss(
    p: dict[str, float],
    t_in: np.ndarray,
    t_out: np.ndarray,
    q_sol: np.ndarray,
    u: np.ndarray,
    mask: np.ndarray,
    window: int,
    cop: float,
) -> float:
    """Plain-Python Eq. 5 rollout with restarts at window starts and after gaps."""
    a = -(1 / p["R_m"] + 1 / p["R_out"]) / p["C"]
    A = math.exp(a)
    g = (A - 1) / a / p["C"]
    sq, count = 0.0, 0
    x = 0.0
    for k in range(len(t_in) - 1):
        valid = mask[k] and mask[k + 1]
        prev_valid = k > 0 and mask[k - 1] and mask[k]
        if k % window == 0 or not prev_valid:
            x = t_in[k]
        drive = cop * u[k, 0] + p["eta"] * u[k, 1]
        drive += p["T_m"] / p["R_m"] + t_out[k] / p["R_out"] + p["alpha"] * q_sol[k] / 1000
        x = A * x + g * drive
        if valid:
            sq += (x - t_in[k + 1]) ** 2
            count += 1
    return sq / count


@pytest.mark.parametrize("window", [1, 5, 24, 1000])
def test_loss_matches_reference_with_gaps(window: int) -> None:
    n = 80
    weather = random_weather(2, n, seed=4)
    u = random_actions(2, n, seed=4)
    data = simulate_data(TRUE, weather, u, noise_c=0.1, seed=4, cop=ConstantCop(3.0))
    mask = torch.ones(2, n, dtype=torch.bool)
    mask[0, 10:13] = False
    mask[1, 40] = False
    mask[1, 79] = False
    data = HourlyData.create(
        t_in_c=data.t_in_c,
        t_out_c=data.t_out_c,
        q_sol_wm2=data.q_sol_wm2,
        u_kw=data.u_kw,
        mask=mask,
    )
    guess = ThermalParams.create(C=6.0, R_m=2.0, R_out=4.0, T_m=19.0, eta=0.8, alpha=2.0)
    guess = ThermalParams.from_tensor(guess.stack().expand(2, -1).clone())
    got = state_loss(guess, data, window, cop=ConstantCop(3.0))
    for b in range(2):
        ref = _reference_loss(
            guess.to_dicts()[b],
            data.t_in_c[b].numpy(),
            data.t_out_c[b].numpy(),
            data.q_sol_wm2[b].numpy(),
            data.u_kw[b].numpy(),
            mask[b].numpy(),
            window,
            3.0,
        )
        assert_allclose(float(got[b]), ref, rtol=1e-10)


def test_true_parameters_give_zero_loss_on_noiseless_data() -> None:
    data = simulate_data(TRUE, random_weather(2, 60, seed=1), random_actions(2, 60, seed=1))
    assert_allclose(state_loss(TRUE, data, 24).numpy(), 0.0, atol=1e-20)
    pred = predict(TRUE, data, 24)
    assert pred.valid.all()
    assert_allclose(pred.x_pred_c.numpy(), data.t_in_c[:, 1:].numpy(), atol=1e-10)


def test_masked_hours_do_not_enter_the_loss() -> None:
    data = simulate_data(TRUE, random_weather(2, 60, seed=2), random_actions(2, 60, seed=2))
    corrupt = data.t_in_c.clone()
    corrupt[:, 30] = float("nan")  # a sensor dropout, masked out below
    corrupt[:, 31] = 99.0 - 40.0  # stays finite but is masked too
    mask = torch.ones_like(data.mask)
    mask[:, 30:32] = False
    masked = HourlyData.create(
        t_in_c=corrupt, t_out_c=data.t_out_c, q_sol_wm2=data.q_sol_wm2, u_kw=data.u_kw, mask=mask
    )
    assert torch.isfinite(masked.t_in_c).all()
    assert_allclose(state_loss(TRUE, masked, 24).numpy(), 0.0, atol=1e-20)
    assert int(masked.valid_transitions().sum(1)[0]) == 59 - 3


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("t_in_c", {"t_in_c": np.full((1, 5), 150.0)}),
        ("p_bh_kw", {"u_kw": np.stack([np.zeros((1, 5)), -np.ones((1, 5))], axis=-1)}),
        ("t_out_c", {"t_out_c": np.zeros((1, 4))}),
        ("mask", {"mask": np.ones((1, 4), dtype=bool)}),
        ("u_kw", {"u_kw": np.zeros((1, 5, 3))}),
    ],
)
def test_bad_input_names_the_field(field: str, kwargs: dict[str, np.ndarray]) -> None:
    base = {
        "t_in_c": np.full((1, 5), 20.0),
        "t_out_c": np.zeros((1, 5)),
        "q_sol_wm2": np.zeros((1, 5)),
        "u_kw": np.zeros((1, 5, 2)),
    }
    base.update(kwargs)
    with pytest.raises(LearningError, match=f"^{field}"):
        HourlyData.create(**{k: torch.as_tensor(v) for k, v in base.items()})  # type: ignore[arg-type]


def test_non_finite_observed_value_is_rejected() -> None:
    t_in = torch.full((1, 5), 20.0)
    t_in[0, 2] = float("nan")
    with pytest.raises(LearningError, match="non-finite"):
        HourlyData.create(
            t_in_c=t_in,
            t_out_c=torch.zeros(1, 5),
            q_sol_wm2=torch.zeros(1, 5),
            u_kw=torch.zeros(1, 5, 2),
            mask=torch.ones(1, 5, dtype=torch.bool),
        )


def test_from_hourly_means_estimates_boundaries_and_masks_neighbours() -> None:
    n = 10
    # A linear warm-up of 0.5 °C/h: the mean of hour k is the value at k + 1/2.
    means = 18.0 + 0.5 * (np.arange(n) + 0.5)
    observed = np.ones(n, dtype=bool)
    observed[5] = False
    means[5] = np.nan
    data = HourlyData.from_hourly_means(
        t_in_mean_c=means,
        t_out_c=np.zeros(n),
        q_sol_wm2=np.zeros(n),
        p_hp_kw=np.ones(n),
        p_bh_kw=np.zeros(n),
        observed=observed,
    )
    expected_mask = np.ones(n, dtype=bool)
    expected_mask[[0, 5, 6]] = False  # hour 0 has no hour before it; 5 and 6 touch the gap
    assert data.mask[0].tolist() == expected_mask.tolist()
    keep = data.mask[0].numpy()
    assert_allclose(data.t_in_c[0].numpy()[keep], 18.0 + 0.5 * np.arange(n)[keep], rtol=1e-12)
    assert_allclose(data.u_kw[0, keep, 0].numpy(), 1.0)
