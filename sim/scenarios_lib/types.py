"""Types shared by the paper-reproduction scenarios: results, metric specs, plot specs."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from racbotd.flight.format import Recording

__all__ = [
    "Goal",
    "Line",
    "MetricSpec",
    "Panel",
    "PlotSpec",
    "ScenarioResult",
    "ScenarioSpec",
    "rms",
    "settle_time_s",
]

Metric = float | bool


@dataclass(frozen=True)
class Goal:
    """A bound a metric must meet: ``value op threshold`` (``op`` one of <, <=, >, >=, ==)."""

    op: Literal["<", "<=", ">", ">=", "=="]
    threshold: float | bool

    def holds(self, value: Metric) -> bool:
        """True when ``value`` meets the bound (a NaN never does)."""
        if isinstance(value, float) and math.isnan(value):
            return False
        t = self.threshold
        return {
            "<": value < t,
            "<=": value <= t,
            ">": value > t,
            ">=": value >= t,
            "==": value == t,
        }[self.op]

    def __str__(self) -> str:
        return (
            f"{self.op} {self.threshold:g}"
            if not isinstance(self.threshold, bool)
            else (f"{self.op} {self.threshold}")
        )


@dataclass(frozen=True)
class MetricSpec:
    """One metric of a scenario, as the report shows it.

    ``worst`` says which end of the seeds is the worst case ("max": larger is worse, "min":
    smaller is worse, "all": a boolean that must hold for every seed).
    """

    key: str
    unit: str
    description: str
    goal: Goal | None = None
    paper: str = "not reported"
    worst: Literal["max", "min", "all"] = "max"


@dataclass(frozen=True)
class Line:
    """One curve: ``series[y]`` against ``series[x]``."""

    x: str
    y: str
    label: str
    style: str = "-"
    color: str | None = None


@dataclass(frozen=True)
class Panel:
    """One axes of a figure."""

    ylabel: str
    lines: tuple[Line, ...]
    xlabel: str = "t [s]"
    equal_aspect: bool = False
    log_y: bool = False
    log_x: bool = False


@dataclass(frozen=True)
class PlotSpec:
    """One figure (one PNG, ``<scenario>-<stem>.png``): panels stacked vertically."""

    stem: str
    title: str
    panels: tuple[Panel, ...]


@dataclass
class ScenarioResult:
    """What one run of a scenario produced: metrics, arrays to plot, the plots, notes.

    ``overview`` is the flight recording of the run that best represents the scenario (its
    nominal case; the module says which): the overview figure is drawn from it as
    ``racbotctl viz`` draws a daemon's recording. None: drawn from ``series`` instead.
    """

    name: str
    seed: int
    metrics: dict[str, Metric]
    series: dict[str, np.ndarray] = field(default_factory=dict)
    plots: tuple[PlotSpec, ...] = ()
    notes: list[str] = field(default_factory=list)
    overview: Recording | None = None


@dataclass(frozen=True)
class ScenarioSpec:
    """A registered scenario: ``run(seed)`` and what the report needs to present it."""

    name: str
    figure: str  # the paper's figure or section it reproduces
    description: str
    run: Callable[[int], ScenarioResult]
    metrics: tuple[MetricSpec, ...]
    paper_summary: str


def rms(values: np.ndarray) -> float:
    """Root mean square of ``values`` (NaN for an empty array)."""
    values = np.asarray(values, dtype=float)
    return float(np.sqrt(np.mean(values**2))) if values.size else math.nan


def settle_time_s(t_s: np.ndarray, error: np.ndarray, threshold: float, t0_s: float) -> float:
    """Time after ``t0_s`` from which ``|error| < threshold`` holds to the end of the arrays
    (NaN when it does not hold at the last sample)."""
    inside = np.abs(error) < threshold
    if not inside.size or not inside[-1]:
        return math.nan
    outside = np.nonzero(~inside)[0]
    if not outside.size:
        return max(float(t_s[0]) - t0_s, 0.0)
    return max(float(t_s[outside[-1] + 1]) - t0_s, 0.0)
