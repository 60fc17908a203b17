"""The playing field and the robot glyphs, drawn on a matplotlib Axes (imported by drawers only).

Field: a RoboCup small-size league (SSL) Division B field, centred on the world origin with
+x along its length, the frame the daemon's poses are in. Robot: a triangle pointing along
the heading, the SSL's 0.18 m maximum robot diameter long.
"""

from __future__ import annotations

import math

from matplotlib.axes import Axes
from matplotlib.colors import to_rgb
from matplotlib.patches import Arc, Circle, Ellipse, Polygon, Rectangle, Wedge

from racbotd.field_geometry import (
    CENTER_CIRCLE_RADIUS_M,
    DEFENSE_DEPTH_M,
    DEFENSE_WIDTH_M,
    FIELD_BOUNDARY_M,
    FIELD_LENGTH_M,
    FIELD_WIDTH_M,
    GOAL_DEPTH_M,
    GOAL_WIDTH_M,
    ROBOT_SIZE_M,
)
from racbotd.viz.series import covariance_ellipse

__all__ = [
    "FIELD_BOUNDARY_M",
    "FIELD_LENGTH_M",
    "FIELD_WIDTH_M",
    "ROBOT_SIZE_M",
    "covariance_patch",
    "draw_field",
    "robot_patch",
]

FIELD_COLOR = "#3a7d44"
RUNOFF_COLOR = "#2f6b38"
LEGEND_STYLE = {
    "loc": "upper center",
    "fontsize": 8,
    "facecolor": RUNOFF_COLOR,
    "labelcolor": "white",
    "edgecolor": "none",
    "framealpha": 1.0,
}
"""The field views' legend, below the axes so that it never covers the path."""
LINE_COLOR = "#ffffff"


def draw_field(ax: Axes) -> None:
    """Field outline on ``ax`` (green carpet, white lines), equal aspect, data in metres."""
    half_l, half_w = FIELD_LENGTH_M / 2.0, FIELD_WIDTH_M / 2.0
    ax.set_facecolor(RUNOFF_COLOR)
    b = FIELD_BOUNDARY_M
    ax.add_patch(
        Rectangle(
            (-half_l - b, -half_w - b),
            FIELD_LENGTH_M + 2 * b,
            FIELD_WIDTH_M + 2 * b,
            facecolor=FIELD_COLOR,
            edgecolor="none",
            zorder=0,
        )
    )
    line = {"edgecolor": LINE_COLOR, "facecolor": "none", "linewidth": 1.2, "zorder": 1}
    ax.add_patch(Rectangle((-half_l, -half_w), FIELD_LENGTH_M, FIELD_WIDTH_M, **line))
    ax.plot([0.0, 0.0], [-half_w, half_w], color=LINE_COLOR, linewidth=1.2, zorder=1)
    ax.add_patch(Circle((0.0, 0.0), CENTER_CIRCLE_RADIUS_M, **line))
    for side in (-1.0, 1.0):
        x_line = side * half_l
        ax.add_patch(
            Rectangle(
                (min(x_line, x_line - side * DEFENSE_DEPTH_M), -DEFENSE_WIDTH_M / 2),
                DEFENSE_DEPTH_M,
                DEFENSE_WIDTH_M,
                **line,
            )
        )
        ax.add_patch(
            Rectangle(
                (min(x_line, x_line + side * GOAL_DEPTH_M), -GOAL_WIDTH_M / 2),
                GOAL_DEPTH_M,
                GOAL_WIDTH_M,
                **{**line, "edgecolor": "#dddddd"},
            )
        )
    ax.add_patch(Arc((0.0, 0.0), 0.1, 0.1, theta1=0, theta2=360, color=LINE_COLOR, zorder=1))
    ax.set_aspect("equal", adjustable="box")  # the limits stay as set; the box fits
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def full_field_limits() -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) showing the whole field with its run-off."""
    half_l = FIELD_LENGTH_M / 2.0 + FIELD_BOUNDARY_M + 0.1
    half_w = FIELD_WIDTH_M / 2.0 + FIELD_BOUNDARY_M + 0.1
    return -half_l, half_l, -half_w, half_w


def fit_limits(
    xs: list[float], ys: list[float], margin_m: float = 0.3, min_span_m: float = 1.0
) -> tuple[float, float, float, float]:
    """Limits around the finite points ``xs, ys`` (plus ``margin_m``, at least
    ``min_span_m`` wide and high); the whole field when there are none."""
    pts = [(x, y) for x, y in zip(xs, ys, strict=True) if math.isfinite(x) and math.isfinite(y)]
    if not pts:
        return full_field_limits()
    x0, x1 = min(p[0] for p in pts) - margin_m, max(p[0] for p in pts) + margin_m
    y0, y1 = min(p[1] for p in pts) - margin_m, max(p[1] for p in pts) + margin_m
    if x1 - x0 < min_span_m:
        c = 0.5 * (x0 + x1)
        x0, x1 = c - min_span_m / 2, c + min_span_m / 2
    if y1 - y0 < min_span_m:
        c = 0.5 * (y0 + y1)
        y0, y1 = c - min_span_m / 2, c + min_span_m / 2
    return x0, x1, y0, y1


def robot_patch(
    x_m: float, y_m: float, h_rad: float, color: str, filled: bool = True, zorder: float = 6
) -> Polygon:
    """A triangle at (x, y) pointing along ``h_rad``: nose 2/3 of ROBOT_SIZE_M ahead."""
    return Polygon(
        robot_triangle(x_m, y_m, h_rad),
        closed=True,
        facecolor=color if filled else "none",
        edgecolor="black" if filled else color,
        linewidth=1.0 if filled else 1.8,
        zorder=zorder,
    )


def robot_triangle(x_m: float, y_m: float, h_rad: float) -> list[tuple[float, float]]:
    """The pose triangle's three corners (nose first)."""
    size = ROBOT_SIZE_M
    c, s = math.cos(h_rad), math.sin(h_rad)
    local = ((2 * size / 3, 0.0), (-size / 3, size / 2.4), (-size / 3, -size / 2.4))
    return [(x_m + c * px - s * py, y_m + s * px + c * py) for px, py in local]


def covariance_patch(
    x_m: float, y_m: float, xx: float, xy: float, yy: float, color: str
) -> Ellipse:
    """The 95 % position confidence ellipse around (x, y): a tinted disc with a dark rim,
    drawn above the robot so that a small one stays visible."""
    width, height, angle = covariance_ellipse(xx, xy, yy)
    return Ellipse(
        (x_m, y_m),
        width,
        height,
        angle=angle,
        facecolor=(*to_rgb(color), 0.3),
        edgecolor="#1a1a1a",
        linewidth=1.0,
        zorder=7.6,
    )


def heading_wedge(
    x_m: float, y_m: float, h_rad: float, hh: float, color: str, radius_m: float = 0.35
) -> Wedge:
    """The heading's 95 % interval (+-1.96 sigma) as a faint wedge ahead of the robot."""
    sigma = math.sqrt(max(hh, 0.0))
    half = min(math.degrees(1.96 * sigma), 179.0)
    h = math.degrees(h_rad)
    return Wedge(
        (x_m, y_m),
        radius_m,
        h - half,
        h + half,
        facecolor=color,
        alpha=0.18,
        edgecolor="none",
        zorder=4,
    )


def fit_to_box(
    ax: Axes, limits: tuple[float, float, float, float]
) -> tuple[float, float, float, float]:
    """``limits`` widened along one axis so that one metre is as long in x as in y within
    ``ax``'s layout box: with an equal aspect the axes then fill their cell instead of
    shrinking to the data's proportions."""
    x0, x1, y0, y1 = limits
    box = ax.get_position(original=True)
    fig_w, fig_h = ax.figure.get_size_inches()
    box_ratio = (box.width * fig_w) / max(box.height * fig_h, 1e-9)
    data_ratio = (x1 - x0) / max(y1 - y0, 1e-9)
    if data_ratio < box_ratio:
        grow = 0.5 * ((y1 - y0) * box_ratio - (x1 - x0))
        x0, x1 = x0 - grow, x1 + grow
    else:
        grow = 0.5 * ((x1 - x0) / box_ratio - (y1 - y0))
        y0, y1 = y0 - grow, y1 + grow
    return x0, x1, y0, y1


def apply_limits(ax: Axes, limits: tuple[float, float, float, float]) -> None:
    """Set ``limits`` on ``ax``, fitted to its box (see :func:`fit_to_box`)."""
    x0, x1, y0, y1 = fit_to_box(ax, limits)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
