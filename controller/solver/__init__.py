"""The MPC's numerical kernel: a batched box-constrained tracking QP and its sensitivities.

Projected Newton iterations (torch for any batch, NumPy for a handful of buildings), the
implicit backward through the final active set, and the one-sided passes for away hours.
Derivations: ``docs/solver.md``.
"""

from controller.solver.box_qp import QpResult, TrackingQp, effective_tolerance, solve_box_qp
from controller.solver.convergence import MpcConvergenceError

__all__ = ["MpcConvergenceError", "QpResult", "TrackingQp", "effective_tolerance", "solve_box_qp"]
