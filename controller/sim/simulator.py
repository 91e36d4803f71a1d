r"""Ground-truth house simulator: exact zero-order-hold steps of 5 minutes, batched.

Derivations and details: docs/simulation.md, "The ground-truth simulator".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from numpy.typing import ArrayLike, NDArray

from controller.model.params import ThermalParams
from controller.model.thermal import CopModel, discretise
from controller.sim.house import House
from controller.sim.weather import WeatherYear

SIM_DT_H = 5.0 / 60.0
TELEMETRY_COLUMNS = ("ts", "t_in_c", "t_out_c", "q_sol_wm2", "p_hp_kw", "p_bh_kw")
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class StepDynamics:
    """``z[k+1] = Ad z[k] + G[k] u[k] + h[k]`` for B houses with n state nodes.

    Attributes
    ----------
    Ad:
        (B, n, n) state transition over one step.
    G:
        (B, N, n, 2) °C per kW of heat-pump and backup power held over step k.
    h:
        (B, N, n) affine drive in °C (outdoor, mass, solar and internal gains).
    """

    Ad: FloatArray
    G: FloatArray
    h: FloatArray


@dataclass(frozen=True)
class TrueHouse:
    """The ground truth of B houses sharing one state structure (n = 1 or 2 nodes)."""

    params: ThermalParams
    cop: CopModel
    u_max_kw: FloatArray  # (B, 2): heat-pump and backup electrical power limits
    internal_gains_kw: FloatArray  # (B, 24) by local hour of day
    noise_std_c: FloatArray  # (B,)
    inv_c_m: FloatArray | None  # (B,) 1/C_m in °C/kWh, 0 for a constant T_m; None: n = 1
    seeds: tuple[int, ...]

    @classmethod
    def from_houses(cls, houses: Sequence[House]) -> TrueHouse:
        """Stack house files into one batch (they must share a COP model)."""
        if not houses:
            raise ValueError("houses: need at least one house")
        cops = {repr(h.cop()) for h in houses}
        if len(cops) != 1:
            raise ValueError(f"houses: a batch must share one COP model, got {sorted(cops)}")
        c_m = [h.simulator.C_m for h in houses]
        return cls(
            params=ThermalParams.from_dicts([h.theta_state for h in houses]),
            cop=houses[0].cop(),
            u_max_kw=np.array([[h.p_hp_max_kw, h.p_bh_max_kw] for h in houses], dtype=float),
            internal_gains_kw=np.array([h.simulator.internal_gains_kw for h in houses]),
            noise_std_c=np.array([h.simulator.sensor_noise_std_c for h in houses]),
            inv_c_m=None
            if all(c is None for c in c_m)
            else np.array([0 if c is None else 1 / c for c in c_m]),
            seeds=tuple(h.simulator.seed for h in houses),
        )

    @property
    def batch_size(self) -> int:
        """Number of houses B."""
        return int(self.u_max_kw.shape[0])

    @property
    def n_states(self) -> int:
        """Thermal nodes per house: 1, or 2 with a thermal-mass node."""
        return 1 if self.inv_c_m is None else 2

    def initial_state(self, t_in_c: FloatArray) -> FloatArray:
        """(B, n) state with air at ``t_in_c`` (B,) and the mass, if any, at θ_state T_m."""
        air = np.broadcast_to(np.asarray(t_in_c, dtype=float), (self.batch_size,))
        if self.n_states == 1:
            return air[:, None].copy()
        return np.stack([air, self.params.T_m.numpy()], axis=1)

    def gains_at(self, t_h: ArrayLike) -> FloatArray:
        """(B, N) internal gains (kW) at clock times ``t_h`` (N,) hours since local midnight."""
        hour = np.floor(np.mod(np.asarray(t_h, dtype=float), 24.0) + 1e-9).astype(int) % 24
        return self.internal_gains_kw[:, hour]

    def dynamics(
        self, t_out_c: FloatArray, q_sol_wm2: FloatArray, q_int_kw: FloatArray, dt_h: float
    ) -> StepDynamics:
        """Exact zero-order-hold dynamics of the B houses over N steps.

        Parameters
        ----------
        t_out_c, q_sol_wm2:
            (N,) outdoor temperature (°C) and solar irradiance (W/m²).
        q_int_kw:
            (B, N) internal gains, kW.
        dt_h:
            Step length, hours.
        """
        B, N = self.batch_size, int(np.shape(t_out_c)[0])
        t_out = torch.tensor(np.broadcast_to(t_out_c, (B, N)), dtype=torch.float64)
        q_sol = torch.tensor(np.broadcast_to(q_sol_wm2, (B, N)), dtype=torch.float64)
        p = self.params
        if self.inv_c_m is None:
            lin = discretise(p, t_out, q_sol, dt_h, self.cop)
            # The backup column of Bu is η·g/C, so g/C (°C per kW) is Bu[..., 1]/η.
            gain = (lin.Bu[..., 1] / p.eta[:, None]).numpy()
            h = lin.f.numpy() + gain * q_int_kw
            return StepDynamics(
                lin.A[:, :1, None].numpy(), lin.Bu.numpy()[:, :, None, :], h[..., None]
            )
        inv_c_m = torch.as_tensor(self.inv_c_m, dtype=torch.float64)
        a_c = torch.zeros(B, 2, 2, dtype=torch.float64)
        a_c[:, 0, 0] = -(1 / p.R_m + 1 / p.R_out) / p.C
        a_c[:, 0, 1] = 1 / (p.R_m * p.C)
        a_c[:, 1, 0] = inv_c_m / p.R_m
        a_c[:, 1, 1] = -inv_c_m / p.R_m
        aug = torch.zeros(B, 4, 4, dtype=torch.float64)
        aug[:, :2, :2] = a_c * dt_h
        aug[:, :2, 2:] = torch.eye(2, dtype=torch.float64) * dt_h
        expo = torch.linalg.matrix_exp(aug)
        ad, gamma = expo[:, :2, :2], expo[:, :2, 2:]
        b_air = (gamma[:, :, 0] / p.C[:, None]).numpy()  # (B, 2): °C per kW into the air node
        heat_per_kw = torch.stack([self.cop(t_out), p.eta[:, None].expand(B, N)], dim=-1).numpy()
        G = b_air[:, None, :, None] * heat_per_kw[:, :, None, :]
        drive_kw = (t_out / p.R_out[:, None] + p.alpha[:, None] * q_sol / 1000.0).numpy() + q_int_kw
        return StepDynamics(ad.numpy(), G, b_air[:, None, :] * drive_kw[..., None])


@dataclass(frozen=True)
class Telemetry:
    """The rows a gateway posts, for B houses over N steps (see docs/simulation.md)."""

    ts: pd.DatetimeIndex  # (N,)
    t_in_c: FloatArray  # (B, N) measured, with sensor noise
    t_out_c: FloatArray  # (B, N)
    q_sol_wm2: FloatArray  # (B, N)
    p_hp_kw: FloatArray  # (B, N)
    p_bh_kw: FloatArray  # (B, N)
    # (B, N) whether each row reached the controller (lost samples, controller.sim.field);
    # None: every row did
    received: NDArray[np.bool_] | None = None

    def kept(self, house: int = 0) -> NDArray[np.bool_]:
        """(N,) whether each of one house's rows was received."""
        n = self.t_in_c.shape[1]
        return np.ones(n, dtype=bool) if self.received is None else self.received[house]

    def frame(self, house: int = 0) -> pd.DataFrame:
        """One house's received rows as a DataFrame with columns :data:`TELEMETRY_COLUMNS`."""
        keep = self.kept(house)
        columns = {n: getattr(self, n)[house][keep] for n in TELEMETRY_COLUMNS[1:]}
        return pd.DataFrame({"ts": self.ts[keep], **columns})

    def rows(self, house: int = 0) -> list[dict[str, str | float]]:
        """One house's rows as JSON-ready dicts, ``ts`` in ISO 8601 with its UTC offset."""
        frame = self.frame(house)
        out = frame.drop(columns="ts").to_dict(orient="records")
        return [{"ts": t.isoformat(), **r} for t, r in zip(frame["ts"], out, strict=True)]


class HouseSimulator:
    """Steps B true houses through ``n_steps`` 5-minute steps from clock time ``t0_h``.

    Parameters
    ----------
    truth:
        The true houses.
    weather:
        The outdoor conditions, shared by the batch.
    t0_h:
        Start, hours since 00:00 on 1 January of the weather year.
    n_steps:
        Number of steps to simulate.
    t_in0_c:
        (B,) or scalar initial indoor temperature, °C (the mass starts at θ_state T_m).
    dt_h:
        Step length in hours, 5 minutes by default.
    """

    def __init__(
        self,
        truth: TrueHouse,
        weather: WeatherYear,
        t0_h: float,
        n_steps: int,
        t_in0_c: FloatArray | float,
        dt_h: float = SIM_DT_H,
    ) -> None:
        self.truth, self.weather, self.dt_h = truth, weather, dt_h
        self.t_h = t0_h + dt_h * np.arange(n_steps + 1, dtype=np.float64)  # step boundaries
        starts = self.t_h[:-1]
        self.t_out_c, self.q_sol_wm2 = weather.t_out_at(starts), weather.ghi_at(starts)
        self.q_int_kw = truth.gains_at(starts)
        self.dyn = truth.dynamics(self.t_out_c, self.q_sol_wm2, self.q_int_kw, dt_h)
        B = truth.batch_size
        noise = [np.random.default_rng(s).standard_normal(n_steps + 1) for s in truth.seeds]
        self.noise_c = truth.noise_std_c[:, None] * np.stack(noise)
        # Field faults (controller.sim.field): reading resolution (0: exact) and received rows.
        self.sensor_resolution_c = 0.0
        self.received: NDArray[np.bool_] | None = None
        self.z = np.zeros((B, n_steps + 1, truth.n_states))  # true states at step boundaries
        self.z[:, 0] = truth.initial_state(np.asarray(t_in0_c, dtype=float))
        self.u_kw = np.zeros((B, n_steps, 2))
        self.k = 0

    @property
    def n_steps(self) -> int:
        """Number of 5-minute steps simulated so far."""
        return int(self.u_kw.shape[1])

    @property
    def state(self) -> FloatArray:
        """(B, n) true state now (privileged: only the oracle may read it)."""
        return self.z[:, self.k]

    def measured_t_in_c(self) -> FloatArray:
        """(B,) indoor temperature the thermostat reports now, with sensor noise."""
        return self._read(self.z[:, self.k, 0] + self.noise_c[:, self.k])

    def _read(self, t_c: FloatArray) -> FloatArray:
        q = self.sensor_resolution_c
        return t_c if q <= 0 else np.round(t_c / q) * q

    def step(self, p_hp_kw: FloatArray | float, p_bh_kw: FloatArray | float) -> FloatArray:
        """Apply powers (clipped to [0, limit]) for one step; returns the applied (B, 2)."""
        if self.k >= self.n_steps:
            raise RuntimeError("simulator: no steps left")
        B = self.truth.batch_size
        u = np.stack([np.broadcast_to(p_hp_kw, (B,)), np.broadcast_to(p_bh_kw, (B,))], axis=1)
        u = np.clip(np.nan_to_num(u.astype(float)), 0.0, self.truth.u_max_kw)
        k = self.k
        z_next = np.einsum("bij,bj->bi", self.dyn.Ad, self.z[:, k])
        z_next += np.einsum("bij,bj->bi", self.dyn.G[:, k], u) + self.dyn.h[:, k]
        self.z[:, k + 1], self.u_kw[:, k] = z_next, u
        self.k += 1
        return u

    def telemetry(self, start: int = 0) -> Telemetry:
        """Telemetry rows of the steps taken so far, from step ``start`` on."""
        k, B = self.k, self.truth.batch_size
        steps = slice(start, k)
        n = max(k - start, 0)
        return Telemetry(
            ts=self.weather.timestamps(self.t_h[steps]),
            t_in_c=self._read(self.z[:, steps, 0] + self.noise_c[:, steps]),
            t_out_c=np.broadcast_to(self.t_out_c[steps], (B, n)).copy(),
            q_sol_wm2=np.broadcast_to(self.q_sol_wm2[steps], (B, n)).copy(),
            p_hp_kw=self.u_kw[:, steps, 0].copy(),
            p_bh_kw=self.u_kw[:, steps, 1].copy(),
            received=None if self.received is None else self.received[:, steps].copy(),
        )
