"""racbotd.stats: the one percentile is numpy's linear one, monotone and within the samples."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from racbotd.stats import percentile, percentiles, summarize, table_figures

finite = st.floats(min_value=-1e9, max_value=1e9, allow_nan=False, allow_infinity=False)
samples_st = st.lists(finite, min_size=1, max_size=200)
integers_st = st.lists(st.integers(min_value=0, max_value=10**12), min_size=1, max_size=200)
q_st = st.floats(min_value=0.0, max_value=100.0)


@given(samples_st, q_st)
def test_equals_numpy_default_percentile(samples, q):
    expected = float(np.percentile(np.array(samples), q))
    assert percentile(samples, q) == expected
    assert percentile(np.array(samples), q) == expected  # numpy's sort, same result


@given(integers_st, q_st)
def test_integer_samples_equal_numpy(samples, q):
    """Nanosecond counts from perf_counter_ns, as the benchmarks hand them in."""
    assert percentile(samples, q) == pytest.approx(float(np.percentile(samples, q)), rel=1e-15)


@given(samples_st, q_st, q_st)
def test_monotone_in_q(samples, q1, q2):
    lo, hi = sorted((q1, q2))
    a, b = percentiles(samples, (lo, hi))
    assert a <= b


@given(samples_st, q_st)
def test_within_min_and_max(samples, q):
    assert min(samples) <= percentile(samples, q) <= max(samples)


@given(samples_st)
def test_ends_are_min_and_max_and_the_input_is_not_sorted_in_place(samples):
    array = np.array(samples)
    before = array.copy()
    assert percentiles(array, (0.0, 100.0)) == [min(samples), max(samples)]
    assert np.array_equal(array, before)


@given(samples_st)
def test_summary_agrees_with_percentile(samples):
    s = summarize(samples)
    assert s["count"] == len(samples)
    assert s["min"] == min(samples) and s["max"] == max(samples)
    assert s["p50"] == percentile(samples, 50.0) and s["p99"] == percentile(samples, 99.0)
    assert s["mean"] == pytest.approx(float(np.mean(samples)), rel=1e-9, abs=1e-6)
    assert summarize(np.array(samples)) == pytest.approx(s, rel=1e-12, abs=1e-6)


def test_scale_and_known_values():
    s = summarize(range(1, 101), scale=1e-3)  # 1..100 ns -> us
    assert s["count"] == 100
    assert s["p50"] == pytest.approx(0.0505) and s["p99"] == pytest.approx(0.09901)
    assert s["max"] == pytest.approx(0.1) and s["min"] == pytest.approx(0.001)
    assert percentile([3.0, 1.0, 2.0], 50.0) == 2.0
    assert percentile([1.0, 2.0], 25.0) == 1.25
    assert table_figures(summarize([1.0, 2.0, 3.0])) == {"p50": 2.0, "p99": 2.98, "max": 3.0}


def test_empty_and_nan_give_nan_and_bad_q_raises():
    assert math.isnan(percentile([], 50.0))
    empty = summarize([])
    assert empty["count"] == 0 and all(math.isnan(empty[k]) for k in ("min", "p99", "mean"))
    assert math.isnan(percentile([1.0, math.nan, 2.0], 50.0))
    assert math.isnan(percentile(np.array([1.0, math.nan]), 0.0))
    for q in (-1.0, 100.5, math.nan):
        with pytest.raises(ValueError):
            percentile([1.0], q)
        with pytest.raises(ValueError):
            percentile([], q)
