"""Physical defaults for parameters the data cannot speak to yet.

A parameter whose input never varied in the data has no effect on the fit: the backup
heater's efficiency η when the backup never ran is in the null space of the state loss
(see :mod:`controller.learning.identifiability`), and the optimiser leaves it wherever
its start was (the middle of the bounds, η ≈ 0.55). The plan must not lean on such a
number, so :func:`hold_unexcited_at_defaults` sets it to a physical default — η = 1 for
resistive backup heat, which turns its electricity into heat — until data with the
backup running move it (the online updates refit from it). With no effect on the data,
the fit's predictions, losses and the other parameters are unchanged by it.
"""

from __future__ import annotations

import torch

from controller.learning.data import HourlyData
from controller.model.params import STATE_NAMES, ThermalParams

#: Efficiency of resistive backup heat, the default before the data determine η.
DEFAULT_ETA = 1.0
#: Backup energy (kWh) below which the data say nothing about η.
MIN_BACKUP_KWH = 1e-6


def hold_unexcited_at_defaults(
    params: ThermalParams, data: HourlyData, *, dt_h: float = 1.0
) -> tuple[ThermalParams, torch.Tensor]:
    """θ_state (B,) with η at :data:`DEFAULT_ETA` where the backup never ran in ``data``
    (over its valid transitions), and the (B,) bool of where it was set."""
    valid = data.valid_transitions()
    backup_kwh = (data.u_kw[:, :-1, 1] * valid).sum(1) * dt_h
    unexcited = backup_kwh < MIN_BACKUP_KWH
    theta = params.stack().clone()
    j = STATE_NAMES.index("eta")
    theta[:, j] = torch.where(unexcited, torch.full_like(theta[:, j], DEFAULT_ETA), theta[:, j])
    return ThermalParams.from_tensor(theta), unexcited
