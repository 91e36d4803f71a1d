r"""One-sided discomfort for away hours, by majorize–minimize over the tracking QP.

Derivations and details: docs/solver.md, "One-sided passes (away hours)".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

#: Solves the tracking problem for a target (B, T) °C from a warm start (B, T, 2) kW or
#: None, returning the states x (B, T) °C, controls u (B, T, 2) kW and QP iterations.
TrackingSolve = Callable[[Tensor, Tensor | None], tuple[Tensor, Tensor, int]]

MAX_PASSES = 30
TOL_C = 1e-6


@dataclass(frozen=True)
class OneSidedResult:
    """The plan minimising J: x (B, T) °C, u (B, T, 2) kW; ``iterations`` (QP iterations of
    all solves), ``passes`` (re-solves after the first), ``residual_c`` (the largest
    :math:`|G(z) - z|` at the end, °C) and ``converged`` (it is at most ``tol_c``)."""

    x: Tensor
    u: Tensor
    iterations: int
    passes: int
    residual_c: float
    converged: bool


def one_sided_objective(
    x_c: Tensor, u_kw: Tensor, target_c: Tensor, below_only: Tensor,
    O: Tensor, R: Tensor, s: Tensor | None = None,  # noqa: E741 (the paper's name)
) -> Tensor:  # fmt: skip
    """The objective J of docs/solver.md for given plans.

    Parameters
    ----------
    x_c:
        (B, T) temperatures at the end of each step, °C.
    u_kw:
        (B, T, 2) powers, kW.
    target_c:
        (B, T) target, °C.
    below_only:
        (B, T) bool: steps where only being colder than the target costs.
    O:
        (B,) comfort weight, 1/°C².
    R:
        (B, 2) power weights, 1/kW².
    s:
        Optional (B, T, 2) linear cost, 1/kW.

    Returns
    -------
    Tensor
        (B,) J.
    """
    err = x_c - target_c
    err = torch.where(below_only, torch.clamp(err, max=0.0), err)
    value = 0.5 * O * (err**2).sum(1) + 0.5 * (R[:, None, :] * u_kw**2).sum((1, 2))
    if s is not None:
        value = value + (s * u_kw).sum((1, 2))
    return value


@dataclass(frozen=True)
class _Point:
    """A solve at targets z: states, controls and M = ∂x/∂z (B, T, T; rows of away steps)."""

    z: Tensor
    x: Tensor
    u: Tensor
    m: Tensor


def _solve_at(
    solve: TrackingSolve, z: Tensor, u_warm: Tensor | None, rows: list[int]
) -> tuple[_Point, int]:
    leaf = z.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        x, u, its = solve(leaf, u_warm)
        m = torch.zeros(z.shape + z.shape[-1:], dtype=z.dtype, device=z.device)
        if x.requires_grad:
            for k in rows:  # problems are independent: one pass gives row k of each
                (grad,) = torch.autograd.grad(
                    x[:, k].sum(), leaf, retain_graph=k != rows[-1], allow_unused=True
                )
                if grad is not None:
                    m[:, k] = grad
    return _Point(z.detach(), x.detach(), u.detach(), m), its


def _newton_targets(p: _Point, r: Tensor, away: Tensor) -> Tensor:
    """The semismooth Newton step's targets (docs/solver.md), projected onto z ≥ r."""
    above = away & (p.x >= r)
    delta_n = torch.where(away & ~above, r - p.z, torch.zeros_like(r))
    s = above.to(r.dtype)
    rhs = torch.where(above, p.x - p.z + (p.m @ delta_n[..., None])[..., 0], delta_n)
    eye = torch.eye(r.shape[1], dtype=r.dtype, device=r.device)
    system = eye - s[:, :, None] * p.m * s[:, None, :]
    delta = torch.linalg.solve(system, rhs[..., None])[..., 0]
    return torch.where(away, torch.maximum(p.z + delta, r), r)


def _select(worse: Tensor, a: _Point, b: _Point) -> _Point:
    """Per building: ``b`` where ``worse``, else ``a``."""
    w2, w3 = worse[:, None], worse[:, None, None]
    return _Point(
        torch.where(w2, b.z, a.z), torch.where(w2, b.x, a.x), torch.where(w3, b.u, a.u),
        torch.where(w3, b.m, a.m),
    )  # fmt: skip


def solve_one_sided(
    solve: TrackingSolve,
    target_c: Tensor,
    below_only: Tensor,
    *,
    objective: Callable[[Tensor, Tensor], Tensor] | None = None,
    u_init: Tensor | None = None,
    max_passes: int = MAX_PASSES,
    tol_c: float = TOL_C,
) -> OneSidedResult:
    """Minimise J (docs/solver.md) with the tracking solver ``solve``.

    Parameters
    ----------
    solve:
        The tracking QP for a target, see :data:`TrackingSolve`; its x must be
        differentiable with respect to the target (as :func:`controller.mpc.mpc_plan`'s is).
    target_c:
        (B, T) target r for the temperature at the end of each step, °C.
    below_only:
        (B, T) bool: steps where only being colder than the target costs (away hours).
    objective:
        J (B,) of a plan (x, u), e.g. :func:`one_sided_objective` with the QP's weights;
        it safeguards the Newton passes (without it every Newton pass is kept).
    u_init:
        Optional (B, T, 2) warm start of the first solve, kW.
    max_passes, tol_c:
        Cap on the re-solves and the stopping tolerance, °C.

    Returns
    -------
    OneSidedResult
        Without away steps: the single tracking solve (``passes`` = 0).
    """
    if tuple(below_only.shape) != tuple(target_c.shape):
        raise ValueError(
            f"below_only: expected shape {tuple(target_c.shape)}, got {tuple(below_only.shape)}"
        )
    if max_passes < 0 or not tol_c > 0:
        raise ValueError("max_passes must be ≥ 0 and tol_c > 0")
    away = below_only.to(torch.bool)
    if not bool(away.any()):
        x, u, iterations = solve(target_c, u_init)
        return OneSidedResult(x, u, iterations, 0, 0.0, True)
    r = target_c.detach()
    rows = [int(k) for k in torch.nonzero(away.any(0)).flatten()]
    point, iterations = _solve_at(solve, r, u_init, rows)
    value = objective(point.x, point.u) if objective is not None else None
    passes, residual = 0, float("inf")
    for passes in range(max_passes + 1):
        mm = torch.where(away, torch.maximum(r, point.x), r)  # G(z): the plain MM targets
        residual = float((mm - point.z).abs().amax())
        if residual <= tol_c or passes == max_passes:
            break
        new, its = _solve_at(solve, _newton_targets(point, r, away), point.u, rows)
        iterations += its
        if objective is not None and value is not None:
            new_value = objective(new.x, new.u)
            worse = new_value > value + 1e-12 * value.abs().clamp(min=1.0)
            if bool(worse.any()):  # the plain MM pass from the current plan never is
                plain, its = _solve_at(solve, mm, point.u, rows)
                iterations += its
                new = _select(worse, new, plain)
                new_value = torch.where(worse, objective(plain.x, plain.u), new_value)
            value = new_value
        point = new
    x, u = point.x, point.u
    if torch.is_grad_enabled():
        x, u, its = solve(point.z, point.u)
        iterations += its
    return OneSidedResult(x, u, iterations, passes, residual, residual <= tol_c)
