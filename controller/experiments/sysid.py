r"""Fig. 1 of the paper: online system identification in a simulated 2R1C house.

Derivations and details: docs/simulation.md, "Experiment: online system identification (Fig. 1)".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from controller.experiments.common import HourlyInputs, hourly_inputs
from controller.experiments.sysid_config import KINDS, Kind, ProgressCallback, SysIdExperimentConfig
from controller.experiments.sysid_online import online_phase, reporter
from controller.learning import (
    HourlyData,
    ImitationConfig,
    RewardWeights,
    imitate,
    initial_cost_guess,
)
from controller.learning.synthetic import Weather, reactive_thermostat
from controller.model.params import (
    STATE_NAMES,
    BoundedParameterisation,
    CostParams,
    ParamBounds,
    ThermalParams,
)
from controller.model.schedule import ComfortSchedule
from controller.model.thermal import DEFAULT_COP, CopModel
from controller.sim.weather import WeatherYear, day_start_h

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SysIdRun:
    """One parameterisation's batch of conditions over H online hours (index 0: start).

    Attributes
    ----------
    kind:
        ``"unconstrained"`` or ``"bounded"``.
    conditions:
        Names of the C conditions, in batch order.
    theta:
        (H + 1, C, 6) θ_state after each hour's update, columns in STATE_NAMES order.
    l_sysid:
        (H + 1, C) range-normalised SysID loss (docs/simulation.md).
    l_state:
        (H + 1, C) one-step :math:`\\mathcal{L}_{state}` (°C²) of the current θ_state on
        the most recent ``window_h`` hours (NaN where it cannot predict).
    inside:
        (H + 1, C) bool, θ_state finite and inside the physical bounds.
    fallback_hours:
        (C,) hours in which the θ_state could not be planned with (thermostat acted).
    imitation:
        Final imitation losses and whether the imitation θ_state is inside the bounds.
    """

    kind: Kind
    conditions: tuple[str, ...]
    theta: FloatArray
    l_sysid: FloatArray
    l_state: FloatArray
    inside: NDArray[np.bool_]
    fallback_hours: NDArray[np.int64]
    imitation: dict[str, Any]


@dataclass(frozen=True)
class SysIdExperiment:
    """Both parameterisations' runs, the truth and the bounds."""

    config: SysIdExperimentConfig
    theta_true: FloatArray  # (6,)
    bounds: ParamBounds
    t_h: FloatArray  # (H + 1,) clock time of each record
    runs: dict[str, SysIdRun]

    def summary(self) -> dict[str, Any]:
        """JSON-ready: per parameterisation and condition the final θ_state, losses and
        whether it ever left (or ends outside) the physical bounds."""
        out: dict[str, Any] = {
            "theta_true": dict(zip(STATE_NAMES, self.theta_true.tolist(), strict=True)),
            "bounds": self.bounds.to_dict(),
            "l_sysid": "sum over the 6 parameters of ((true - pred) / (high - low))^2",
            "online_hours": int(self.t_h.shape[0] - 1),
            "runs": {},
        }
        for kind, run in self.runs.items():
            conditions = {}
            for c, name in enumerate(run.conditions):
                final = ThermalParams.from_tensor(torch.as_tensor(run.theta[-1, c : c + 1]))
                conditions[name] = {
                    "final_theta_state": _finite_dict(run.theta[-1, c]),
                    "initial_theta_state": _finite_dict(run.theta[0, c]),
                    "l_sysid_initial": _finite(run.l_sysid[0, c]),
                    "l_sysid_final": _finite(run.l_sysid[-1, c]),
                    "l_state_initial_c2": _finite(run.l_state[0, c]),
                    "l_state_final_c2": _finite(run.l_state[-1, c]),
                    "ever_left_bounds": bool(not run.inside[:, c].all()),
                    "hours_outside_bounds": int((~run.inside[:, c]).sum()),
                    "final_violations": self.bounds.violations(final)[0],
                    "fallback_hours": int(run.fallback_hours[c]),
                }
            out["runs"][kind] = {
                "imitation": run.imitation,
                "conditions": conditions,
                "any_left_bounds": bool(not run.inside.all()),
            }
        return out


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _finite_dict(row: FloatArray) -> dict[str, float | None]:
    return {n: _finite(v) for n, v in zip(STATE_NAMES, row.tolist(), strict=True)}


def _history(
    truth: ThermalParams,
    inputs: HourlyInputs,
    hours: int,
    u_max: Tensor,
    noise: Tensor,
    cop: CopModel,
) -> tuple[HourlyData, Tensor]:
    """Thermostat history (a batch of one) and the true temperature at its end."""
    weather = Weather(
        torch.as_tensor(inputs.t_out_c[None, :hours]),
        torch.as_tensor(inputs.q_sol_wm2[None, :hours]),
    )
    setpoint = torch.as_tensor(inputs.target_c[None, 1 : hours + 1])
    x, u = reactive_thermostat(
        truth,
        weather,
        setpoint,
        x0_c=float(inputs.target_c[0]),
        p_hp_max_kw=float(u_max[0, 0]),
        p_bh_max_kw=float(u_max[0, 1]),
        cop=cop,
    )
    data = HourlyData.create(
        t_in_c=x[:, :hours] + noise[None, :hours],
        t_out_c=weather.t_out_c,
        q_sol_wm2=weather.q_sol_wm2,
        u_kw=u,
    )
    return data, x[:, hours]


def run_sysid_experiment(
    theta_true: ThermalParams,
    u_max_kw: tuple[float, float],
    weather: WeatherYear,
    schedule: ComfortSchedule,
    config: SysIdExperimentConfig | None = None,
    *,
    kinds: tuple[Kind, ...] = KINDS,
    cop: CopModel = DEFAULT_COP,
    progress: ProgressCallback | None = None,
) -> SysIdExperiment:
    """Run Fig. 1's conditions for each parameterisation in ``kinds``.

    Parameters
    ----------
    theta_true:
        θ_state of the simulated house (a batch of one).
    u_max_kw:
        Heat-pump and backup electrical power limits, kW.
    weather, schedule:
        The weather year and the comfort schedule.
    config:
        Options; defaults to :class:`SysIdExperimentConfig`.
    kinds:
        Parameterisations to run.
    cop:
        COP model of the house (and of the agent's model).
    progress:
        Called as ``progress(kind, hours_done, hours_total)`` after every online hour.
    """
    cfg = config or SysIdExperimentConfig()
    dtype = torch.float64
    H_hist, H_on = 24 * cfg.history_days, 24 * cfg.online_days
    t0 = day_start_h(cfg.start_day) - H_hist
    # One spare day of weather so the last online plan has a full 24-hour forecast.
    inputs = hourly_inputs(weather, schedule, t0, H_hist + H_on + 25)
    truth = theta_true.to(dtype)
    u_max = torch.tensor([u_max_kw], dtype=dtype)
    gen = torch.Generator().manual_seed(cfg.seed)
    n_cond = 2 + cfg.seeds
    noise = cfg.noise_c * torch.randn(n_cond, H_hist + H_on + 1, generator=gen, dtype=dtype)
    history, x_end = _history(truth, inputs, H_hist, u_max, noise[0], cop)
    target_hist = torch.as_tensor(inputs.target_c[None, :H_hist])
    seed_raw = 4.0 * torch.rand(cfg.seeds, 6, generator=gen, dtype=dtype) - 2.0
    seed_params = BoundedParameterisation(cfg.bounds).to_params(seed_raw).stack()
    centre = BoundedParameterisation(cfg.bounds).to_params(torch.zeros(1, 6, dtype=dtype))
    guess = initial_cost_guess(RewardWeights(), u_max)
    theta_true_t = truth.stack()[0]
    runs: dict[str, SysIdRun] = {}
    for kind in kinds:
        imit = imitate(
            history,
            target_hist,
            u_max,
            centre,
            guess,
            ImitationConfig(
                epochs=cfg.imitation_epochs, lam=cfg.imitation_lam, kind=kind, bounds=cfg.bounds
            ),
            cop=cop,
        )
        init = torch.cat([imit.params.stack().expand(2, 6), seed_params])
        cost = CostParams(*(v.expand(n_cond).clone() for v in imit.cost.stack()[0]))
        run = online_phase(
            kind,
            init,
            cost,
            truth,
            history,
            x_end,
            inputs,
            u_max.expand(n_cond, 2),
            noise,
            cfg,
            cop,
            reporter(progress, kind, H_on),
        )
        imitation = {
            "loss_state_c2": float(imit.loss_state[-1, 0]),
            "loss_action_kw2": float(imit.loss_action[-1, 0]),
            "theta_state": _finite_dict(imit.params.stack()[0].numpy()),
            "theta_cost": imit.cost.to_dicts()[0],
            "within_bounds": bool(imit.within_bounds[0]),
        }
        names = ("imitation", "imitation+exploration", *(f"seed {k}" for k in range(cfg.seeds)))
        runs[kind] = SysIdRun(kind, names, *run, imitation=imitation)
    t_h = inputs.t_h[H_hist : H_hist + H_on + 1]
    return SysIdExperiment(cfg, theta_true_t.numpy(), cfg.bounds, t_h, runs)
