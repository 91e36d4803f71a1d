"""Intra-op threads for small problems: one, whatever the process's setting.

A plan for a handful of buildings is a few hundred tiny tensor operations. torch never
splits tensors that small across threads (its grain size is 32768 elements), but the
small dense factorisations go to MKL, whose threads spin-wait after every call (Intel
OpenMP's block time). On a busy machine those spinning threads compete with the caller
for the cores, and a plan for one building takes many times longer with two intra-op
threads than with one (docs/scaling.md, "Figures behind the code"). Solving small
batches with one thread removes that and loses nothing.

``torch.set_num_threads`` sets the calling thread's OpenMP and MKL thread counts and the
default that threads starting their first torch operation meanwhile inherit; the previous
value is restored on exit.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

from controller.solver import thresholds


@contextmanager
def single_thread_if_small(batch_size: int) -> Iterator[None]:
    """Run the block with one intra-op thread for a small batch (``batch_size`` at most
    :data:`~controller.solver.thresholds.SINGLE_THREAD_MAX_BATCH`)."""
    before = torch.get_num_threads()
    if batch_size > thresholds.SINGLE_THREAD_MAX_BATCH or before == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
