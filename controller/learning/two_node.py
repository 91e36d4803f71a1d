r"""The two-node grey-box model (air and thermal mass) and its augmented Kalman filter.

State :math:`z = (T, T_m)` in °C, an integrating input disturbance :math:`d` in kW into
the air node; the 2R1C of :mod:`controller.model.thermal` is the case :math:`1/C_m = 0`.
Every tensor has the building first.

Derivations and details: docs/model.md, "The two-node model: exact discretisation, augmented
Kalman filter".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from controller.learning.data import HourlyData
from controller.model.params import ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel

# Physical range of the mass capacitance, kWh/°C (a flat's furniture to a heavy house).
C_M_BOUNDS_KWH_PER_C: tuple[float, float] = (0.5, 2000.0)
STRUCTURES: tuple[str, ...] = ("2R1C", "two-node")


class TwoNodeError(ValueError):
    """Malformed two-node parameters or inputs; the message names the field."""


@dataclass(frozen=True)
class TwoNodeParams:
    """θ_state of B buildings with a mass node.

    Attributes
    ----------
    base:
        C, R_m, R_out, eta, alpha as in :class:`~controller.model.params.ThermalParams`; ``T_m``
        (°C) is the mass temperature at the start of the data (the constant mass
        temperature of a 2R1C).
    inv_c_m:
        (B,) reciprocal mass capacitance 1/C_m in °C/kWh, ≥ 0; 0 is the 2R1C.
    """

    base: ThermalParams
    inv_c_m: Tensor

    def __post_init__(self) -> None:
        if tuple(self.inv_c_m.shape) != (self.base.batch_size,):
            raise TwoNodeError(
                f"inv_c_m: expected shape ({self.base.batch_size},), got "
                f"{tuple(self.inv_c_m.shape)}"
            )
        if not bool(torch.isfinite(self.inv_c_m).all()) or bool((self.inv_c_m < 0).any()):
            raise TwoNodeError("inv_c_m: must be finite and ≥ 0 (0: constant T_m)")

    @classmethod
    def two_r_one_c(cls, params: ThermalParams) -> TwoNodeParams:
        """The 2R1C as a two-node model with 1/C_m = 0."""
        return cls(params, torch.zeros_like(params.C))

    @property
    def batch_size(self) -> int:
        """Number of buildings B."""
        return self.base.batch_size

    @property
    def structure(self) -> list[str]:
        """Per building, ``"2R1C"`` or ``"two-node"``."""
        return [STRUCTURES[int(v > 0)] for v in self.inv_c_m.tolist()]

    @property
    def c_m_kwh_per_c(self) -> list[float | None]:
        """Per building C_m in kWh/°C, None for a 2R1C."""
        return [None if v == 0 else 1.0 / v for v in self.inv_c_m.tolist()]

    def select(self, index: Tensor | slice | list[int]) -> TwoNodeParams:
        """The parameters of the buildings ``index`` selects."""
        return TwoNodeParams(self.base.select(index), self.inv_c_m[index])


@dataclass(frozen=True)
class TwoNodeDynamics:
    r"""``z[k+1] = Ad z[k] + b (heat[k] + drive[k] + d)`` over T steps for B buildings.

    Attributes
    ----------
    Ad:
        (B, 2, 2) state transition over one step.
    b:
        (B, 2) °C per kW into the air node held over one step (air row first).
    heat_per_kw:
        (B, T, 2) heat into the air node per kW of electrical power: COP and η.
    drive_kw:
        (B, T) uncontrolled heat into the air node, kW: T_out/R_out + α Q_sol/1000.
    """

    Ad: Tensor
    b: Tensor
    heat_per_kw: Tensor
    drive_kw: Tensor

    def step(self, z_c: Tensor, k: int, u_kw: Tensor, d_kw: Tensor) -> Tensor:
        """(B, 2) state (T, T_m) after step ``k``, °C.

        Parameters
        ----------
        z_c:
            (B, 2) state (air, mass temperature) at the start of the step, °C.
        k:
            Index of the step, 0 ≤ k < T.
        u_kw:
            (B, 2) electrical power of heat pump and backup heater over the step, kW.
        d_kw:
            (B,) input disturbance into the air node over the step, kW.
        """
        q = (self.heat_per_kw[:, k] * u_kw).sum(-1) + self.drive_kw[:, k] + d_kw
        return torch.einsum("bij,bj->bi", self.Ad, z_c) + self.b * q[:, None]


def continuous_matrix(params: TwoNodeParams) -> Tensor:
    """(B, 2, 2) continuous-time system matrix A_c in 1/h (``docs/model.md``)."""
    p = params.base
    a_c = torch.zeros(params.batch_size, 2, 2, dtype=p.C.dtype)
    a_c[:, 0, 0] = -(1 / p.R_m + 1 / p.R_out) / p.C
    a_c[:, 0, 1] = 1 / (p.R_m * p.C)
    a_c[:, 1, 0] = params.inv_c_m / p.R_m
    a_c[:, 1, 1] = -params.inv_c_m / p.R_m
    return a_c


def discretise_two_node(
    params: TwoNodeParams,
    t_out_c: Tensor,
    q_sol_wm2: Tensor,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> TwoNodeDynamics:
    r"""Exact zero-order-hold discretisation of the two-node model.

    :math:`A_d = e^{A_c\Delta t}` and :math:`\Gamma = \int_0^{\Delta t} e^{A_c s}\,ds` are
    read off one matrix exponential of :math:`\begin{bmatrix}A_c & I\\0 & 0\end{bmatrix}
    \Delta t`; the air-node input column of Γ divided by C is ``b``.

    Parameters
    ----------
    params:
        θ_state and 1/C_m, each (B,).
    t_out_c, q_sol_wm2:
        (B, T) outdoor temperature (°C) and irradiance (W/m²) per step.
    dt_h:
        Step length, hours.
    cop:
        COP model.
    """
    if dt_h <= 0:
        raise TwoNodeError(f"dt_h: must be positive, got {dt_h}")
    B = params.batch_size
    if t_out_c.ndim != 2 or t_out_c.shape[0] != B or q_sol_wm2.shape != t_out_c.shape:
        raise TwoNodeError(
            f"t_out_c, q_sol_wm2: expected equal shapes (B={B}, T), got "
            f"{tuple(t_out_c.shape)}, {tuple(q_sol_wm2.shape)}"
        )
    p = params.base
    dtype = p.C.dtype
    aug = torch.zeros(B, 4, 4, dtype=dtype)
    aug[:, :2, :2] = continuous_matrix(params) * dt_h
    aug[:, :2, 2:] = torch.eye(2, dtype=dtype) * dt_h
    expo = torch.linalg.matrix_exp(aug)
    b = expo[:, :2, 2] / p.C[:, None]
    heat = torch.stack([cop(t_out_c), p.eta[:, None].expand_as(t_out_c)], dim=-1)
    drive = t_out_c / p.R_out[:, None] + p.alpha[:, None] * q_sol_wm2 / 1000.0
    return TwoNodeDynamics(Ad=expo[:, :2, :2], b=b, heat_per_kw=heat, drive_kw=drive)


def rollout_two_node(
    dyn: TwoNodeDynamics, z0_c: Tensor, u_kw: Tensor, d_kw: Tensor | None = None
) -> Tensor:
    """(B, T, 2) states (T, T_m) after each step, °C.

    Parameters
    ----------
    dyn:
        The discretised dynamics of B buildings over T steps.
    z0_c:
        (B, 2) initial state (air, mass temperature), °C.
    u_kw:
        (B, T, 2) electrical power of heat pump and backup heater per step, kW.
    d_kw:
        (B,) input disturbance into the air node, held over every step, kW (default 0).
    """
    d = torch.zeros_like(z0_c[:, 0]) if d_kw is None else d_kw
    z, out = z0_c, []
    for k in range(u_kw.shape[1]):
        z = dyn.step(z, k, u_kw[:, k], d)
        out.append(z)
    return torch.stack(out, dim=1)


@dataclass(frozen=True)
class FilterConfig:
    """Noise model of the augmented Kalman filter (variances per hour; ``docs/model.md``).

    Attributes
    ----------
    r_c2:
        Measurement noise variance of the hourly indoor reading, °C².
    q_air_c2, q_mass_c2:
        Process noise variance of the air and (two-node only) mass temperature per step.
    q_d_kw2:
        Random-walk variance of the input disturbance per step, kW².
    p0_mass_c2, p0_d_kw2:
        Prior variance of the mass temperature (two-node only) and of the disturbance.
    disturbance:
        False: no disturbance state (d held at 0), the plain state estimator.
    """

    r_c2: float = 0.02
    q_air_c2: float = 0.01
    q_mass_c2: float = 0.002
    q_d_kw2: float = 0.002
    p0_mass_c2: float = 4.0
    p0_d_kw2: float = 0.25
    disturbance: bool = True

    def __post_init__(self) -> None:
        values = (self.q_air_c2, self.q_mass_c2, self.q_d_kw2, self.p0_mass_c2, self.p0_d_kw2)
        if not self.r_c2 > 0 or not all(v >= 0 for v in values):
            raise TwoNodeError("FilterConfig: need r_c2 > 0 and every other variance ≥ 0")


@dataclass(frozen=True)
class FilterResult:
    """The filter over N hours for B buildings; state order (T, T_m, d).

    Attributes
    ----------
    posterior:
        (B, N, 3) state at the start of each hour after that hour's reading (the
        prediction where the hour is not observed).
    covariance:
        (B, N, 3, 3) its covariance.
    innovation:
        (B, N) reading minus predicted air temperature, °C (0 where not observed).
    end:
        (B, 3) predicted state at the end of the last hour (the start of the next).
    end_covariance:
        (B, 3, 3) its covariance.
    """

    posterior: Tensor
    covariance: Tensor
    innovation: Tensor
    end: Tensor
    end_covariance: Tensor


def _augmented(dyn: TwoNodeDynamics) -> Tensor:
    """(B, 3, 3) transition of (T, T_m, d)."""
    B = dyn.Ad.shape[0]
    F = torch.zeros(B, 3, 3, dtype=dyn.Ad.dtype)
    F[:, :2, :2] = dyn.Ad
    F[:, :2, 2] = dyn.b
    F[:, 2, 2] = 1.0
    return F


def kalman_filter(
    params: TwoNodeParams,
    data: HourlyData,
    config: FilterConfig | None = None,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> FilterResult:
    """Estimate (T, T_m, d) from the hourly readings with the augmented Kalman filter.

    The 2R1C buildings (1/C_m = 0) keep T_m at θ_state ``T_m`` (zero prior and process
    variance); without ``config.disturbance`` d stays 0. Unobserved hours are predicted
    only. The recursion runs in NumPy; the result is not differentiable.

    Parameters
    ----------
    params:
        θ_state and 1/C_m, each (B,); ``T_m`` is the mass temperature at the first hour.
    data:
        (B, N) hourly readings and inputs.
    config:
        Noise model; defaults to :class:`FilterConfig`.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    """
    cfg = config or FilterConfig()
    B, N = data.t_in_c.shape
    if params.batch_size != B:
        raise TwoNodeError(f"params: {params.batch_size} buildings against data's {B}")
    dtype = data.t_in_c.dtype
    with torch.no_grad():
        dyn = discretise_two_node(params, data.t_out_c, data.q_sol_wm2, dt_h, cop)
        F = _augmented(dyn).numpy()
        b = dyn.b.numpy()
        q_in = ((dyn.heat_per_kw * data.u_kw).sum(-1) + dyn.drive_kw).numpy()  # (B, N) kW
        t_m0 = params.base.T_m.detach().numpy()
        two = (params.inv_c_m > 0).numpy().astype(float)
    y = data.t_in_c.numpy()
    mask = data.mask.numpy()
    use_d = 1.0 if cfg.disturbance else 0.0
    Q = np.zeros((B, 3, 3))
    Q[:, 0, 0] = cfg.q_air_c2
    Q[:, 1, 1] = cfg.q_mass_c2 * two
    Q[:, 2, 2] = cfg.q_d_kw2 * use_d
    first = np.where(mask[:, 0], y[:, 0], t_m0)
    s = np.stack([first, t_m0, np.zeros(B)], axis=1)
    P = np.zeros((B, 3, 3))
    P[:, 0, 0] = np.where(mask[:, 0], cfg.r_c2, 4.0)
    P[:, 1, 1] = cfg.p0_mass_c2 * two
    P[:, 2, 2] = cfg.p0_d_kw2 * use_d
    Ft = F.transpose(0, 2, 1)
    drive = np.zeros((B, N, 3))
    drive[..., :2] = b[:, None, :] * q_in[..., None]
    posts = np.empty((B, N, 3))
    covs = np.empty((B, N, 3, 3))
    innovations = np.zeros((B, N))
    for k in range(N):
        obs = mask[:, k]
        innov = np.where(obs, y[:, k] - s[:, 0], 0.0)
        gain = P[:, :, 0] * (obs / (P[:, 0, 0] + cfg.r_c2))[:, None]  # (B, 3)
        s = s + gain * innov[:, None]
        P = P - gain[:, :, None] * P[:, None, 0, :]
        P = 0.5 * (P + P.transpose(0, 2, 1))
        posts[:, k], covs[:, k], innovations[:, k] = s, P, innov
        s = np.einsum("bij,bj->bi", F, s) + drive[:, k]
        P = F @ P @ Ft + Q

    def out(a: np.ndarray) -> Tensor:
        return torch.from_numpy(a).to(dtype)

    return FilterResult(out(posts), out(covs), out(innovations), out(s), out(P))


@dataclass(frozen=True)
class MultiStep:
    """Held-out multi-step prediction: ``mse_c2`` (B,) over ``count`` (B,) predictions."""

    mse_c2: Tensor
    count: Tensor


def multistep_errors(
    params: TwoNodeParams,
    data: HourlyData,
    starts: Tensor,
    horizon_h: int = 24,
    config: FilterConfig | None = None,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> tuple[Tensor, Tensor]:
    """Open-loop predictions from the filtered state at each start hour.

    The filter runs causally over ``data``; from its posterior at hour ``s`` (it has seen
    the readings up to ``s`` only) the model is rolled out ``horizon_h`` hours under the
    recorded inputs, d held. Returns the (B, S, H) errors prediction − reading (°C) and the
    (B, S, H) bool mask of the hours that count (observed, inside the data).

    Parameters
    ----------
    params:
        θ_state and 1/C_m, each (B,).
    data:
        (B, N) hourly readings and inputs.
    starts:
        (S,) int start hours, each in [0, N).
    horizon_h:
        Length H of each prediction, hours.
    config:
        Noise model of the filter; defaults to :class:`FilterConfig`.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    """
    res = kalman_filter(params, data, config, dt_h=dt_h, cop=cop)
    with torch.no_grad():
        dyn = discretise_two_node(params, data.t_out_c, data.q_sol_wm2, dt_h, cop)
        q_in = ((dyn.heat_per_kw * data.u_kw).sum(-1) + dyn.drive_kw).numpy()
        Ad, b = dyn.Ad.numpy(), dyn.b.numpy()
    y, mask = data.t_in_c.numpy(), data.mask.numpy()
    B, N = y.shape
    st = starts.numpy()
    S = st.shape[0]
    state = res.posterior.numpy()[:, st]  # (B, S, 3)
    z, d = state[..., :2], state[..., 2]
    errors = np.zeros((B, S, horizon_h))
    masks = np.zeros((B, S, horizon_h), dtype=bool)
    for h in range(horizon_h):
        k = st + h  # step taken
        kk = np.minimum(k, N - 1)
        target = np.minimum(k + 1, N - 1)
        z = np.einsum("bij,bsj->bsi", Ad, z) + b[:, None, :] * (q_in[:, kk] + d)[..., None]
        valid = (k + 1 < N)[None, :] & mask[:, target] & mask[:, kk]
        errors[..., h] = np.where(valid, z[..., 0] - y[:, target], 0.0)
        masks[..., h] = valid
    return torch.from_numpy(errors), torch.from_numpy(masks)


def heldout_mse(
    params: TwoNodeParams,
    data: HourlyData,
    first_h: int,
    horizon_h: int = 24,
    stride_h: int = 3,
    config: FilterConfig | None = None,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> MultiStep:
    """(B,) mean squared error (°C²) of the ``horizon_h``-step predictions started every
    ``stride_h`` hours from hour ``first_h`` on (the held-out part; the filter before it
    uses the readings up to each start only); NaN where no prediction counts.

    Parameters
    ----------
    params:
        θ_state and 1/C_m, each (B,).
    data:
        (B, N) hourly readings and inputs.
    first_h:
        First hour of the held-out part, 0 ≤ first_h < N − 1.
    horizon_h:
        Length of each prediction, hours.
    stride_h:
        Hours between two prediction starts.
    config:
        Noise model of the filter; defaults to :class:`FilterConfig`.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    """
    N = data.hours
    starts = torch.arange(first_h, max(first_h, N - 1), stride_h)
    if starts.numel() == 0:
        raise TwoNodeError(f"first_h: {first_h} leaves no held-out hour of {N}")
    err, valid = multistep_errors(params, data, starts, horizon_h, config, dt_h=dt_h, cop=cop)
    count = valid.sum((1, 2))
    mse = (err**2).sum((1, 2)) / count.clamp(min=1)
    mse = torch.where(count > 0, mse, torch.full_like(mse, float("nan")))
    return MultiStep(mse, count)


@dataclass(frozen=True)
class Estimate:
    """The filter's estimate at the start of the next hour, (B,) each: mass temperature
    (°C), input disturbance (kW) and their standard deviations."""

    t_mass_c: Tensor
    d_kw: Tensor
    t_mass_std_c: Tensor
    d_std_kw: Tensor
    t_air_c: Tensor = field(default_factory=lambda: torch.zeros(0))


def estimate_now(
    params: TwoNodeParams,
    data: HourlyData,
    config: FilterConfig | None = None,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> Estimate:
    """Run the filter over ``data`` and return the state after its last hour.

    Parameters
    ----------
    params:
        θ_state and 1/C_m, each (B,).
    data:
        (B, N) hourly readings and inputs.
    config:
        Noise model; defaults to :class:`FilterConfig`.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    """
    with torch.no_grad():
        res = kalman_filter(params, data, config, dt_h=dt_h, cop=cop)
    var = torch.diagonal(res.end_covariance, dim1=1, dim2=2).clamp(min=0)
    return Estimate(
        t_mass_c=res.end[:, 1],
        d_kw=res.end[:, 2],
        t_mass_std_c=var[:, 1].sqrt(),
        d_std_kw=var[:, 2].sqrt(),
        t_air_c=res.end[:, 0],
    )
