"""The fused ZOH discretisation (controller.model.zoh), used by discretise for B ≤ 16 on the
CPU: the same values as the unfused torch graph, and its derivatives in reverse mode,
forward mode and under torch.func (jvp, vmap)."""

from __future__ import annotations

import warnings

import pytest
import torch

from controller import ParamBounds, ThermalParams, discretise
from controller.learning.jacobian import batched_jacobian
from controller.solver import thresholds

DT = torch.float64


def _inputs(B: int, T: int, dtype: torch.dtype = DT) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(B * 100 + T)
    low, high = ParamBounds().low_high(DT)
    theta = (low + (high - low) * torch.rand(B, 6, generator=g, dtype=DT)).to(dtype)
    # Around the COP curve's clipped edges too (ΔT = 35 °C − T_out in [15, 60] K).
    t_out = (-30 + 55 * torch.rand(B, T, generator=g, dtype=DT)).to(dtype)
    q_sol = (700 * torch.rand(B, T, generator=g, dtype=DT)).to(dtype)
    return theta, t_out, q_sol


def _dynamics(theta: torch.Tensor, t_out: torch.Tensor, q_sol: torch.Tensor) -> torch.Tensor:
    d = discretise(ThermalParams.from_tensor(theta), t_out, q_sol, 0.75)
    return torch.cat([d.A, d.Bu.flatten(1), d.f], 1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_same_values_as_the_unfused_graph(
    dtype: torch.dtype, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Equal but for last-place rounding: NumPy's and torch's exp differ by an ulp, by
    CPU (their vector kernels follow the instruction set), and a value is a few chained
    operations on them (seen: 2.4e-7 relative in float32 on one machine, 2.03 eps)."""
    inputs = _inputs(16, 24, dtype)
    fused = _dynamics(*inputs)
    monkeypatch.setattr(thresholds, "ZOH_FUSED_MAX_BATCH", 0)
    unfused = _dynamics(*inputs)
    assert fused.dtype == dtype
    eps = torch.finfo(dtype).eps
    torch.testing.assert_close(fused, unfused, rtol=8 * eps, atol=0.0)


def test_taken_only_for_small_cpu_batches() -> None:
    theta, t_out, q_sol = _inputs(thresholds.ZOH_FUSED_MAX_BATCH + 1, 3)
    params = ThermalParams.from_tensor(theta.requires_grad_())
    small = ThermalParams.from_tensor(theta[:2])
    assert "Zoh" in type(discretise(small, t_out[:2], q_sol[:2]).Bu.grad_fn).__name__
    assert "Zoh" not in type(discretise(params, t_out, q_sol).Bu.grad_fn).__name__


def test_gradcheck_reverse_forward_and_batched() -> None:
    theta, t_out, q_sol = _inputs(3, 5)
    args = tuple(t.clone().requires_grad_() for t in (theta, t_out, q_sol))
    with warnings.catch_warnings():
        # torch's lazy import of its forward-AD decompositions trips its own deprecation
        # of torch.jit.script (as in controller.learning.jacobian).
        warnings.filterwarnings(
            "ignore", message=".*torch.jit.script.*", category=DeprecationWarning
        )
        assert torch.autograd.gradcheck(
            _dynamics, args, check_forward_ad=True, check_batched_forward_grad=True
        )


def test_torch_func_jacobian_matches_the_unfused_graph(monkeypatch: pytest.MonkeyPatch) -> None:
    theta, t_out, q_sol = _inputs(3, 8)

    def fn(th: torch.Tensor) -> torch.Tensor:
        return _dynamics(th, t_out, q_sol)

    r_fused, j_fused = batched_jacobian(fn, theta)
    monkeypatch.setattr(thresholds, "ZOH_FUSED_MAX_BATCH", 0)
    r_plain, j_plain = batched_jacobian(fn, theta)
    torch.testing.assert_close(r_fused, r_plain, rtol=1e-15, atol=0.0)
    torch.testing.assert_close(j_fused, j_plain, rtol=1e-12, atol=1e-15)
