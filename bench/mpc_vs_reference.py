"""Benchmark: bldgctl's batched MPC against the reference mpc.pytorch 0.0.6.

Prints the median wall time, over distinct random batches, of the forward solve and of
forward + backward (a scalar loss differentiated w.r.t. θ_state, θ_cost and x0) at
B = 1, 100, 1000 and 10000 buildings, T = 24, in float64 and float32; the speed ratio;
and the largest |Δu| (kW) between the two plans. mpc.pytorch runs only at B ≤ 1000 (it
takes minutes beyond). Goals: ≥ 20× faster than mpc.pytorch for forward + backward at
B = 1 and B = 1000, and B = 10000 forward + backward within 1 s. Timings are wall-clock
and sensitive to other load on the machine: the load average is printed first.

Run: ``.venv/bin/python bench/mpc_vs_reference.py`` (about 1–3 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import statistics
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from controller import (
    CostParams,
    ParamBounds,
    StaffellCop,
    ThermalParams,
    discretise,
    solve_tracking_qp,
)

T = 24
REFERENCE_MAX_B = 1000


@dataclass
class Problems:
    state: Tensor
    cost: Tensor
    x0: Tensor
    t_out: Tensor
    q_sol: Tensor
    target: Tensor
    lo: Tensor
    hi: Tensor


def random_problems(B: int, dtype: torch.dtype, seed: int = 0) -> Problems:
    """Random houses in plausible operation: θ_state within the physical bounds, a day of
    weather, a comfort target with a night setback, and a heat pump sized between 0.6 and
    2.5 times the power that holds the target, so that its limit binds at some hours."""
    g = torch.Generator().manual_seed(seed)

    def uniform(lo: float, hi: float, *shape: int) -> Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)

    low, high = ParamBounds().low_high()
    frac = torch.rand(B, 6, generator=g, dtype=torch.float64)
    state = low + (high - low) * frac
    state[:, :3] = torch.exp(low[:3].log() + (high[:3].log() - low[:3].log()) * frac[:, :3])
    params = ThermalParams.from_tensor(state)
    cost = torch.exp(torch.stack([uniform(0, 4, B), uniform(-3, 1, B), uniform(-2, 2, B)], 1))
    hour = torch.arange(T, dtype=torch.float64)
    day = torch.sin(2 * torch.pi * (hour - 9) / 24)
    t_out = uniform(-10, 12, B, 1) + uniform(0, 5, B, 1) * day + uniform(-1, 1, B, T)
    q_sol = uniform(0, 700, B, 1) * torch.clamp(day, min=0) ** 2
    start = torch.randint(0, T, (B, 1), generator=g)
    night = ((hour - start) % T) < torch.randint(0, 10, (B, 1), generator=g)
    target = uniform(20, 22, B, 1) - uniform(0, 3, B, 1) * night
    hold_kw = (target.mean(1) - t_out.mean(1)) / params.R_out
    hold_kw = (hold_kw + (target.mean(1) - params.T_m) / params.R_m).clamp(min=0.2)
    hp_kw = (hold_kw / StaffellCop()(t_out.mean(1)) * uniform(0.6, 2.5, B)).clamp(0.3, 10)
    hi = torch.stack([hp_kw, uniform(0, 6, B)], 1)[:, None, :].repeat(1, T, 1)
    p = Problems(
        state=state,
        cost=cost,
        x0=target[:, 0] + uniform(-2, 1, B),
        t_out=t_out,
        q_sol=q_sol,
        target=target,
        lo=torch.zeros(B, T, 2, dtype=torch.float64),
        hi=hi,
    )
    return Problems(*(getattr(p, n).to(dtype) for n in p.__dataclass_fields__))


def _leaves(p: Problems) -> list[Tensor]:
    return [t.clone().requires_grad_() for t in (*p.state.unbind(1), *p.cost.unbind(1), p.x0)]


def solve_ours(p: Problems, leaves: list[Tensor]) -> tuple[Tensor, Tensor]:
    dyn = discretise(ThermalParams(*leaves[:6]), p.t_out, p.q_sol)
    sol = solve_tracking_qp(dyn, leaves[9], CostParams(*leaves[6:9]), p.target, p.lo, p.hi)
    return sol.x, sol.u


def solve_reference(p: Problems, leaves: list[Tensor]) -> tuple[Tensor, Tensor]:
    """mpc.pytorch on the same plan: horizon T + 1 with an inert extra stage."""
    from mpc import mpc as mpc_ref

    dyn = discretise(ThermalParams(*leaves[:6]), p.t_out, p.q_sol)
    o_w, R1, R2, x0 = leaves[6:]
    B, dtype = p.x0.shape[0], p.x0.dtype
    zero = torch.zeros(B, 1, dtype=dtype)
    O_x = torch.cat([zero, o_w[:, None].expand(B, T)], 1)
    weights = torch.stack([O_x, R1[:, None].expand(B, T + 1), R2[:, None].expand(B, T + 1)], -1)
    C = torch.diag_embed(weights).transpose(0, 1)
    r = torch.cat([zero, p.target], 1)
    c = torch.cat([(-O_x * r)[..., None], torch.zeros(B, T + 1, 2, dtype=dtype)], -1)
    F = torch.cat([dyn.A[..., None], dyn.Bu], -1)[:, :, None, :].transpose(0, 1)
    controller = mpc_ref.MPC(
        1,
        2,
        T + 1,
        u_lower=torch.cat([p.lo, p.lo[:, -1:]], 1).transpose(0, 1).contiguous(),
        u_upper=torch.cat([p.hi, p.hi[:, -1:]], 1).transpose(0, 1).contiguous(),
        lqr_iter=30,
        exit_unconverged=False,
        verbose=-1,
        n_batch=B,
    )
    # mpc.pytorch prints "pnqp warning: Did not converge" to stdout (often in float32).
    with contextlib.redirect_stdout(io.StringIO()):
        x, u, _ = controller(
            x0[:, None],
            mpc_ref.QuadCost(C, c.transpose(0, 1)),
            mpc_ref.LinDx(F, dyn.f.T[..., None]),
        )
    return x[1:, :, 0].T, u[:-1].transpose(0, 1)


Solver = Callable[[Problems, list[Tensor]], tuple[Tensor, Tensor]]


CLOCK: Callable[[], float] = time.perf_counter


def timed(
    solver: Solver, problems: list[Problems], backward: bool, warm_up: bool = True
) -> tuple[float, list[Tensor]]:
    """Median seconds over the problems (one run each, after an untimed warm-up on the
    first) and the plans u."""
    times = []
    plans = []
    for i, p in enumerate([problems[0], *problems] if warm_up else problems):
        leaves = _leaves(p)
        start = CLOCK()
        if backward:
            x, u = solver(p, leaves)
            loss = 0.5 * ((x - p.target) ** 2).sum() + u.sum()
            torch.autograd.grad(loss, leaves)
        else:
            with torch.no_grad():
                x, u = solver(p, leaves)
        if i > 0 or not warm_up:
            times.append(CLOCK() - start)
            plans.append(u.detach())
    return statistics.median(times), plans


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 100, 1000, 10000])
    parser.add_argument("--no-reference", action="store_true", help="time bldgctl only")
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's)")
    parser.add_argument(
        "--cpu-time",
        action="store_true",
        help="time process CPU seconds instead of wall seconds (with --threads 1, robust to "
        "other load on the machine)",
    )
    args = parser.parse_args()
    global CLOCK
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.cpu_time:
        CLOCK = time.process_time
    warnings.filterwarnings("ignore", module=r"mpc\.")
    warnings.filterwarnings("ignore", message=r"torch\.lu is deprecated")
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), {os.cpu_count()} CPU(s),"
        f" load average {load}; T = {T}; median {'CPU' if args.cpu_time else 'wall'} seconds"
    )
    header = (
        f"{'dtype':8} {'B':>6} | {'ours fwd':>9} {'ours f+b':>9} | {'ref fwd':>8} {'ref f+b':>8}"
        f" | {'× fwd':>6} {'× f+b':>6} | {'max|Δu| kW':>10}"
    )
    print(header)
    print("-" * len(header))
    fb: dict[tuple[str, int], tuple[float, float | None]] = {}
    for dtype in (torch.float64, torch.float32):
        name = str(dtype).removeprefix("torch.")
        for B in args.sizes:
            # Each timed run solves a different random batch (seed = run index).
            reps = 9 if B <= 100 else (5 if B <= 1000 else 3)
            problems = [random_problems(B, dtype, seed) for seed in range(reps)]
            ours_f, u_ours = timed(solve_ours, problems, False)
            ours_fb, _ = timed(solve_ours, problems, True)
            row = f"{name:8} {B:6d} | {ours_f:9.4f} {ours_fb:9.4f} | "
            ref_fb: float | None = None
            if B <= REFERENCE_MAX_B and not args.no_reference:
                ref_reps, warm = (9, True) if B == 1 else (3, False)
                ref_f, u_ref = timed(solve_reference, problems[:ref_reps], False, warm)
                ref_fb, _ = timed(solve_reference, problems[:ref_reps], True, warm)
                du = max(float((a - b).abs().max()) for a, b in zip(u_ours, u_ref, strict=False))
                row += f"{ref_f:8.3f} {ref_fb:8.3f} | {ref_f / ours_f:6.0f} {ref_fb / ours_fb:6.0f}"
                row += f" | {du:10.2e}"
            else:
                row += f"{'—':>8} {'—':>8} | {'—':>6} {'—':>6} | {'—':>10}"
            fb[(name, B)] = (ours_fb, ref_fb)
            print(row, flush=True)
    print(
        "max|Δu| above ~1e-6 kW is the reference's own error: it stops early (its"
        " best_cost_eps /\nnot_improved_lim rule; in float32 its pnqp does not converge),"
        " while bldgctl's plans meet\nthe KKT conditions to tol (checked in tests/test_mpc.py)."
    )
    print()
    for name in ("float64", "float32"):
        for B in (1, 1000):
            ours, ref = fb.get((name, B), (None, None))
            if ours is not None and ref is not None:
                verdict = "met" if ref / ours >= 20 else "NOT met"
                print(f"goal {name} B={B}: ≥ 20× faster fwd+bwd: {ref / ours:.0f}× ({verdict})")
        if (name, 10000) in fb:
            ours = fb[(name, 10000)][0]
            verdict = "met" if ours <= 1.0 else "NOT met"
            print(f"goal {name} B=10000: fwd+bwd ≤ 1 s: {ours:.3f} s ({verdict})")


if __name__ == "__main__":
    main()
