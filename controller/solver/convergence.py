"""The projected Newton method's parameters and its typed failure, shared by both solvers.

:mod:`controller.solver.box_qp` (torch, any batch) and :mod:`controller.solver.box_qp_numpy`
(NumPy, a handful of buildings on the CPU) run the same iterations: the same constants, the same
tolerance, the same errors.
"""

from __future__ import annotations

# Armijo sufficient-decrease fraction and backtracking of the projected line search.
ARMIJO = 1e-4
BACKTRACK = 0.5
MAX_BACKTRACKS = 30
# Tolerance floor as a multiple of machine epsilon: ~5.7e-14 in float64, ~3.1e-5 in float32.
RESOLVABLE = 256.0
# Largest distance to a bound (kW) at which a control counts as ε-active.
EPS_ACTIVE = 1e-3


class MpcConvergenceError(RuntimeError):
    """The QP iterations did not meet the tolerance within ``max_iter`` iterations.

    Attributes: ``iterations`` done, ``n_unconverged`` buildings, worst ``residual`` (kW).
    """

    def __init__(self, message: str, iterations: int, n_unconverged: int, residual: float):
        super().__init__(message)
        self.iterations = iterations
        self.n_unconverged = n_unconverged
        self.residual = residual


def non_finite(iterations: int, n_unconverged: int, n_bad: int, B: int) -> MpcConvergenceError:
    """The error for ``n_bad`` of B buildings whose residual overflowed.

    Parameters
    ----------
    iterations:
        Iterations run.
    n_unconverged:
        Buildings above tolerance.
    n_bad:
        Buildings with a non-finite residual.
    B:
        Buildings in the batch.
    """
    return MpcConvergenceError(
        f"MPC QP: non-finite iterates for {n_bad} of {B} building(s) "
        "(dynamics or costs so extreme that the horizon overflows)",
        iterations=iterations,
        n_unconverged=n_unconverged,
        residual=float("inf"),
    )


def not_converged(iterations: int, n_unconverged: int, B: int, worst: float) -> MpcConvergenceError:
    """The error for ``n_unconverged`` of B buildings above tolerance after ``iterations``.

    Parameters
    ----------
    iterations:
        Iterations run.
    n_unconverged:
        Buildings above tolerance.
    B:
        Buildings in the batch.
    worst:
        The largest residual.
    """
    return MpcConvergenceError(
        f"MPC QP did not converge in {iterations} iteration(s): "
        f"{n_unconverged} of {B} building(s) above tolerance "
        f"(worst scaled residual {worst:.3g} kW)",
        iterations=iterations,
        n_unconverged=n_unconverged,
        residual=worst,
    )
