r"""Hourly training data for the learning routines, batched over buildings.

Row ``k`` of every series describes hour ``k``: ``t_in_c[k]`` is the indoor temperature
at the start of the hour, while ``t_out_c[k]``, ``q_sol_wm2[k]`` and ``u_kw[k]`` are held
over the hour ``[k, k+1)``, as in the zero-order hold of Eq. 5. The transition
:math:`k \to k+1` therefore needs rows ``k`` and ``k+1``; it is *valid* when both rows
are observed (``mask`` true). A masked row breaks the series: rollouts restart from the
next observed temperature, and masked values never enter a loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import Tensor

from controller.learning.errors import LearningError

# Outside this range a reading is a unit or wiring error, not weather.
_T_RANGE_C = (-80.0, 80.0)


def _as_2d(name: str, value: Tensor, dtype: torch.dtype) -> Tensor:
    t = torch.as_tensor(value, dtype=dtype)
    if t.ndim == 1:
        t = t[None, :]
    if t.ndim != 2:
        raise LearningError(f"{name}: expected shape (B, N), got {tuple(t.shape)}")
    return t


@dataclass(frozen=True)
class HourlyData:
    """Validated hourly series for B buildings over N hours.

    Attributes
    ----------
    t_in_c:
        (B, N) indoor temperature at the start of each hour, °C.
    t_out_c:
        (B, N) outdoor temperature over each hour, °C.
    q_sol_wm2:
        (B, N) global solar irradiance over each hour, W/m².
    u_kw:
        (B, N, 2) mean electrical power of heat pump and backup heater, kW.
    mask:
        (B, N) bool, true where the hour is observed. Masked entries hold zeros.
    """

    t_in_c: Tensor
    t_out_c: Tensor
    q_sol_wm2: Tensor
    u_kw: Tensor
    mask: Tensor

    @classmethod
    def create(
        cls,
        *,
        t_in_c: Tensor,
        t_out_c: Tensor,
        q_sol_wm2: Tensor,
        u_kw: Tensor,
        mask: Tensor | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> HourlyData:
        """Check shapes and values and zero the masked entries.

        One-dimensional series (N,) are taken as a batch of one; ``u_kw`` may then be (N, 2).
        Non-finite values are allowed only where ``mask`` is false; with no mask, every row
        with a non-finite value is masked out.

        Parameters
        ----------
        t_in_c:
            (B, N) indoor temperature at the start of each hour, °C.
        t_out_c, q_sol_wm2:
            (B, N) outdoor temperature (°C) and solar irradiance (W/m²), hour means.
        u_kw:
            (B, N, 2) heat-pump and backup-heater powers, kW, hour means.
        mask:
            Optional (B, N) bool: observed hours.
        dtype:
            Dtype of the tensors.

        Raises
        ------
        LearningError
            Naming the field, for a wrong shape, an out-of-range temperature, a negative power
            or a non-finite value in an observed hour.
        """
        t_in = _as_2d("t_in_c", t_in_c, dtype)
        t_out = _as_2d("t_out_c", t_out_c, dtype)
        q_sol = _as_2d("q_sol_wm2", q_sol_wm2, dtype)
        u = torch.as_tensor(u_kw, dtype=dtype)
        if u.ndim == 2:
            u = u[None]
        if u.ndim != 3 or u.shape[-1] != 2:
            raise LearningError(f"u_kw: expected shape (B, N, 2), got {tuple(u.shape)}")
        shape = tuple(t_in.shape)
        for name, t in (("t_out_c", t_out), ("q_sol_wm2", q_sol), ("u_kw", u[..., 0])):
            if tuple(t.shape) != shape:
                raise LearningError(f"{name}: shape {tuple(t.shape)} does not match t_in_c {shape}")
        finite = (
            torch.isfinite(t_in)
            & torch.isfinite(t_out)
            & torch.isfinite(q_sol)
            & torch.isfinite(u).all(-1)
        )
        if mask is None:
            m = finite
        else:
            m = torch.as_tensor(mask, dtype=torch.bool)
            if m.ndim == 1:
                m = m[None]
            if tuple(m.shape) != shape:
                raise LearningError(f"mask: shape {tuple(m.shape)} does not match t_in_c {shape}")
            bad = m & ~finite
            if bool(bad.any()):
                b, k = (int(i) for i in bad.nonzero()[0])
                raise LearningError(f"data: non-finite value in observed hour {k} of building {b}")
        low, high = _T_RANGE_C
        for name, t in (("t_in_c", t_in), ("t_out_c", t_out)):
            out = m & ((t < low) | (t > high))
            if bool(out.any()):
                b, k = (int(i) for i in out.nonzero()[0])
                raise LearningError(
                    f"{name}: {float(t[b, k]):.4g} °C at hour {k} of building {b} is outside "
                    f"[{low:g}, {high:g}] °C"
                )
        negative = m[..., None] & (u < 0)
        if bool(negative.any()):
            b, k, j = (int(i) for i in negative.nonzero()[0])
            field = ("p_hp_kw", "p_bh_kw")[j]
            raise LearningError(f"{field}: negative power {float(u[b, k, j]):.4g} kW at hour {k}")
        zero = torch.zeros((), dtype=dtype)
        return cls(
            t_in_c=torch.where(m, t_in, zero),
            t_out_c=torch.where(m, t_out, zero),
            q_sol_wm2=torch.where(m, q_sol, zero),
            u_kw=torch.where(m[..., None], u, zero),
            mask=m,
        )

    @classmethod
    def from_hourly_means(
        cls,
        *,
        t_in_mean_c: ArrayLike,
        t_out_c: ArrayLike,
        q_sol_wm2: ArrayLike,
        p_hp_kw: ArrayLike,
        p_bh_kw: ArrayLike,
        observed: ArrayLike,
        dtype: torch.dtype = torch.float64,
    ) -> HourlyData:
        r"""From hourly *means* (as resampled telemetry gives), (N,) or (B, N) each.

        Powers and disturbances are hour means already, as the zero-order hold wants. The
        indoor temperature at the start of hour k is estimated as the mean of the two adjacent
        hourly means, :math:`x_k \approx (\bar x_{k-1} + \bar x_k)/2` (exact for a trend that
        is linear over the two hours), and hour k counts as observed only when hours k−1 and k
        both are, so hour 0 never is (docs/model.md, "The 2R1C model").

        Parameters
        ----------
        t_in_mean_c:
            Hourly mean indoor temperature, °C.
        t_out_c, q_sol_wm2:
            Hourly mean outdoor temperature (°C) and solar irradiance (W/m²).
        p_hp_kw, p_bh_kw:
            Hourly mean heat-pump and backup-heater powers, kW.
        observed:
            Bool: hours with enough samples.
        dtype:
            Dtype of the tensors.

        Raises
        ------
        LearningError
            As :meth:`create`.
        """
        arrays = [
            np.atleast_2d(np.asarray(a, dtype=np.float64))
            for a in (t_in_mean_c, t_out_c, q_sol_wm2, p_hp_kw, p_bh_kw)
        ]
        obs = np.atleast_2d(np.asarray(observed, dtype=bool))
        shapes = {a.shape for a in [*arrays, obs]}
        if len(shapes) != 1:
            raise LearningError(f"hourly means: every series needs the same shape, got {shapes}")
        t_mean = arrays[0]
        obs = obs & np.isfinite(arrays).all(0)
        boundary = np.full_like(t_mean, np.nan)
        boundary[:, 1:] = 0.5 * (t_mean[:, :-1] + t_mean[:, 1:])
        mask = np.zeros_like(obs)
        mask[:, 1:] = obs[:, :-1] & obs[:, 1:]
        return cls.create(
            t_in_c=torch.as_tensor(boundary),
            t_out_c=torch.as_tensor(arrays[1]),
            q_sol_wm2=torch.as_tensor(arrays[2]),
            u_kw=torch.as_tensor(np.stack([arrays[3], arrays[4]], axis=-1)),
            mask=torch.as_tensor(mask),
            dtype=dtype,
        )

    @property
    def batch_size(self) -> int:
        """Number of buildings B."""
        return int(self.t_in_c.shape[0])

    @property
    def hours(self) -> int:
        """Number of hours N."""
        return int(self.t_in_c.shape[1])

    def valid_transitions(self) -> Tensor:
        """(B, N−1) bool: transition k → k+1 has both rows observed."""
        return self.mask[:, :-1] & self.mask[:, 1:]

    def take_hours(self, start: int | None, stop: int | None) -> HourlyData:
        """Hours ``start:stop`` (Python slice semantics) of every series."""
        s = slice(start, stop)
        return HourlyData(
            self.t_in_c[:, s],
            self.t_out_c[:, s],
            self.q_sol_wm2[:, s],
            self.u_kw[:, s],
            self.mask[:, s],
        )

    def select(self, index: Tensor | slice | list[int]) -> HourlyData:
        """The data of a subset of buildings."""
        return HourlyData(
            self.t_in_c[index],
            self.t_out_c[index],
            self.q_sol_wm2[index],
            self.u_kw[index],
            self.mask[index],
        )
