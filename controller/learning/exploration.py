r"""Opt-in exploration: decaying Gaussian noise on the applied actions ("Imitation +
Exploration" of the paper, Section 3.1).

At hour h since exploration started, the applied power of channel j is

.. math::

    \tilde u_j = \mathrm{clip}\big(u_j + \sigma_j(h)\,\varepsilon_j,\ u_j^{min},\ u_j^{max}\big),
    \qquad \sigma_j(h) = \sigma_{0,j}\, 2^{-h / h_{1/2}}, \qquad \varepsilon \sim \mathcal N(0, 1).

The noise is drawn from a generator seeded by ``(seed, h)``, so it is reproducible and
needs no state to store: the service keeps only the seed and the start hour. Exploration
excites the house so that the action-related parameters (C, η) become identifiable;
the paper found it does not make every parameter converge, see
:mod:`controller.learning.identifiability` for what the data do determine.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from controller.learning.errors import LearningError


@dataclass(frozen=True)
class Exploration:
    """Decaying Gaussian exploration noise.

    Attributes
    ----------
    sigma0_kw:
        Initial standard deviation of the (heat pump, backup heater) noise, kW.
    half_life_h:
        Hours after which the standard deviation has halved.
    seed:
        Seed of the noise; the draw at hour h depends only on (seed, h).
    """

    sigma0_kw: tuple[float, float] = (0.5, 0.0)
    half_life_h: float = 168.0
    seed: int = 0

    def __post_init__(self) -> None:
        if len(self.sigma0_kw) != 2 or min(self.sigma0_kw) < 0:
            raise LearningError(f"sigma0_kw: need two values ≥ 0 kW, got {self.sigma0_kw}")
        if not self.half_life_h > 0:
            raise LearningError(f"half_life_h: must be positive, got {self.half_life_h}")

    def sigma_kw(self, hour: int) -> Tensor:
        """(2,) standard deviation at ``hour`` (≥ 0) since exploration started, kW."""
        if hour < 0:
            raise LearningError(f"hour: must be ≥ 0, got {hour}")
        decay = 2.0 ** (-hour / self.half_life_h)
        return torch.tensor(self.sigma0_kw, dtype=torch.float64) * decay

    def perturb(
        self, u_kw: Tensor, u_min_kw: Tensor | float, u_max_kw: Tensor | float, hour: int
    ) -> Tensor:
        """Add the hour's noise to the actions and clip them to the box.

        Parameters
        ----------
        u_kw:
            (..., 2) planned powers, kW (typically (B, 2): the action applied this hour).
        u_min_kw, u_max_kw:
            Box bounds broadcastable to ``u_kw``, kW.
        hour:
            Hours since exploration started.

        Returns
        -------
        Tensor
            Same shape as ``u_kw``, inside the box.
        """
        if u_kw.shape[-1] != 2:
            raise LearningError(f"u_kw: last dimension must be 2, got {tuple(u_kw.shape)}")
        gen = torch.Generator().manual_seed(_mix(self.seed, hour))
        eps = torch.randn(u_kw.shape, generator=gen, dtype=torch.float64).to(u_kw.dtype)
        noisy = u_kw + self.sigma_kw(hour).to(u_kw.dtype) * eps
        lo = torch.as_tensor(u_min_kw, dtype=u_kw.dtype)
        hi = torch.as_tensor(u_max_kw, dtype=u_kw.dtype)
        return torch.minimum(torch.maximum(noisy, lo), hi)


def _mix(seed: int, hour: int) -> int:
    # A fixed odd multiplier spreads (seed, hour) pairs over distinct 63-bit seeds.
    return (seed * 0x9E3779B97F4A7C15 + hour) % (2**63 - 1)
