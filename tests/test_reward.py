"""Eq. 7 (reward) and Eq. 6 (imitation loss) against plain-Python evaluations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from torch import Tensor

from controller import ImitationLoss, imitation_loss, reward_eq7

DT = torch.float64


def eq7_by_hand(
    x: list[float],
    u: list[list[float]],
    target: list[float],
    w_c: float,
    w_e: list[float],
    w_d: float,
    dt_h: float,
    band: float,
) -> float:
    power = [p_hp + p_bh for p_hp, p_bh in u]
    total = -w_d * max(power)
    for ell in range(len(x)):
        discomfort = max(abs(x[ell] - target[ell]) - band, 0.0)
        total -= dt_h * (w_e[ell] * power[ell] + w_c * discomfort)
    return total


def test_worked_example() -> None:
    x = torch.tensor([[20.0, 22.0]], dtype=DT)
    u = torch.tensor([[[1.0, 0.5], [2.0, 0.0]]], dtype=DT)
    target = torch.tensor([[21.0, 21.0]], dtype=DT)
    # peak 2 kW, energy 3.5 kWh, discomfort 2 °C·h: −0.8·2 − (0.15·3.5 + 0.2·2)
    assert reward_eq7(x, u, target).item() == pytest.approx(-2.525, abs=1e-12)
    # Δt scales energy and discomfort, never the peak charge.
    assert reward_eq7(x, u, target, dt_h=0.5).item() == pytest.approx(-1.6 - 0.4625, abs=1e-12)


@pytest.mark.parametrize("per_hour_price", [False, True])
def test_matches_plain_evaluation(per_hour_price: bool) -> None:
    g = torch.Generator().manual_seed(0)
    B, T = 7, 24
    x = 21 + 2 * torch.randn(B, T, generator=g, dtype=DT)
    u = 3 * torch.rand(B, T, 2, generator=g, dtype=DT)
    target = 21 + torch.randn(B, T, generator=g, dtype=DT)
    w_c = 0.1 + torch.rand(B, generator=g, dtype=DT)
    w_d = 0.5 + torch.rand(B, generator=g, dtype=DT)
    band = 0.5 * torch.rand(B, generator=g, dtype=DT)
    w_e: Tensor = (
        0.05 + 0.3 * torch.rand(B, T, generator=g, dtype=DT)
        if per_hour_price
        else 0.05 + 0.3 * torch.rand(B, generator=g, dtype=DT)
    )
    got = reward_eq7(x, u, target, w_c=w_c, w_e=w_e, w_d=w_d, dt_h=0.25, band_c=band)
    assert got.shape == (B,)
    for i in range(B):
        prices = w_e[i].tolist() if per_hour_price else [float(w_e[i])] * T
        expected = eq7_by_hand(
            x[i].tolist(),
            u[i].tolist(),
            target[i].tolist(),
            float(w_c[i]),
            prices,
            float(w_d[i]),
            0.25,
            float(band[i]),
        )
        assert got[i].item() == pytest.approx(expected, rel=1e-12)


def test_comfort_band_charges_nothing_inside() -> None:
    x = torch.tensor([[20.6, 21.4, 23.0]], dtype=DT)
    target = torch.full((1, 3), 21.0, dtype=DT)
    u = torch.zeros(1, 3, 2, dtype=DT)
    assert reward_eq7(x, u, target, band_c=0.5).item() == pytest.approx(-0.2 * 1.5, abs=1e-12)
    assert reward_eq7(x, u, target).item() == pytest.approx(-0.2 * 2.8, abs=1e-12)


def test_gradients_away_from_kinks() -> None:
    g = torch.Generator().manual_seed(1)
    x = (21 + torch.randn(2, 6, generator=g, dtype=DT)).requires_grad_()
    u = (0.5 + torch.rand(2, 6, 2, generator=g, dtype=DT)).requires_grad_()
    target = torch.full((2, 6), 21.0, dtype=DT)

    def reward(x_: Tensor, u_: Tensor) -> Tensor:
        return reward_eq7(
            x_,
            u_,
            target,
            w_e=torch.rand(2, 6, generator=torch.Generator().manual_seed(2), dtype=DT),
        )

    assert torch.autograd.gradcheck(reward, (x, u))
    total = reward(x, u).sum()
    gx, gu = torch.autograd.grad(total, (x, u))
    # Warmer than the target costs comfort; more power always lowers the reward.
    assert bool((gx.sign() == -(x - target).sign()).all())
    assert bool((gu < 0).all())


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"w_c": torch.ones(3)}, "w_c"),
        ({"w_e": torch.ones(2, 5)}, "w_e"),
        ({"w_d": torch.tensor([1.0, math.nan], dtype=DT)}, "w_d"),
        ({"band_c": -1.0}, "band_c"),
        ({"dt_h": 0.0}, "dt_h"),
    ],
)
def test_reward_rejects_bad_weights(kwargs: dict[str, object], name: str) -> None:
    x = torch.zeros(2, 4, dtype=DT)
    with pytest.raises(ValueError, match=name):
        reward_eq7(x, torch.zeros(2, 4, 2, dtype=DT), x, **kwargs)  # type: ignore[arg-type]


def test_reward_rejects_bad_shapes() -> None:
    x = torch.zeros(2, 4, dtype=DT)
    with pytest.raises(ValueError, match="u_kw"):
        reward_eq7(x, torch.zeros(2, 4, dtype=DT), x)
    with pytest.raises(ValueError, match="x_target_c"):
        reward_eq7(x, torch.zeros(2, 4, 2, dtype=DT), x[:, :3])


def test_imitation_loss_is_eq6() -> None:
    g = torch.Generator().manual_seed(3)
    B, T = 4, 24
    x_pred, x_obs = (
        torch.randn(B, T, generator=g, dtype=DT),
        torch.randn(B, T, generator=g, dtype=DT),
    )
    u_pred, u_obs = (
        torch.randn(B, T, 2, generator=g, dtype=DT),
        torch.randn(B, T, 2, generator=g, dtype=DT),
    )
    loss = imitation_loss(x_pred, x_obs, u_pred, u_obs, lam=0.7)
    assert isinstance(loss, ImitationLoss)
    state = np.mean((x_pred.numpy() - x_obs.numpy()) ** 2)
    action = np.mean(np.sum((u_pred.numpy() - u_obs.numpy()) ** 2, axis=-1))
    assert_allclose([loss.state.item(), loss.action.item()], [state, action], rtol=1e-12)
    assert loss.total.item() == pytest.approx(state + 0.7 * action, rel=1e-12)
    assert loss.total.ndim == 0


def test_imitation_loss_mask_skips_missing_hours() -> None:
    g = torch.Generator().manual_seed(4)
    B, T = 3, 10
    x_pred = torch.randn(B, T, generator=g, dtype=DT, requires_grad=True)
    u_pred = torch.randn(B, T, 2, generator=g, dtype=DT, requires_grad=True)
    x_obs, u_obs = (
        torch.randn(B, T, generator=g, dtype=DT),
        torch.randn(B, T, 2, generator=g, dtype=DT),
    )
    mask = torch.rand(B, T, generator=g) > 0.3
    x_obs[~mask] = math.nan
    u_obs[~mask] = math.nan
    loss = imitation_loss(x_pred, x_obs, u_pred, u_obs, lam=2.0, mask=mask)
    kept = mask.numpy()
    state = np.mean((x_pred.detach().numpy() - x_obs.numpy())[kept] ** 2)
    action = np.mean(np.sum((u_pred.detach().numpy() - u_obs.numpy())[kept] ** 2, axis=-1))
    assert loss.state.item() == pytest.approx(state, rel=1e-12)
    assert loss.action.item() == pytest.approx(action, rel=1e-12)
    gx, gu = torch.autograd.grad(loss.total, (x_pred, u_pred))
    assert bool(torch.isfinite(gx).all()) and bool(torch.isfinite(gu).all())
    assert bool((gx[~mask] == 0).all())
    nothing = imitation_loss(x_pred, x_obs, u_pred, u_obs, lam=1.0, mask=torch.zeros_like(mask))
    assert nothing.total.item() == 0.0


def test_imitation_loss_rejects_bad_input() -> None:
    x = torch.zeros(2, 3, dtype=DT)
    u = torch.zeros(2, 3, 2, dtype=DT)
    with pytest.raises(ValueError, match="u_obs_kw"):
        imitation_loss(x, x, u, u[:, :2], lam=1.0)
    with pytest.raises(ValueError, match="mask"):
        imitation_loss(x, x, u, u, lam=1.0, mask=torch.ones(2, 3))
    with pytest.raises(ValueError, match="lam"):
        imitation_loss(x, x, u, u, lam=-1.0)
