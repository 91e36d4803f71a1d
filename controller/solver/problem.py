"""The tracking QP's data (:class:`TrackingQp`) and its solution (:class:`QpResult`).

A leaf of the solver: the torch iterations (:mod:`controller.solver.box_qp`), the NumPy
path (:mod:`controller.solver.box_qp_numpy`) and the sensitivities all take these types.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

__all__ = ["QpResult", "TrackingQp"]


@dataclass(frozen=True)
class TrackingQp:
    """One tracking QP per building; all tensors share dtype and device.

    Attributes
    ----------
    A, f, r:
        (B, T) dynamics transition, affine drive (°C) and target (°C) of X_k.
    b, s, lo, hi:
        (B, T, 2) input gains (°C/kW), linear cost (1/kW) and bounds (kW).
    x0:
        (B,) initial temperature, °C.
    O:
        (B,) state weight (1/°C²).
    R:
        (B, 2) control weights (1/kW²).
    """

    A: Tensor
    b: Tensor
    f: Tensor
    x0: Tensor
    O: Tensor  # noqa: E741 (the paper's name)
    R: Tensor
    r: Tensor
    s: Tensor
    lo: Tensor
    hi: Tensor


@dataclass(frozen=True)
class QpResult:
    """Solution u (B, T, 2), states X (B, T) and the number of iterations taken."""

    u: Tensor
    x: Tensor
    iterations: int
