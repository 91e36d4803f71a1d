"""controller.resample: hourly means, coverage, missing hours, order/duplicate invariance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from controller.resample import CHANNELS, ResampleError, resample_hourly
from controller.units import HOUR_S

T0 = 1_700_000_000 // HOUR_S * HOUR_S


def _reference(ts: list[int], rows: list[list[float]], min_cov: float) -> dict[int, tuple]:
    """Independent, loop-based reference: dict hour → (means or None, coverage)."""
    by_ts: dict[int, list[float]] = {}
    for t, r in sorted(zip(ts, rows, strict=True)):
        by_ts.setdefault(t, r)
    hours: dict[int, list[tuple[int, list[float]]]] = {}
    for t, r in by_ts.items():
        hours.setdefault(t - t % HOUR_S, []).append((t, r))
    out = {}
    for h, items in hours.items():
        cov = min(len({t // 300 for t, _ in items}) / 12, 1.0)
        means = [sum(r[j] for _, r in items) / len(items) for j in range(5)]
        out[h] = (None if cov < min_cov else means, cov)
    return out


def test_full_hour_means_and_coverage() -> None:
    ts = T0 + 300 * np.arange(24)
    vals = np.column_stack([np.arange(24.0) + k for k in range(5)])
    hourly = resample_hourly(ts, vals)
    assert_array_equal(hourly.hour_ts, [T0, T0 + HOUR_S])
    assert_allclose(hourly.coverage, [1.0, 1.0])
    assert_allclose(hourly.values[0], [5.5 + k for k in range(5)])
    assert_allclose(hourly.values[1], [17.5 + k for k in range(5)])
    assert_allclose(hourly.channel("p_hp_kw"), [8.5, 20.5])
    assert not hourly.missing.any()


def test_low_coverage_hour_is_missing_not_invented() -> None:
    ts = T0 + 300 * np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 13])  # 9 of 12, then 2 of 12
    vals = np.ones((ts.size, 5))
    hourly = resample_hourly(ts, vals, min_coverage=0.75)
    assert_allclose(hourly.coverage, [0.75, 2 / 12])
    assert_array_equal(hourly.missing, [False, True])
    assert np.isnan(hourly.values[1]).all()
    assert_array_equal(hourly.n_samples, [9, 2])
    strict = resample_hourly(ts, vals, min_coverage=0.8)
    assert strict.missing.all()


def test_explicit_grid_gaps_and_defrost() -> None:
    ts = T0 + HOUR_S + 300 * np.arange(12)
    defrost = np.zeros(12, dtype=bool)
    defrost[3] = True
    hourly = resample_hourly(
        ts, np.zeros((12, 5)), defrost=defrost, start_hour_s=T0, end_hour_s=T0 + 3 * HOUR_S
    )
    assert_array_equal(hourly.n_samples, [0, 12, 0])
    assert_array_equal(hourly.missing, [True, False, True])
    assert_array_equal(hourly.defrost, [False, True, False])
    assert len(resample_hourly([], np.zeros((0, 5)))) == 0


def test_jittered_timestamps_cap_coverage_at_one() -> None:
    ts = T0 + np.concatenate([300 * np.arange(12), 300 * np.arange(12) + 7])
    hourly = resample_hourly(ts, np.ones((24, 5)))
    assert_allclose(hourly.coverage, [1.0])
    assert hourly.n_samples[0] == 24


def test_bad_shapes_raise() -> None:
    with pytest.raises(ResampleError):
        resample_hourly([T0], np.zeros((1, 4)))
    with pytest.raises(ResampleError):
        resample_hourly([T0], np.zeros((1, 5)), defrost=[True, False])
    with pytest.raises(ResampleError):
        resample_hourly([T0], np.zeros((1, 5)), min_coverage=1.5)


finite = st.floats(min_value=-50, max_value=1500, allow_nan=False, allow_infinity=False)
samples = st.lists(
    st.tuples(
        st.integers(min_value=0, max_value=36 * 12 - 1), st.lists(finite, min_size=5, max_size=5)
    ),
    min_size=1,
    max_size=80,
)


@settings(max_examples=60, deadline=None)
@given(samples, st.randoms(use_true_random=False), st.floats(min_value=0.0, max_value=1.0))
def test_order_and_duplicates_never_change_the_result(data, rnd, min_cov: float) -> None:
    ts = [T0 + 300 * slot for slot, _ in data]
    rows = [r for _, r in data]
    base = resample_hourly(ts, rows, min_coverage=min_cov)

    doubled = list(zip(ts, rows, strict=True)) * 2
    rnd.shuffle(doubled)
    other = resample_hourly([t for t, _ in doubled], [r for _, r in doubled], min_coverage=min_cov)
    assert_array_equal(other.hour_ts, base.hour_ts)
    assert_array_equal(other.values, base.values)  # bit-identical, NaN in the same places
    assert_array_equal(other.coverage, base.coverage)
    assert_array_equal(other.missing, base.missing)

    ref = _reference(ts, rows, min_cov)
    for i, h in enumerate(base.hour_ts.tolist()):
        if h not in ref:
            assert base.missing[i] and base.n_samples[i] == 0
            continue
        means, cov = ref[h]
        assert math.isclose(base.coverage[i], cov)
        if means is None:
            assert base.missing[i]
        else:
            assert not base.missing[i]
            assert_allclose(base.values[i], means, rtol=1e-12, atol=1e-9)
    assert len(CHANNELS) == base.values.shape[1]
