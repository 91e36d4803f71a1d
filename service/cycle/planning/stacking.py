"""Stack batches of one into one batch, and take one building back out, generically.

The agent's types (:class:`~controller.model.params.ThermalParams`,
:class:`~controller.agent.hourly.AgentModel`, :class:`~controller.learning.PlanningProblems`,
:class:`~controller.learning.HourlyData`, …) are frozen dataclasses whose tensors have the
building as their first dimension. These helpers walk the fields, so a field added to any
of them later is stacked too without a change here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, TypeVar

import torch
from torch import Tensor

T = TypeVar("T")


def _fields(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.init}


def stack(items: Sequence[T]) -> T:
    """Concatenate ``items`` (B_i each) along the first dimension into one of ΣB_i.

    Tensor fields are concatenated, nested dataclasses stacked, lists joined; any other
    value must be equal across the items and is kept. A field called ``building`` (the
    problem → building index of :class:`~controller.learning.PlanningProblems`) is
    offset so that it keeps pointing at the right building of the stacked batch.
    """
    if not items:
        raise ValueError("stack: nothing to stack")
    first = items[0]
    if isinstance(first, Tensor):
        return torch.cat(list(items), 0)  # type: ignore[arg-type,return-value]
    if not dataclasses.is_dataclass(first) or isinstance(first, type):
        raise TypeError(f"stack: cannot stack {type(first).__name__}")
    out: dict[str, Any] = {}
    for name, value in _fields(first).items():
        values = [getattr(item, name) for item in items]
        if name == "building" and isinstance(value, Tensor):
            offsets, total = [], 0
            for item, v in zip(items, values, strict=True):
                offsets.append(v + total)
                total += _batch_size(item)
            out[name] = torch.cat(offsets, 0)
        elif isinstance(value, Tensor) or dataclasses.is_dataclass(value):
            out[name] = stack(values)
        elif isinstance(value, list):
            out[name] = [x for v in values for x in v]
        else:
            if any(v != value for v in values[1:]):
                raise ValueError(f"stack: field {name!r} differs between the items")
            out[name] = value
    return type(first)(**out)


def _batch_size(obj: Any) -> int:
    """Buildings in a stacked problem set: one more than its largest building index."""
    building = obj.building
    return int(building.max()) + 1 if building.numel() else 0


def take(obj: T, index: Sequence[int] | Tensor) -> T:
    """The rows ``index`` of every tensor field (recursively), as the same type.

    List fields are taken element-wise; a ``building`` field is renumbered 0…len-1.
    """
    idx = torch.as_tensor(index, dtype=torch.int64)
    if isinstance(obj, Tensor):
        return obj[idx]  # type: ignore[return-value]
    out: dict[str, Any] = {}
    for name, value in _fields(obj).items():
        if name == "building" and isinstance(value, Tensor):
            out[name] = torch.arange(len(idx))
        elif isinstance(value, Tensor) or dataclasses.is_dataclass(value):
            out[name] = take(value, idx)
        elif isinstance(value, list):
            out[name] = [value[int(i)] for i in idx]
        else:
            out[name] = value
    return type(obj)(**out)


__all__ = ["stack", "take"]
