"""What the overview figure draws, as plain arrays: :class:`RunSeries`, and its adapters.

Two producers feed the same figure (:mod:`racbotd.viz.figures`): a flight recording
(:func:`from_recording`: the daemon's every tick) and a lock-step scenario of ``racbot-sim``
(:func:`from_named_series`: the arrays a ``ScenarioResult`` keeps). Neither is imported here
(a ``Recording`` is duck-typed), and neither is matplotlib: this module is numpy only, so
adapting a run costs nothing when nothing is drawn.

Every array is optional: a panel whose data a run does not have says so instead of
pretending. Times are seconds from the start of the run.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from racbotd.control.interfaces import StepMode

__all__ = [
    "PANELS",
    "Curve",
    "Path2D",
    "RunSeries",
    "VizError",
    "covariance_ellipse",
    "from_named_series",
    "from_recording",
    "unwrap_like",
]

Array = np.ndarray

PANELS = (
    "position",
    "heading",
    "tracking",
    "tracking_heading",
    "wheels",
    "pwm",
    "mass",
    "inertia",
    "error",
)
"""Names of the overview's time panels (keys of :attr:`RunSeries.extra_curves`)."""

_TRACKING_MODES = (int(StepMode.TRACK), int(StepMode.APPROACH), int(StepMode.ALIGN))
"""Step modes in which the reference and tracking errors mean something."""


class VizError(ValueError):
    """A run cannot be drawn (e.g. it holds no trajectory); the message says why."""


@dataclass(frozen=True)
class Curve:
    """One extra labelled curve of a time panel (another run of a scenario, ...)."""

    label: str
    t_s: Array
    values: Array


@dataclass(frozen=True)
class Path2D:
    """One extra labelled path of the field panel (another run of a scenario)."""

    label: str
    x_m: Array
    y_m: Array


@dataclass
class RunSeries:
    """One run's arrays for the overview figure; None: not recorded in this run.

    Tick arrays (``t_s`` and everything with its length): the estimate ``x_m, y_m, h_rad``,
    the reference ``ref_*`` (NaN where none is tracked), the tracking errors of eq. (10)
    ``x_e_m, y_e_m, h_e_rad``, wheel speeds, PWM words, measured speed, adaptive m and I.
    Vision and truth have their own times. ``extra_paths`` / ``extra_curves`` hold further
    runs (a scenario sweeps starts or gains); ``events`` are (time, label) marks (commands,
    faults).
    """

    title: str
    t_s: Array | None = None
    x_m: Array | None = None
    y_m: Array | None = None
    h_rad: Array | None = None
    ref_x_m: Array | None = None
    ref_y_m: Array | None = None
    ref_h_rad: Array | None = None
    x_e_m: Array | None = None
    y_e_m: Array | None = None
    h_e_rad: Array | None = None
    wheel_left_mps: Array | None = None
    wheel_right_mps: Array | None = None
    v_mps: Array | None = None
    pwm_left: Array | None = None
    pwm_right: Array | None = None
    mass_kg: Array | None = None
    inertia_kgm2: Array | None = None
    vision_t_s: Array | None = None
    vision_x_m: Array | None = None
    vision_y_m: Array | None = None
    vision_h_rad: Array | None = None
    truth_t_s: Array | None = None
    truth_x_m: Array | None = None
    truth_y_m: Array | None = None
    truth_h_rad: Array | None = None
    estimate_error_m: Array | None = None  # |estimate - truth| at t_s
    vision_error_t_s: Array | None = None
    vision_error_m: Array | None = None  # |vision - truth| at its capture
    extra_paths: list[Path2D] = field(default_factory=list)
    extra_curves: dict[str, list[Curve]] = field(default_factory=dict)
    events: list[tuple[float, str]] = field(default_factory=list)

    @property
    def has_path(self) -> bool:
        """True when the field panel has a path to draw (two finite points or more)."""
        pairs = [(self.x_m, self.y_m), (self.truth_x_m, self.truth_y_m)]
        pairs += [(p.x_m, p.y_m) for p in self.extra_paths]
        pairs.append((self.vision_x_m, self.vision_y_m))
        return any(
            x is not None and y is not None and int(np.sum(np.isfinite(x) & np.isfinite(y))) >= 2
            for x, y in pairs
        )

    def decimated(self, max_points: int) -> RunSeries:
        """A copy whose tick arrays keep every k-th sample (at most ``max_points``): a
        1 kHz recording of minutes draws as fast as a short one and looks the same."""
        n = 0 if self.t_s is None else len(self.t_s)
        if n <= max_points:
            return self
        k = math.ceil(n / max_points)
        tick = {
            name: getattr(self, name)[::k]
            for name in _TICK_FIELDS
            if getattr(self, name) is not None and len(getattr(self, name)) == n
        }
        copy = RunSeries(**{**self.__dict__, **tick})
        return copy


_TICK_FIELDS = (
    "t_s",
    "x_m",
    "y_m",
    "h_rad",
    "ref_x_m",
    "ref_y_m",
    "ref_h_rad",
    "x_e_m",
    "y_e_m",
    "h_e_rad",
    "wheel_left_mps",
    "wheel_right_mps",
    "v_mps",
    "pwm_left",
    "pwm_right",
    "mass_kg",
    "inertia_kgm2",
    "estimate_error_m",
)


def covariance_ellipse(
    xx: float, xy: float, yy: float, probability: float = 0.95
) -> tuple[float, float, float]:
    """The ``probability`` confidence ellipse of a 2-D Gaussian position: (width [m],
    height [m], angle [deg] of the width axis from +x), matplotlib's Ellipse arguments.

    For two degrees of freedom the chi-square quantile is closed form, -2 ln(1 - p)
    (5.99 at 95 %); the semi-axes are sqrt(quantile * eigenvalue).
    """
    cov = np.array([[xx, xy], [xy, yy]], dtype=float)
    if not np.all(np.isfinite(cov)):
        return 0.0, 0.0, 0.0
    values, vectors = np.linalg.eigh(cov)
    values = np.clip(values, 0.0, None)
    scale = -2.0 * math.log(1.0 - probability)
    width = 2.0 * math.sqrt(scale * values[1])
    height = 2.0 * math.sqrt(scale * values[0])
    angle = math.degrees(math.atan2(vectors[1, 1], vectors[0, 1]))
    return width, height, angle


def unwrap_like(reference_t: Array, reference_h: Array, t: Array, h: Array) -> Array:
    """``h`` shifted by whole turns to lie within pi of the (unwrapped) ``reference_h`` at
    the same times, so that estimate, reference, truth and vision headings overlay."""
    h = np.asarray(h, dtype=float)
    if reference_h is None or len(reference_h) == 0 or len(h) == 0:
        return np.unwrap(h) if len(h) else h
    finite = np.isfinite(reference_h)
    if not finite.any():
        return h
    base = np.interp(t, reference_t[finite], reference_h[finite])
    return base + np.remainder(h - base + math.pi, math.tau) - math.pi


def _rel(values: Sequence[float] | Array, t0: float) -> Array:
    return np.asarray(values, dtype=float) - t0


def from_recording(recording: Any, title: str | None = None) -> RunSeries:
    """A flight recording (:class:`racbotd.flight.format.Recording`) as a :class:`RunSeries`.

    The reference and tracking errors are NaN on ticks that track nothing (halt, idle,
    fault); vision is placed at its receive time (the capture time is on the camera's
    clock); the estimate error is computed where the recording has the simulated truth.
    """
    ticks: Mapping[str, Array] = recording.ticks
    t = np.asarray(ticks.get("time_s", np.zeros(0)), dtype=float)
    n = len(t)
    times = [t[:1]]
    if recording.vision:
        times.append(np.array([recording.vision[0].receive_s]))
    truth = np.asarray(recording.truth, dtype=float).reshape(-1, 4)
    if len(truth):
        times.append(truth[:1, 0])
    starts = np.concatenate(times)
    t0 = float(starts.min()) if starts.size else 0.0
    header = recording.header
    name = title or (
        f"flight recording {', '.join(str(f).rsplit('/', 1)[-1] for f in recording.files)}: "
        f"robot {header.get('robot_id', '?')}, racbotd {header.get('racbotd_version', '?')}, "
        f"{n} ticks"
    )
    series = RunSeries(title=name)
    if n:
        mode = np.asarray(ticks["mode"])
        tracking = np.isin(mode, _TRACKING_MODES)

        def col(key: str, mask: bool = False) -> Array:
            values = np.asarray(ticks[key], dtype=float)
            return np.where(tracking, values, np.nan) if mask else values

        series.t_s = t - t0
        series.x_m, series.y_m, series.h_rad = col("x_m"), col("y_m"), col("h_rad")
        series.ref_x_m = col("ref_x_m", True)
        series.ref_y_m = col("ref_y_m", True)
        series.ref_h_rad = col("ref_h_rad", True)
        series.x_e_m = col("x_e_m", True)
        series.y_e_m = col("y_e_m", True)
        series.h_e_rad = np.remainder(col("h_e_rad", True) + math.pi, math.tau) - math.pi
        series.wheel_left_mps = col("wheel_speed_left_mps")
        series.wheel_right_mps = col("wheel_speed_right_mps")
        series.v_mps = col("v_mps")
        series.pwm_left = col("pwm_word_left")
        series.pwm_right = col("pwm_word_right")
        series.mass_kg = col("mass_kg")
        series.inertia_kgm2 = col("inertia_kgm2")
    seen = [v for v in recording.vision if v.pose is not None]
    if seen:
        series.vision_t_s = _rel([v.receive_s for v in seen], t0)
        pose = np.asarray([v.pose for v in seen], dtype=float)
        series.vision_x_m, series.vision_y_m, series.vision_h_rad = pose.T
    if len(truth):
        series.truth_t_s = truth[:, 0] - t0
        series.truth_x_m, series.truth_y_m, series.truth_h_rad = truth[:, 1:4].T
        if n and series.x_m is not None:
            tx = np.interp(series.t_s, series.truth_t_s, series.truth_x_m)
            ty = np.interp(series.t_s, series.truth_t_s, series.truth_y_m)
            inside = (series.t_s >= series.truth_t_s[0]) & (series.t_s <= series.truth_t_s[-1])
            series.estimate_error_m = np.where(
                inside, np.hypot(series.x_m - tx, series.y_m - ty), np.nan
            )
    for command in recording.commands:
        kind = command.message.get("type", "?") if isinstance(command.message, dict) else "?"
        mark = "" if command.result != "refused" else f" refused ({command.code})"
        series.events.append((float(command.time_s) - t0, f"{kind}{mark}"))
    for time_s, _reason in recording.faults:
        series.events.append((float(time_s) - t0, "fault"))
    return series


# --- the scenarios' named series ---------------------------------------------------------

_DIRECT = {
    "est_x_m": "x_m",
    "est_y_m": "y_m",
    "est_h_rad": "h_rad",
    "ref_x_m": "ref_x_m",
    "ref_y_m": "ref_y_m",
    "ref_h_rad": "ref_h_rad",
    "cmd_h_rad": "ref_h_rad",
    "v_mps": "v_mps",
    "mass_kg": "mass_kg",
    "inertia_kgm2": "inertia_kgm2",
    "est_err_m": "estimate_error_m",
    "x_e_m": "x_e_m",
    "y_e_m": "y_e_m",
    "h_e_rad": "h_e_rad",
}
"""Scenario series names that map one to one onto a :class:`RunSeries` field."""

_TRUTH = {"x_m": "truth_x_m", "y_m": "truth_y_m", "h_rad": "truth_h_rad"}
"""In a lock-step scenario the plain pose names are the plant's true pose."""

_EXTRA_PREFIXES: tuple[tuple[str, str, float, str], ...] = (
    # (key prefix, panel, factor, label template); the rest of the key is the run's tag.
    ("odo_x_", "position", 1.0, "x, odometry only {tag}"),
    ("y_ky", "position", 1.0, "y, K_y = {tag}"),
    ("err_", "tracking", 1.0, "|position - reference| {tag}"),
    ("d_", "tracking", 1.0, "distance to the goal {tag}"),
    ("m_true_", "mass", 1.0, "true m {tag}"),
    ("m_", "mass", 1.0, "m estimate {tag}"),
    ("i_true_", "inertia", 0.01, "true I {tag}"),
    ("i_", "inertia", 0.01, "I estimate {tag}"),  # the scenarios keep I x 100
)
"""Multi-run scenario series: which panel their curves go to (a first match wins)."""

_UNIT_TAGS = ("m", "rad", "mps", "radps", "kg", "kgm2")
"""A key's tail that is its unit (``odo_x_m``), not a run's tag."""
_PATH_X = re.compile(r"^x_(?P<tag>[A-Za-z0-9]+)$")


def _natural(key: str) -> list[str | int]:
    """Sort key putting ``y_ky20`` before ``y_ky160`` (numbers by value)."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", key)]


def from_named_series(series: Mapping[str, Array], title: str, time_key: str = "t_s") -> RunSeries:
    """A :class:`RunSeries` from named arrays, as ``racbot-sim`` scenarios keep them.

    Conventions (those of ``sim/scenarios_lib``): ``t_s`` is the tick time; ``x_m``, ``y_m``,
    ``h_rad`` the true pose; ``est_*`` the estimate; ``cmd_h_rad`` the commanded heading;
    ``est_err_m`` the estimate error; ``vision_t_s`` with ``vision_err_m`` the camera's
    error; pairs ``x_<tag>``/``y_<tag>`` further runs' paths; the prefixes of
    ``_EXTRA_PREFIXES`` further runs' curves. Arrays of another length than ``t_s`` (a
    sweep's summary) are left out.
    """
    out = RunSeries(title=title)
    t = series.get(time_key)
    if t is None:
        return out
    t = np.asarray(t, dtype=float)
    n = len(t)
    out.t_s = t
    used = {time_key}
    for key, name in {**_DIRECT, **_TRUTH}.items():
        value = series.get(key)
        if value is not None and len(value) == n:
            setattr(out, name, np.asarray(value, dtype=float))
            used.add(key)
    if out.truth_x_m is not None or out.truth_h_rad is not None:
        out.truth_t_s = t
    vt, ve = series.get("vision_t_s"), series.get("vision_err_m")
    if vt is not None and ve is not None and len(vt) == len(ve):
        out.vision_error_t_s = np.asarray(vt, dtype=float)
        out.vision_error_m = np.asarray(ve, dtype=float)
        used |= {"vision_t_s", "vision_err_m"}
    for key in sorted(series, key=_natural):
        match = _PATH_X.match(key)
        y_key = f"y_{match['tag']}" if match else None
        if match and y_key in series and key not in used:
            x, y = np.asarray(series[key], dtype=float), np.asarray(series[y_key], dtype=float)
            if len(x) == len(y):
                out.extra_paths.append(Path2D(f"run {match['tag']}", x, y))
                used |= {key, y_key}
    for key in sorted(series, key=_natural):
        if key in used or len(series[key]) != n:
            continue
        for prefix, panel, factor, label in _EXTRA_PREFIXES:
            if key.startswith(prefix):
                values = np.asarray(series[key], dtype=float) * factor
                tag = key[len(prefix) :]
                tag = "" if tag in _UNIT_TAGS else tag
                curve = Curve(label.format(tag=tag).strip(), t, values)
                out.extra_curves.setdefault(panel, []).append(curve)
                used.add(key)
                break
    return out
