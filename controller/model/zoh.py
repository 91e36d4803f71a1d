r"""The zero-order-hold discretisation of :mod:`controller.model.thermal` as one autograd node,
for a handful of buildings on the CPU.

Derivations and details: docs/model.md, "Discretisation: the fused zero-order hold".
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from controller.solver import thresholds


def zoh_values(
    C: Tensor,
    R_m: Tensor,
    R_out: Tensor,
    T_m: Tensor,
    alpha: Tensor,
    eta: Tensor,
    t_out: Tensor,
    q_sol: Tensor,
    cop_k: Tensor,
    dt_h: float,
) -> tuple[Tensor, ...]:
    """The discretisation's values and intermediates in plain torch operations:
    :func:`controller.model.thermal.discretise`'s values (and, where the fused node does not
    apply, its autograd graph).

    Parameters
    ----------
    C, R_m, R_out, T_m, alpha, eta:
        θ_state, each (B, 1) (kWh/°C, °C/kW, °C/kW, °C, m², 1).
    t_out, q_sol:
        (B, T) outdoor temperature (°C) and solar irradiance (W/m²).
    cop_k:
        (B, T) COP of each step.
    dt_h:
        Step length, hours.

    Returns
    -------
    tuple of Tensor
        A (B, T), Bu (B, T, 2) in °C/kW, f (B, T) in °C and the intermediates a, A_d, g,
        γ (B, 1) and h (B, T).
    """
    C_, R_m_, R_out_ = C[:, None], R_m[:, None], R_out[:, None]
    a = -(1.0 / R_m_ + 1.0 / R_out_) / C_  # (B, 1), 1/h
    adt = a * dt_h
    A_d = torch.exp(adt)
    # expm1 keeps g = (e^{aΔt} − 1)/a accurate when |aΔt| is small.
    g = torch.expm1(adt) / a
    gain = g / C_
    Bu = gain[..., None] * torch.stack([cop_k, eta[:, None].expand_as(cop_k)], dim=-1)
    q_sol_kw = alpha[:, None] * q_sol / 1000.0
    h = T_m[:, None] / R_m_ + t_out / R_out_ + q_sol_kw
    return A_d.expand_as(t_out), Bu, gain * h, a, A_d, g, gain, h


def _save(ctx: Any, inputs: tuple[Any, ...]) -> None:
    ctx.dt_h = inputs[-1]
    ctx.save_for_backward(*inputs[:-1])
    ctx.save_for_forward(*inputs[:-1])


def _reverse(ctx: Any, *grads: Tensor) -> tuple[Tensor | None, ...]:
    """The backward in NumPy: ḡ_A, ḡ_Bu, ḡ_f to the gradients of the inputs."""
    arrays = [t.numpy() for t in (*ctx.saved_tensors, *grads)]
    with np.errstate(all="ignore"):  # as torch: an overflow gives inf, not an error
        out = _backward(arrays, ctx.dt_h)
    return (*(torch.from_numpy(np.asarray(g)) for g in out), None)


def _forward_mode(ctx: Any, *tangents: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    C, R_m, R_out, T_m, alpha, eta, t_out, q_sol, cop_k = ctx.saved_tensors
    dt = ctx.dt_h
    inputs = (C, R_m, R_out, T_m, alpha, eta, t_out, q_sol, cop_k)
    _, _, _, a, A_d, g, gain, h = zoh_values(*inputs, dt)
    zero_b, zero_bt = torch.zeros_like(C), torch.zeros_like(t_out)
    d_C, d_R_m, d_R_out, d_T_m, d_alpha, d_eta = (zero_b if d is None else d for d in tangents[:6])
    d_t_out, d_q, d_cop = (zero_bt if d is None else d for d in tangents[6:9])
    C_, R_m_, R_out_ = C[:, None], R_m[:, None], R_out[:, None]
    d_a = (d_R_m[:, None] / R_m_**2 + d_R_out[:, None] / R_out_**2 - a * d_C[:, None]) / C_
    d_gain = ((dt * A_d - g) / a * d_a - gain * d_C[:, None]) / C_
    hp_bh = torch.stack([cop_k, eta[:, None].expand_as(cop_k)], dim=-1)
    d_hp_bh = torch.stack([d_cop, d_eta[:, None].expand_as(d_cop)], dim=-1)
    d_Bu = d_gain[..., None] * hp_bh + gain[..., None] * d_hp_bh
    d_h = (
        d_T_m[:, None] / R_m_
        - T_m[:, None] * d_R_m[:, None] / R_m_**2
        + d_t_out / R_out_
        - t_out * d_R_out[:, None] / R_out_**2
        + (d_alpha[:, None] * q_sol + alpha[:, None] * d_q) / 1000.0
    )
    d_A = (dt * A_d * d_a).expand_as(t_out).contiguous()
    return d_A, d_Bu, d_gain * h + gain * d_h


class _Zoh(torch.autograd.Function):
    """The node in plain (eager) autograd: the cheaper old-style apply."""

    @staticmethod
    def forward(ctx: Any, *inputs: Any) -> tuple[Tensor, Tensor, Tensor]:
        _save(ctx, inputs)
        with np.errstate(all="ignore"):  # as torch: an overflow gives inf, not an error
            values = _values_numpy([t.detach().numpy() for t in inputs[:-1]], inputs[-1])
        A, Bu, f = (torch.from_numpy(v) for v in values)
        return A, Bu, f

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, *grads: Tensor) -> tuple[Tensor | None, ...]:
        return _reverse(ctx, *grads)

    @staticmethod
    def jvp(ctx: Any, *tangents: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        return _forward_mode(ctx, *tangents)


class _ZohTransformable(torch.autograd.Function):
    """The node under torch.func transforms (jvp, vmap), which need setup_context; its
    apply costs more than :class:`_Zoh`'s (it binds the arguments to forward's signature)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(*inputs: Any) -> tuple[Tensor, Tensor, Tensor]:
        A, Bu, f = zoh_values(*inputs)[:3]
        return A.contiguous(), Bu, f

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        _save(ctx, inputs)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, *grads: Tensor) -> tuple[Tensor | None, ...]:
        return _reverse(ctx, *grads)

    @staticmethod
    def jvp(ctx: Any, *tangents: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        return _forward_mode(ctx, *tangents)


def _parts_numpy(arrays: list[np.ndarray], dt: float) -> tuple[np.ndarray, ...]:
    """a, A_d, g, γ (B, 1) and h (B, T) of :func:`zoh_values` in NumPy (the same formulas;
    NumPy's exp and expm1 may round differently from torch's in the last place)."""
    C, R_m, R_out, T_m, alpha, _eta, t_out, q_sol, _cop = arrays
    C_, R_m_, R_out_ = C[:, None], R_m[:, None], R_out[:, None]
    a = -(1.0 / R_m_ + 1.0 / R_out_) / C_
    adt = a * dt
    g = np.expm1(adt) / a
    h = T_m[:, None] / R_m_ + t_out / R_out_ + alpha[:, None] * q_sol / 1000.0
    return a, np.exp(adt), g, g / C_, h


def _values_numpy(arrays: list[np.ndarray], dt: float) -> tuple[np.ndarray, ...]:
    """A, Bu, f of :func:`zoh_values` in NumPy."""
    eta, t_out, cop_k = arrays[5], arrays[6], arrays[8]
    _, A_d, _, gain, h = _parts_numpy(arrays, dt)
    A = np.empty_like(t_out)
    A[...] = A_d
    Bu = np.empty((*t_out.shape, 2), dtype=t_out.dtype)
    Bu[..., 0] = gain * cop_k
    Bu[..., 1] = gain * eta[:, None]
    return A, Bu, gain * h


def _backward(arrays: list[np.ndarray], dt: float) -> tuple[np.ndarray, ...]:
    """Gradients of C, R_m, R_out, T_m, α, η (B,), T_out, Q_sol, COP (B, T) from the inputs
    and the output gradients ḡ_A, ḡ_Bu, ḡ_f (the module's formulas, transposed)."""
    C, R_m, R_out, T_m, alpha, eta, t_out, q_sol, cop_k, g_A, g_Bu, g_f = arrays
    C_, R_m_, R_out_ = C[:, None], R_m[:, None], R_out[:, None]
    a, A_d, g, gain, h = _parts_numpy(arrays[:9], dt)
    g_hp, g_bh = g_Bu[..., 0], g_Bu[..., 1]
    g_fg = g_f * gain  # the gradient of h
    g_gain = (g_hp * cop_k + g_bh * eta[:, None] + g_f * h).sum(1, keepdims=True)
    g_a = g_gain / C_ * (dt * A_d - g) / a + g_A.sum(1, keepdims=True) * dt * A_d
    g_C = -(g_a * a + g_gain * gain) / C_
    g_R_m = g_a / (R_m_ * R_m_ * C_) - g_fg.sum(1, keepdims=True) * T_m[:, None] / R_m_**2
    g_R_out = (g_a / C_ - (g_fg * t_out).sum(1, keepdims=True)) / R_out_**2
    return (
        g_C[:, 0],
        g_R_m[:, 0],
        g_R_out[:, 0],
        (g_fg / R_m_).sum(1),
        (g_fg * q_sol).sum(1) / 1000.0,
        (g_bh * gain).sum(1),
        g_fg / R_out_,
        g_fg * alpha[:, None] / 1000.0,
        g_hp * gain,
    )


def applies(params: tuple[Tensor, ...], t_out: Tensor, q_sol: Tensor, cop_k: Tensor) -> bool:
    """Whether the fused node serves these parameters and forecasts: a few buildings on the
    CPU, one dtype, no broadcasting.

    Parameters
    ----------
    params:
        θ_state components, each (B,) or (B, 1).
    t_out, q_sol:
        (B, T) outdoor temperature (°C) and solar irradiance (W/m²).
    cop_k:
        (B, T) COP of each step.
    """
    B = params[0].shape[0]
    series = (t_out, q_sol, cop_k)
    return (
        B <= thresholds.ZOH_FUSED_MAX_BATCH
        and t_out.ndim == 2
        and t_out.shape[0] == B
        and all(p.shape == (B,) for p in params)
        and all(t.shape == t_out.shape for t in series)
        and len({t.dtype for t in (*params, *series)}) == 1
        and all(t.device.type == "cpu" for t in (*params, *series))
    )


def zoh(
    C: Tensor,
    R_m: Tensor,
    R_out: Tensor,
    T_m: Tensor,
    alpha: Tensor,
    eta: Tensor,
    t_out: Tensor,
    q_sol: Tensor,
    cop_k: Tensor,
    dt_h: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """A (B, T), Bu (B, T, 2) and f (B, T) of the module's formulas as one autograd node.

    Parameters
    ----------
    C, R_m, R_out, T_m, alpha, eta:
        (B,) θ_state (kWh/°C, °C/kW, °C/kW, °C, m², dimensionless), CPU.
    t_out, q_sol, cop_k:
        (B, T) outdoor temperature (°C), irradiance (W/m²) and heat-pump COP.
    dt_h:
        Step length in hours.
    """
    # torch's own test for an active torch.func transform (private; without it, always
    # the transformable node).
    transforms_active = getattr(torch._C, "_are_functorch_transforms_active", None)
    node = _ZohTransformable if transforms_active is None or transforms_active() else _Zoh
    A, Bu, f = node.apply(C, R_m, R_out, T_m, alpha, eta, t_out, q_sol, cop_k, float(dt_h))
    return A, Bu, f
