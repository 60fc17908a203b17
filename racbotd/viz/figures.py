"""The overview figure of one run: the field view and the paper's plots over time, one PNG.

Layout (a 4 x 3 grid, 18 x 12 in at 100 dpi = 1800 x 1200 px):

    +-------------------------+--------------------+---------------------+
    |                         | x, y vs reference  | h vs reference      |
    |  field (Fig. 6 view):   +--------------------+---------------------+
    |  estimate, reference,   | tracking x_e, y_e  | tracking h_e        |
    |  vision, truth, poses   +--------------------+---------------------+
    |                         | wheel speeds, v    | PWM words           |
    +-------------------------+--------------------+---------------------+
    | estimate/vision error   | m estimate         | I estimate          |
    +-------------------------+--------------------+---------------------+

Colours follow the paper's Fig. 5 in the time panels (x blue, y red, h green, vision
magenta); in the field panel the estimate is yellow (:data:`ESTIMATE_COLOR`) on the green
carpet, the reference orange dashed, vision magenta dots, the truth black. A panel a run has
no data for says so. Rendering uses a bare :class:`~matplotlib.figure.Figure` on the Agg
canvas: no pyplot, no global backend, safe next to a live window or in any thread.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from racbotd.viz.field import (
    LEGEND_STYLE,
    apply_limits,
    draw_field,
    fit_limits,
    robot_patch,
)
from racbotd.viz.series import RunSeries, VizError, unwrap_like

__all__ = [
    "ESTIMATE_COLOR",
    "FIGURE_DPI",
    "MAX_PLOT_POINTS",
    "REFERENCE_COLOR",
    "TRUTH_COLOR",
    "VISION_COLOR",
    "overview_figure",
    "write_overview_png",
]

ESTIMATE_COLOR = "#ffd400"
"""The estimated trajectory in the field panel (tests look for this colour)."""
REFERENCE_COLOR = "#ff7f0e"
VISION_COLOR = "#ff00ff"
TRUTH_COLOR = "#000000"
VIRTUAL_COLOR = "#00e5ff"
X_COLOR, Y_COLOR, H_COLOR = "tab:blue", "tab:red", "tab:green"
LEFT_COLOR, RIGHT_COLOR = "tab:purple", "tab:cyan"
EXTRA_COLORS = ("#00e5ff", "#ff66cc", "#b3ff66", "#cc99ff", "#66ffcc", "#ff5050", "#ffffff")
FIGURE_SIZE_IN = (18.0, 12.0)
FIGURE_DPI = 100
MAX_PLOT_POINTS = 20_000
"""Tick arrays are decimated to at most this many samples before drawing."""


def overview_figure(series: RunSeries, require_path: bool = False) -> Figure:
    """The overview :class:`Figure` of ``series`` (see the module docstring for the layout).

    ``require_path``: raise :class:`VizError` when the run has no trajectory at all (an
    empty recording), instead of drawing an empty field.
    """
    if require_path and not series.has_path:
        raise VizError("nothing to draw: the run has no trajectory (no ticks, vision or truth)")
    s = series.decimated(MAX_PLOT_POINTS)
    fig = Figure(figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(4, 3, width_ratios=(1.35, 1.0, 1.0))
    field = fig.add_subplot(grid[0:3, 0], label="field")
    _field_panel(field, s)
    panels = {
        "error": fig.add_subplot(grid[3, 0], label="error"),
        "position": fig.add_subplot(grid[0, 1], label="position"),
        "heading": fig.add_subplot(grid[0, 2], label="heading"),
        "tracking": fig.add_subplot(grid[1, 1], label="tracking"),
        "tracking_heading": fig.add_subplot(grid[1, 2], label="tracking_heading"),
        "wheels": fig.add_subplot(grid[2, 1], label="wheels"),
        "pwm": fig.add_subplot(grid[2, 2], label="pwm"),
        "mass": fig.add_subplot(grid[3, 1], label="mass"),
        "inertia": fig.add_subplot(grid[3, 2], label="inertia"),
    }
    _position_panel(panels["position"], s)
    _heading_panel(panels["heading"], s)
    pairs: dict[str, tuple[str, list[tuple[str, np.ndarray | None, str]]]] = {
        "tracking": (
            "tracking error [m] (x_e, y_e: robot frame)",
            [("x_e (forward)", s.x_e_m, X_COLOR), ("y_e (left)", s.y_e_m, Y_COLOR)],
        ),
        "tracking_heading": ("heading error h_e [rad]", [("h_e", s.h_e_rad, H_COLOR)]),
        "wheels": (
            "speed [m/s]",
            [
                ("left wheel", s.wheel_left_mps, LEFT_COLOR),
                ("right wheel", s.wheel_right_mps, RIGHT_COLOR),
                ("v (robot)", s.v_mps, "black"),
            ],
        ),
        "pwm": (
            "PWM word",
            [("left", s.pwm_left, LEFT_COLOR), ("right", s.pwm_right, RIGHT_COLOR)],
        ),
        "mass": ("m estimate [kg]", [("m", s.mass_kg, X_COLOR)]),
        "inertia": ("I estimate [kg m^2]", [("I", s.inertia_kgm2, Y_COLOR)]),
    }
    for name, (ylabel, lines) in pairs.items():
        _pair_panel(panels[name], s, ylabel, lines, bool(s.extra_curves.get(name)))
    _error_panel(panels["error"], s)
    for name, ax in panels.items():
        for curve in s.extra_curves.get(name, ()):
            ax.plot(curve.t_s, curve.values, linewidth=0.9, label=curve.label)
        _finish_time_panel(ax, s, name == "position")
    fig.suptitle(s.title, fontsize=11)
    return fig


def write_overview_png(series: RunSeries, path: str | Path, require_path: bool = False) -> Path:
    """Render :func:`overview_figure` to the PNG ``path`` (parent directories created)."""
    fig = overview_figure(series, require_path=require_path)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=FIGURE_DPI)
    return out


# --- panels --------------------------------------------------------------------------------


def _has(*arrays: np.ndarray | None) -> bool:
    return all(a is not None and len(a) > 0 for a in arrays)


def _no_data(ax: Axes, what: str, color: str = "0.4") -> None:
    ax.text(
        0.5,
        0.5,
        f"{what}: not in this run",
        transform=ax.transAxes,
        ha="center",
        va="center",
        fontsize=9,
        color=color,
    )


def _field_panel(ax: Axes, s: RunSeries) -> None:
    draw_field(ax)
    ax.set_title("field: estimate, reference, vision, truth", fontsize=10)
    xs: list[float] = []
    ys: list[float] = []

    def extend(x: np.ndarray | None, y: np.ndarray | None) -> None:
        if x is not None and y is not None:
            xs.extend(np.asarray(x, dtype=float).tolist())
            ys.extend(np.asarray(y, dtype=float).tolist())

    for i, path in enumerate(s.extra_paths):
        ax.plot(
            path.x_m,
            path.y_m,
            color=EXTRA_COLORS[i % len(EXTRA_COLORS)],
            linewidth=1.3,
            label=path.label,
            zorder=2,
        )
        extend(path.x_m, path.y_m)
        finite = np.isfinite(path.x_m) & np.isfinite(path.y_m)
        if finite.any():
            first = int(np.argmax(finite))
            ax.plot(path.x_m[first], path.y_m[first], "o", color="white", markersize=4, zorder=3)
    if _has(s.ref_x_m, s.ref_y_m):
        ax.plot(
            s.ref_x_m,
            s.ref_y_m,
            "--",
            color=REFERENCE_COLOR,
            linewidth=1.5,
            label="reference",
            zorder=3,
        )
        extend(s.ref_x_m, s.ref_y_m)
    if _has(s.vision_x_m, s.vision_y_m):
        ax.plot(
            s.vision_x_m,
            s.vision_y_m,
            ".",
            color=VISION_COLOR,
            markersize=3,
            label="vision",
            zorder=4,
        )
        extend(s.vision_x_m, s.vision_y_m)
    if _has(s.truth_x_m, s.truth_y_m):
        ax.plot(s.truth_x_m, s.truth_y_m, color=TRUTH_COLOR, linewidth=1.0, label="truth", zorder=4)
        extend(s.truth_x_m, s.truth_y_m)
        if _has(s.truth_h_rad):
            ax.add_patch(
                robot_patch(
                    float(s.truth_x_m[-1]),
                    float(s.truth_y_m[-1]),
                    float(s.truth_h_rad[-1]),
                    TRUTH_COLOR,
                    filled=False,
                )
            )
    if _has(s.x_m, s.y_m):
        ax.plot(s.x_m, s.y_m, color=ESTIMATE_COLOR, linewidth=2.2, label="estimate", zorder=5)
        extend(s.x_m, s.y_m)
        if _has(s.h_rad):
            ax.add_patch(
                robot_patch(float(s.x_m[0]), float(s.y_m[0]), float(s.h_rad[0]), "white", zorder=6)
            )
            ax.add_patch(
                robot_patch(
                    float(s.x_m[-1]), float(s.y_m[-1]), float(s.h_rad[-1]), ESTIMATE_COLOR, zorder=6
                )
            )
    apply_limits(ax, fit_limits(xs, ys))
    if not xs:
        _no_data(ax, "path", color="white")
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        # Below the axes: the legend never covers the path.
        ax.legend(bbox_to_anchor=(0.5, -0.08), ncol=4, **LEGEND_STYLE)


def _position_panel(ax: Axes, s: RunSeries) -> None:
    """x (blue) and y (red): estimate solid, reference dashed, truth dotted, vision dots."""
    ax.set_ylabel("position x (blue), y (red) [m]")
    drawn = False
    for i, (est, ref, truth, vision, color) in enumerate(
        (
            (s.x_m, s.ref_x_m, s.truth_x_m, s.vision_x_m, X_COLOR),
            (s.y_m, s.ref_y_m, s.truth_y_m, s.vision_y_m, Y_COLOR),
        )
    ):
        first = i == 0
        if _has(s.vision_t_s, vision):
            label = "vision (at receipt)" if first else None
            ax.plot(
                s.vision_t_s,
                vision,
                ".",
                color=VISION_COLOR,
                markersize=1.5,
                alpha=0.6,
                label=label,
                zorder=1,
            )
            drawn = True
        if _has(s.t_s, est):
            ax.plot(s.t_s, est, color=color, linewidth=1.2, label="x" if first else "y", zorder=3)
            drawn = True
        if _has(s.t_s, ref):
            ax.plot(
                s.t_s,
                ref,
                "--",
                color=color,
                linewidth=1.0,
                alpha=0.8,
                label="reference" if first else None,
                zorder=2,
            )
            drawn = True
        if _has(s.truth_t_s, truth):
            ax.plot(
                s.truth_t_s,
                truth,
                ":",
                color="black",
                linewidth=1.0,
                label="truth" if first else None,
                zorder=4,
            )
            drawn = True
    if not drawn and not s.extra_curves.get("position"):
        _no_data(ax, "x, y")


def _heading_panel(ax: Axes, s: RunSeries) -> None:
    ax.set_ylabel("heading h [rad]")
    base_t, base_h = None, None
    if _has(s.t_s, s.h_rad):
        base_t, base_h = s.t_s, np.unwrap(s.h_rad)
    elif _has(s.truth_t_s, s.truth_h_rad):
        base_t, base_h = s.truth_t_s, np.unwrap(s.truth_h_rad)
    if base_h is None:
        _no_data(ax, "heading")
        return
    if _has(s.t_s, s.h_rad):
        ax.plot(base_t, base_h, color=H_COLOR, linewidth=1.2, label="h estimate")
    if _has(s.t_s, s.ref_h_rad):
        ref = unwrap_like(base_t, base_h, s.t_s, s.ref_h_rad)
        ax.plot(s.t_s, ref, "--", color=H_COLOR, linewidth=1.0, alpha=0.8, label="h reference")
    if _has(s.truth_t_s, s.truth_h_rad):
        truth = unwrap_like(base_t, base_h, s.truth_t_s, s.truth_h_rad)
        ax.plot(s.truth_t_s, truth, ":", color="black", linewidth=1.0, label="h truth")
    if _has(s.vision_t_s, s.vision_h_rad):
        vision = unwrap_like(base_t, base_h, s.vision_t_s, s.vision_h_rad)
        ax.plot(
            s.vision_t_s,
            vision,
            ".",
            color=VISION_COLOR,
            markersize=1.5,
            alpha=0.6,
            label="h vision (at receipt)",
            zorder=1,
        )


def _pair_panel(
    ax: Axes,
    s: RunSeries,
    ylabel: str,
    lines: list[tuple[str, np.ndarray | None, str]],
    has_extras: bool,
) -> None:
    ax.set_ylabel(ylabel)
    drawn = False
    for label, values, color in lines:
        if _has(s.t_s, values) and np.isfinite(values).any():
            ax.plot(s.t_s, values, color=color, linewidth=1.0, label=label)
            drawn = True
    if not drawn and not has_extras:
        _no_data(ax, ylabel.split(" [")[0])


def _error_panel(ax: Axes, s: RunSeries) -> None:
    ax.set_ylabel("error vs truth [m]")
    drawn = False
    if _has(s.vision_error_t_s, s.vision_error_m):
        ax.plot(
            s.vision_error_t_s,
            s.vision_error_m,
            ".",
            color=VISION_COLOR,
            markersize=2,
            label="|vision - truth|",
        )
        drawn = True
    if _has(s.t_s, s.estimate_error_m) and np.isfinite(s.estimate_error_m).any():
        ax.plot(s.t_s, s.estimate_error_m, color=X_COLOR, linewidth=1.0, label="|estimate - truth|")
        drawn = True
    if not drawn:
        _no_data(ax, "ground truth")


def _finish_time_panel(ax: Axes, s: RunSeries, label_events: bool) -> None:
    ax.set_xlabel("t [s]")
    ax.grid(True, alpha=0.3)
    for t, label in _thinned(s.events):
        ax.axvline(t, color="0.55", linewidth=0.7, linestyle=":", zorder=0)
        if label_events:
            ax.annotate(
                label,
                (t, 1.0),
                xycoords=("data", "axes fraction"),
                rotation=90,
                fontsize=6,
                va="top",
                ha="right",
                color="0.35",
            )
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(fontsize=7, loc="best")


def _thinned(events: list[tuple[float, str]], max_events: int = 40) -> list[tuple[float, str]]:
    """Events worth a line: a streamed command (setVelocity every 0.1 s) marks only where
    its stream starts or changes, and at most ``max_events`` marks in all."""
    out: list[tuple[float, str]] = []
    last_label, last_t = None, -math.inf
    for t, label in sorted(e for e in events if math.isfinite(e[0])):
        if label != last_label or t - last_t > 1.0:
            out.append((t, label))
        last_label, last_t = label, t
    return out[:max_events]
