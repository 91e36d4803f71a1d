"""Heat-pump coefficient of performance as a function of outdoor temperature.

The model only needs a callable ``cop(t_out_c) -> Tensor`` of the same shape; any
replacement the user supplies must be positive and finite over the temperatures it sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class StaffellCop:
    r"""Air-source heat-pump COP after Staffell et al. (2012).

    .. math:: \mathrm{COP} = 6.81 - 0.121\,\Delta T + 0.000630\,\Delta T^2,
              \qquad \Delta T = T_\mathrm{sink} - T_\mathrm{out}

    from the regression over field and laboratory data for air-source heat pumps in
    Staffell, Brett, Brandon & Hawkes, "A review of domestic heat pumps", Energy &
    Environmental Science 5 (2012) 9291–9306, Eq. 3. The fit is valid for
    ΔT between 15 and 60 K; ΔT is clipped to that range so the curve is never
    extrapolated (the COP is then held at its edge value).

    Parameters
    ----------
    t_sink_c:
        Supply (sink) temperature in °C; 35 °C suits an air-to-air or low-temperature
        hydronic system.
    dt_min_k, dt_max_k:
        The range of ΔT in kelvin over which the regression is valid.
    """

    t_sink_c: float = 35.0
    dt_min_k: float = 15.0
    dt_max_k: float = 60.0

    def __call__(self, t_out_c: Tensor) -> Tensor:
        """COP (dimensionless, > 1) for outdoor temperature ``t_out_c`` in °C, any shape."""
        delta_k = torch.clamp(self.t_sink_c - t_out_c, self.dt_min_k, self.dt_max_k)
        return 6.81 - 0.121 * delta_k + 0.000630 * delta_k**2


@dataclass(frozen=True)
class ConstantCop:
    """A constant COP, for tests and for equipment with a flat characteristic."""

    value: float = 3.0

    def __call__(self, t_out_c: Tensor) -> Tensor:
        """COP ``value`` broadcast to the shape of ``t_out_c``."""
        return torch.full_like(t_out_c, self.value)


def cop_from_name(name: str, **kwargs: float) -> StaffellCop | ConstantCop:
    """Build a COP model from its configuration name (``staffell`` or ``constant``).

    Raises
    ------
    ValueError
        For an unknown name.
    """
    if name == "staffell":
        return StaffellCop(**kwargs)
    if name == "constant":
        return ConstantCop(**kwargs)
    raise ValueError(f"cop: unknown COP model {name!r}; expected 'staffell' or 'constant'")
