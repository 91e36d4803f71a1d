"""Exploration noise: decay, box, reproducibility."""

from __future__ import annotations

import pytest
import torch
from numpy.testing import assert_allclose

from controller.learning import Exploration, LearningError


def test_noise_decays_with_half_life_and_stays_in_the_box() -> None:
    ex = Exploration(sigma0_kw=(1.0, 0.5), half_life_h=24.0, seed=3)
    assert_allclose(ex.sigma_kw(0).numpy(), [1.0, 0.5])
    assert_allclose(ex.sigma_kw(48).numpy(), [0.25, 0.125])
    u = torch.full((4000, 2), 1.0, dtype=torch.float64)
    lo = torch.tensor([0.0, 0.0], dtype=torch.float64)
    hi = torch.tensor([3.0, 1.2], dtype=torch.float64)
    out = ex.perturb(u, lo, hi, hour=0)
    assert ((out >= lo) & (out <= hi)).all()
    assert bool((out[:, 1] == 1.2).any()) and bool((out[:, 0] == 0.0).any())
    # In a wide box the noise has the scheduled spread.
    wide = ex.perturb(u, -100.0, 100.0, hour=0) - u
    assert_allclose(wide.std(0).numpy(), [1.0, 0.5], rtol=0.05)
    later = ex.perturb(u, -100.0, 100.0, hour=96) - u
    assert_allclose(later.std(0).numpy(), [1 / 16, 0.5 / 16], rtol=0.05)


def test_reproducible_per_seed_and_hour() -> None:
    u = torch.ones(3, 2, dtype=torch.float64)
    a = Exploration(seed=1).perturb(u, 0.0, 3.0, hour=5)
    b = Exploration(seed=1).perturb(u, 0.0, 3.0, hour=5)
    c = Exploration(seed=1).perturb(u, 0.0, 3.0, hour=6)
    d = Exploration(seed=2).perturb(u, 0.0, 3.0, hour=5)
    assert torch.equal(a, b)
    assert not torch.equal(a, c) and not torch.equal(a, d)
    # Default: no noise on the backup heater.
    assert torch.equal(a[:, 1], u[:, 1])


@pytest.mark.parametrize("kwargs", [{"sigma0_kw": (-1.0, 0.0)}, {"half_life_h": 0.0}])
def test_bad_settings_are_errors(kwargs: dict[str, object]) -> None:
    with pytest.raises(LearningError):
        Exploration(**kwargs)  # type: ignore[arg-type]
