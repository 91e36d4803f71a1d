r"""The non-quadratic reward of Eq. 7 used to calibrate θ_cost.

Derivations and details: docs/model.md, "The reward (Eq. 7)".
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["reward_eq7"]


def _weight(
    name: str, value: float | Tensor, shapes: tuple[tuple[int, ...], ...], like: Tensor
) -> Tensor:
    """A price as a tensor broadcastable against (B, T), checked against ``shapes``."""
    if not isinstance(value, Tensor):
        return torch.as_tensor(float(value), dtype=like.dtype, device=like.device)
    if tuple(value.shape) not in shapes:
        raise ValueError(
            f"{name}: expected a float or a tensor of shape "
            f"{' or '.join(map(str, shapes))}, got {tuple(value.shape)}"
        )
    if not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name}: contains non-finite values")
    return value[:, None] if value.ndim == 1 else value


def reward_eq7(
    x_c: Tensor,
    u_kw: Tensor,
    x_target_c: Tensor,
    *,
    w_c: float | Tensor = 0.2,
    w_e: float | Tensor = 0.15,
    w_d: float | Tensor = 0.8,
    dt_h: float = 1.0,
    band_c: float | Tensor = 0.0,
    below_only: Tensor | None = None,
) -> Tensor:
    """Eq. 7 reward ($, higher is better) of B planned trajectories.

    Parameters
    ----------
    x_c:
        (B, T) planned temperature at the end of each step, °C.
    u_kw:
        (B, T, 2) planned heat-pump and backup-heater power, kW.
    x_target_c:
        (B, T) target for the temperature at the end of each step, °C.
    w_c:
        Discomfort price, $/°C/h: float or (B,).
    w_e:
        Energy price, $/kWh: float, (B,) or (B, T) (hourly tariff).
    w_d:
        Peak-demand price, $/kW: float or (B,).
    dt_h:
        Step length in hours.
    band_c:
        Comfort band half-width in °C (float or (B,)) inside which no discomfort is charged.
    below_only:
        Optional (B, T) bool: steps where only being colder than the target is discomfort.

    Returns
    -------
    Tensor
        (B,) reward in $.
    """
    if x_c.ndim != 2:
        raise ValueError(f"x_c: expected shape (B, T), got {tuple(x_c.shape)}")
    B, T = x_c.shape
    if tuple(u_kw.shape) != (B, T, 2):
        raise ValueError(f"u_kw: expected shape {(B, T, 2)}, got {tuple(u_kw.shape)}")
    if tuple(x_target_c.shape) != (B, T):
        raise ValueError(f"x_target_c: expected shape {(B, T)}, got {tuple(x_target_c.shape)}")
    if not dt_h > 0:
        raise ValueError(f"dt_h: must be positive, got {dt_h}")
    per_building = ((B,),)
    wc = _weight("w_c", w_c, per_building, x_c)
    we = _weight("w_e", w_e, ((B,), (B, T)), x_c)
    wd = _weight("w_d", w_d, per_building, x_c)
    band = _weight("band_c", band_c, per_building, x_c)
    if bool((band < 0).any()):
        raise ValueError("band_c: must be ≥ 0")
    power_kw = u_kw.sum(-1)
    deviation_c = (x_c - x_target_c).abs()
    if below_only is not None:
        if tuple(below_only.shape) != (B, T) or below_only.dtype != torch.bool:
            raise ValueError(f"below_only: expected a bool tensor of shape {(B, T)}")
        deviation_c = torch.where(below_only, torch.clamp(x_target_c - x_c, min=0.0), deviation_c)
    discomfort_c = torch.clamp(deviation_c - band, min=0.0)
    running = (we * power_kw + wc * discomfort_c).sum(1)
    peak_kw = power_kw.amax(1)
    wd_b = wd[:, 0] if wd.ndim == 2 else wd
    return -wd_b * peak_kw - dt_h * running
