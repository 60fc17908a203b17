"""The project's one percentile: every p50/p99 it reports, daemon, brain and bench alike.

Definition: linear interpolation between the two closest ranks, numpy's default
(``np.percentile(..., method="linear")``, Hyndman & Fan's type 7). For ``n`` sorted samples
``x[0] <= ... <= x[n-1]`` and ``q`` in [0, 100], the position is ``h = (n - 1) * q / 100``
and the value ``x[floor(h)] + (h - floor(h)) * (x[floor(h) + 1] - x[floor(h)])`` (computed
from the upper neighbour when the weight is >= 0.5, as numpy does, so the two agree to the
last bit). So p0 is the minimum, p100 the maximum, p50 the usual median, and a percentile
never leaves [min, max]. Figures from different tools (the daemon's Status, ``racbot-sim
bench``, the brain's round trips) are therefore comparable.

No third-party import: the control loop's process may use it. A numpy array is sorted by
numpy itself (its own ``sort``, no per-element Python objects); anything else by ``sorted``.
No samples: every figure NaN (count 0). A NaN sample makes every figure NaN.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any, TypedDict

__all__ = ["Summary", "percentile", "percentiles", "summarize", "table_figures"]


class Summary(TypedDict):
    """What :func:`summarize` reports: the sample count and its figures (NaN when empty)."""

    count: int
    min: float
    p50: float
    p99: float
    max: float
    mean: float


def _ordered(samples: Iterable[float] | Any) -> Sequence[float]:
    """The samples as floats in ascending order (a numpy array stays one, sorted by numpy)."""
    if hasattr(samples, "astype") and hasattr(samples, "sort"):  # a numpy array
        ordered = samples.astype(float).ravel()  # a copy: the caller's array is untouched
        ordered.sort()
        return ordered  # type: ignore[no-any-return]
    return sorted(float(x) for x in samples)


def _has_nan(ordered: Sequence[float]) -> bool:
    # numpy sorts NaN last; sorted() leaves it anywhere, hence the full scan of a list.
    if hasattr(ordered, "astype"):
        return len(ordered) > 0 and math.isnan(ordered[-1])
    return any(math.isnan(x) for x in ordered)


def _at(ordered: Sequence[float], q: float) -> float:
    """The ``q`` percentile of non-empty ascending ``ordered`` (the module's definition)."""
    n = len(ordered)
    h = (n - 1) * (q / 100.0)
    if h >= n - 1:
        return float(ordered[-1])
    lo = math.floor(h)
    gamma = h - lo
    below, above = float(ordered[lo]), float(ordered[lo + 1])
    diff = above - below
    return above - diff * (1.0 - gamma) if gamma >= 0.5 else below + diff * gamma


def percentiles(samples: Iterable[float] | Any, qs: Iterable[float]) -> list[float]:
    """The ``qs`` percentiles (each in [0, 100]) of ``samples``, one sort for all."""
    qs = [float(q) for q in qs]
    for q in qs:
        if not 0.0 <= q <= 100.0:  # NaN too
            raise ValueError(f"percentile q must be in [0, 100], got {q!r}")
    ordered = _ordered(samples)
    if len(ordered) == 0 or _has_nan(ordered):
        return [math.nan] * len(qs)
    return [_at(ordered, q) for q in qs]


def percentile(samples: Iterable[float] | Any, q: float) -> float:
    """The ``q`` percentile (``q`` in [0, 100]) of ``samples``; NaN when there are none."""
    return percentiles(samples, (q,))[0]


def summarize(samples: Iterable[float] | Any, scale: float = 1.0) -> Summary:
    """``count``, ``min``, ``p50``, ``p99``, ``max`` and ``mean`` of ``samples``, each figure
    times ``scale`` (``1e-3``: nanoseconds in, microseconds out); NaN figures when empty."""
    ordered = _ordered(samples)
    n = len(ordered)
    if n == 0 or _has_nan(ordered):
        nan = math.nan
        return Summary(count=n, min=nan, p50=nan, p99=nan, max=nan, mean=nan)
    mean = float(ordered.mean()) if hasattr(ordered, "mean") else math.fsum(ordered) / n
    return Summary(
        count=n,
        min=float(ordered[0]) * scale,
        p50=_at(ordered, 50.0) * scale,
        p99=_at(ordered, 99.0) * scale,
        max=float(ordered[-1]) * scale,
        mean=mean * scale,
    )


def table_figures(summary: Summary) -> dict[str, float]:
    """``{p50, p99, max}`` of a :func:`summarize`: the figures the project's tables and JSON
    report (the bench, the brain's round trips, the timer floor)."""
    return {"p50": summary["p50"], "p99": summary["p99"], "max": summary["max"]}
