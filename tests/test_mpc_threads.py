"""Small MPC batches run their linear algebra with one intra-op thread (controller.solver.threads):
MKL's spinning worker threads made a B = 1 plan ~15× slower on a busy machine."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import torch
from numpy.testing import assert_allclose

from controller.solver import threads, thresholds
from tests.helpers.mpc import random_case, solve_case


@pytest.fixture
def two_threads() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def _record_threads(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Thread counts seen by every Cholesky factorisation and tridiagonal factor."""
    seen: list[int] = []
    original = torch.linalg.cholesky_ex

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.append(torch.get_num_threads())
        return original(*args, **kwargs)

    monkeypatch.setattr(torch.linalg, "cholesky_ex", spy)
    return seen


@pytest.mark.usefixtures("two_threads")
def test_small_batch_forward_and_backward_use_one_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    # The torch path for a small batch (the NumPy path, below, makes no MKL call at all).
    monkeypatch.setattr(thresholds, "NUMPY_MAX_BATCH", 0)
    case = random_case(1, seed=3)
    case.cost.O.requires_grad_(True)
    seen = _record_threads(monkeypatch)
    sol = solve_case(case)
    assert seen and set(seen) == {1}
    (sol.x.sum() + sol.u.sum()).backward()
    assert case.cost.O.grad is not None
    # The process's setting is back once the solve and its backward are done.
    assert torch.get_num_threads() == 2


def test_numpy_path_makes_no_torch_factorisation(monkeypatch: pytest.MonkeyPatch) -> None:
    """B ≤ 16 on the CPU runs its dense algebra in NumPy: OpenBLAS keeps LAPACK and BLAS
    calls this small on the calling thread, and torch's MKL threads are never woken."""
    case = random_case(1, seed=3)
    case.cost.O.requires_grad_(True)
    seen = _record_threads(monkeypatch)
    sol = solve_case(case)
    (sol.x.sum() + sol.u.sum()).backward()
    assert case.cost.O.grad is not None
    assert seen == []


@pytest.mark.usefixtures("two_threads")
def test_thread_limit_does_not_change_the_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    case = random_case(4, seed=5)
    limited = solve_case(case)
    monkeypatch.setattr(thresholds, "SINGLE_THREAD_MAX_BATCH", 0)  # the same solve, 2 threads
    free = solve_case(case)
    assert_allclose(limited.u.detach().numpy(), free.u.numpy(), atol=1e-10)


@pytest.mark.usefixtures("two_threads")
def test_large_batches_keep_the_process_setting() -> None:
    with threads.single_thread_if_small(thresholds.SINGLE_THREAD_MAX_BATCH + 1):
        assert torch.get_num_threads() == 2
    with threads.single_thread_if_small(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2


def test_the_setting_is_restored_after_an_error() -> None:
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with pytest.raises(RuntimeError), threads.single_thread_if_small(1):
            raise RuntimeError("solver failed")
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
