r"""The oracle: receding-horizon linear programme of Eq. 7 with the true house and weather.

Derivations and details: docs/simulation.md, "The oracle".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linprog

from controller.kpis import CostWeights
from controller.model.schedule import ComfortSchedule
from controller.sim.closed_loop import Environment, Observation
from controller.sim.overrides import Equipment, OverrideSchedule
from controller.sim.simulator import TrueHouse

FloatArray = NDArray[np.float64]


class OracleError(RuntimeError):
    """The oracle's linear programme could not be solved."""


def away_at(schedule: ComfortSchedule, t_h: ArrayLike) -> NDArray[np.bool_]:
    """Whether the effective target at each clock time is an away period's (one-sided
    discomfort); all False for a plain comfort schedule. Same shape as ``t_h``."""
    t = np.asarray(t_h, dtype=np.float64)
    if isinstance(schedule, OverrideSchedule):
        return np.asarray(schedule.away_at_hours(t), dtype=bool)
    return np.zeros(t.shape, dtype=bool)


@dataclass(frozen=True)
class OraclePlan:
    """One house's LP solution over H hours of S sub-steps (M = H·S).

    Attributes
    ----------
    u_kw:
        (H, 2) hourly heat-pump and backup power.
    z:
        (M, n) true state after each sub-step.
    objective_usd:
        Optimal objective, $ (the sunk part of today's peak included).
    """

    u_kw: FloatArray
    z: FloatArray
    objective_usd: float


class OracleController:
    """Hourly receding-horizon LP with the true model and a perfect forecast."""

    name = "oracle"
    period_h = 1.0

    def __init__(
        self,
        truth: TrueHouse,
        env: Environment,
        weights: CostWeights,
        horizon_h: int = 24,
        equipment: Equipment | None = None,
    ) -> None:
        if horizon_h < 1:
            raise ValueError(f"horizon_h: must be ≥ 1, got {horizon_h}")
        self.truth, self.env, self.weights, self.horizon_h = truth, env, weights, horizon_h
        self.equipment = equipment or Equipment()
        self.sub_steps = round(1.0 / env.dt_h)
        # (house, day) -> largest hourly-mean power applied so far that day, kW
        self._day_peak: dict[tuple[int, int], float] = {}

    def plan(self, t0_h: float, z0: FloatArray, sunk_peak_kw: FloatArray) -> list[OraclePlan]:
        """LP plans for every house from clock time ``t0_h`` (whole hour) and state z0 (B, n).

        ``sunk_peak_kw`` (B,) is the peak already reached on the calendar day of ``t0_h``.
        """
        H, S, dt = self.horizon_h, self.sub_steps, self.env.dt_h
        t = t0_h + dt * np.arange(H * S, dtype=np.float64)
        dyn = self.truth.dynamics(
            self.env.weather.t_out_at(t), self.env.weather.ghi_at(t), self.truth.gains_at(t), dt
        )
        target = self.env.schedule.at_hours(t + dt)
        away = away_at(self.env.schedule, t + dt)
        t_out_hourly = self.env.weather.t_out_at(t).reshape(H, S).mean(axis=1)
        hours = t0_h + np.arange(H, dtype=float)
        price = self.weights.energy_price(hours)
        day = np.floor(hours / 24.0 + 1e-9)
        _, day_of_hour = np.unique(day, return_inverse=True)
        plans = []
        for b in range(self.truth.batch_size):
            plans.append(
                self._solve(
                    dyn.Ad[b],
                    dyn.G[b],
                    dyn.h[b],
                    z0[b],
                    target,
                    away,
                    price,
                    day_of_hour,
                    self.equipment.upper_bounds(t_out_hourly, self.truth.u_max_kw[b]),
                    float(sunk_peak_kw[b]),
                )
            )
        return plans

    def _solve(
        self,
        Ad: FloatArray,
        G: FloatArray,
        h: FloatArray,
        z0: FloatArray,
        target: FloatArray,
        away: NDArray[np.bool_],
        price: FloatArray,
        day_of_hour: NDArray[np.intp],
        u_hi: FloatArray,
        sunk_peak_kw: float,
    ) -> OraclePlan:
        """One house's LP; ``u_hi`` (H, 2) per-hour power bounds (lockouts, cap), kW;
        ``away`` (M,) sub-steps with one-sided discomfort."""
        H, S, dt = self.horizon_h, self.sub_steps, self.env.dt_h
        M, n = G.shape[0], Ad.shape[0]
        D = int(day_of_hour.max()) + 1
        iu_hp, iu_bh = np.arange(H), H + np.arange(H)
        iz = 2 * H + np.arange(M * n).reshape(M, n)  # z_{j+1}
        ie = 2 * H + M * n + np.arange(M)
        ip = 2 * H + M * n + M + np.arange(D)
        n_var = 2 * H + M * n + M + D
        hour_of = np.arange(M) // S

        # Equalities z_{j+1} − A_d z_j − G_j u_k = h_j (+ A_d z_0 for j = 0).
        eq_row = np.arange(M * n).reshape(M, n)
        rows: list[NDArray[np.intp]] = [eq_row.ravel()]
        cols: list[NDArray[np.intp]] = [iz.ravel()]
        vals: list[FloatArray] = [np.ones(M * n)]
        for i in range(n):
            for col in range(n):
                rows.append(eq_row[1:, i])
                cols.append(iz[:-1, col])
                vals.append(np.full(M - 1, -Ad[i, col]))
            rows += [eq_row[:, i], eq_row[:, i]]
            cols += [iu_hp[hour_of], iu_bh[hour_of]]
            vals += [-G[:, i, 0], -G[:, i, 1]]
        a_eq = sp.csr_array(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(M * n, n_var),
        )
        b_eq = h.copy()
        b_eq[0] += Ad @ z0
        b_eq = b_eq.ravel()

        # Epigraphs: −T_{j+1} − e_j ≤ −target (every step); T_{j+1} − e_j ≤ target
        # (two-sided steps only: away steps charge only being too cold); P_k − p_{d(k)} ≤ 0.
        r = np.arange(M)
        two = np.flatnonzero(~away)
        m2 = two.size
        ub_rows = [
            r,
            r,
            M + np.arange(m2),
            M + np.arange(m2),
            M + m2 + np.arange(H),
            M + m2 + np.arange(H),
            M + m2 + np.arange(H),
        ]
        ub_cols = [iz[:, 0], ie, iz[two, 0], ie[two], iu_hp, iu_bh, ip[day_of_hour]]
        ub_vals = [-np.ones(M), -np.ones(M), np.ones(m2), -np.ones(m2)]
        ub_vals += [np.ones(H), np.ones(H), -np.ones(H)]
        n_ub, b_cap = M + m2 + H, np.zeros(0)
        cap = self.equipment.power_cap_kw
        if math.isfinite(cap):  # household cap: P_HP,k + P_BH,k ≤ cap
            ub_rows += [n_ub + np.arange(H), n_ub + np.arange(H)]
            ub_cols += [iu_hp, iu_bh]
            ub_vals += [np.ones(H), np.ones(H)]
            n_ub, b_cap = n_ub + H, np.full(H, cap)
        a_ub = sp.csr_array(
            (np.concatenate(ub_vals), (np.concatenate(ub_rows), np.concatenate(ub_cols))),
            shape=(n_ub, n_var),
        )
        b_ub = np.concatenate([-target, target[two], np.zeros(H), b_cap])

        cost = np.zeros(n_var)
        cost[iu_hp] = cost[iu_bh] = price * (S * dt)
        cost[ie] = self.weights.w_c * dt
        cost[ip] = self.weights.w_d
        bounds = np.zeros((n_var, 2))
        bounds[:, 1] = np.inf
        bounds[iu_hp, 1], bounds[iu_bh, 1] = u_hi[:, 0], u_hi[:, 1]
        bounds[iz.ravel(), 0] = -np.inf
        bounds[ip[0], 0] = sunk_peak_kw
        res = linprog(
            cost, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs"
        )
        if res.status != 0 or res.x is None:
            raise OracleError(f"oracle: HiGHS did not solve the LP ({res.message})")
        x = res.x
        u = np.clip(np.stack([x[iu_hp], x[iu_bh]], axis=1), 0.0, u_hi)
        return OraclePlan(u_kw=u, z=x[iz], objective_usd=float(res.fun))

    def act(self, obs: Observation) -> tuple[FloatArray, FloatArray]:
        """Solve from the true state and apply the first hour's powers."""
        today = int(np.floor(obs.t_h / 24.0 + 1e-9))
        B = self.truth.batch_size
        sunk = np.array([self._day_peak.get((b, today), 0.0) for b in range(B)])
        plans = self.plan(obs.t_h, obs.true_state, sunk)
        u = np.stack([p.u_kw[0] for p in plans])  # (B, 2)
        for b in range(B):
            self._day_peak[(b, today)] = max(sunk[b], float(u[b].sum()))
        return u[:, 0], u[:, 1]
