"""Coverage study of the stated 95 % intervals of θ_state (controller.experiments.coverage).

Over ``--seeds`` batches of ``--fits`` simulated thermostat histories each (houses drawn
inside the physical bounds, their own weather, 3–14 days, sensor noise σ = ``--noise``
°C and 0.1 °C rounding), fits θ_state as the agent's warm start does and prints, per
parameter, the share of fits whose stated 95 % interval holds the true value, the share
reported identified, and the median relative width of the intervals of the identified
ones. For comparison, the coverage of the plain Gauss–Newton statement this replaces
(θ ± 1.96 σ̂ √diag((JᵀJ)⁻¹), independent residuals, no bounds). Goal: every parameter's
coverage ≥ 90 %.

Run: ``.venv/bin/python bench/confidence_coverage.py`` (about a minute per 100 fits on one core).
"""

from __future__ import annotations

import argparse
import time

import torch

from controller.experiments.coverage import CoverageResult, coverage_study
from controller.model.params import STATE_NAMES


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fits", type=int, default=50, help="Fits per seed.")
    parser.add_argument("--seeds", type=int, default=4, help="Independent batches.")
    parser.add_argument("--noise", type=float, default=0.15, help="Sensor noise σ, °C.")
    args = parser.parse_args()
    started = time.perf_counter()
    results: list[CoverageResult] = []
    plain: list[torch.Tensor] = []
    for seed in range(args.seeds):
        result, ident = coverage_study(args.fits, seed=100 + seed, noise_c=args.noise)
        results.append(result)
        assert ident.variance_inflation is not None
        se_plain = ident.se / ident.variance_inflation.sqrt()[:, None]
        plain.append((result.truth - result.estimate).abs() <= 1.96 * se_plain)
        print(f"seed {100 + seed}: " + ", ".join(f"{n} {v:.2f}" for n, v in result.rates().items()))
    covered = torch.cat([r.covered for r in results]).to(torch.float64)
    identified = torch.cat([r.identified for r in results])
    low = torch.cat([r.ci_low for r in results])
    high = torch.cat([r.ci_high for r in results])
    est = torch.cat([r.estimate for r in results])
    width = (high - low) / est.abs().clamp_min(1e-9)
    fits = covered.shape[0]
    print(f"\n{fits} fits, noise σ {args.noise} °C, {time.perf_counter() - started:.0f} s")
    before = torch.cat(plain).to(torch.float64)
    print(f"{'parameter':>9} | coverage | plain GN | identified | median width/value (identified)")
    for j, name in enumerate(STATE_NAMES):
        ident = identified[:, j]
        med = float(width[ident, j].median()) if bool(ident.any()) else float("nan")
        print(
            f"{name:>9} | {float(covered[:, j].mean()):8.3f} | {float(before[:, j].mean()):8.3f} | "
            f"{float(ident.to(torch.float64).mean()):10.3f} | {med:.3f}"
        )


if __name__ == "__main__":
    main()
