"""The team view: every robot of a team on one field, one colour each, and a side table.

Input: a ``Mapping[int, TelemetryHistory]`` (robot id -> the trails of its Telemetry), so
anything that hears the team's Telemetry can feed it: a brain, or ``racbotctl viz`` with
several ``--socket`` (one feed each). Two front ends, like the single-robot live view:

- :func:`render_team_snapshot` draws the histories once into a PNG, headless (Agg);
- :func:`run_team_window` shows a window that calls ``poll()`` (which returns the current
  histories) every :data:`~racbotd.viz.live.REFRESH_MS` and redraws; check
  :func:`~racbotd.viz.live.gui_unavailable` first, as ``racbotctl viz`` does.

Per robot, in its colour (:func:`robot_color`, a fixed palette by robot id): the estimate
as a filled triangle with its 95 % covariance ellipse and its path (solid), the true pose
(simulation only) as an outlined triangle and its path (dashed), the reference path faint
and dotted, and its id as a label next to it. The table has one row per robot: id, mode,
localised, speed, estimate - truth distance, loop jitter p99 and missed ticks (overruns),
faults. A robot whose history stopped growing :data:`SILENT_S` ago is drawn grey and marked
"(silent)": it crashed, lost its link, or was switched off.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Ellipse, Polygon, Rectangle
from matplotlib.text import Annotation, Text

import protocol
from racbotd.viz.field import (
    LEGEND_STYLE,
    apply_limits,
    covariance_patch,
    draw_field,
    fit_limits,
    full_field_limits,
    robot_patch,
    robot_triangle,
)
from racbotd.viz.history import TelemetryHistory
from racbotd.viz.live import (
    gui_unavailable,
    poll_window,
    save_snapshot,
    snapshot_figure,
    window_figure,
)
from racbotd.viz.series import covariance_ellipse

__all__ = [
    "PALETTE",
    "SILENT_COLOR",
    "SILENT_S",
    "RobotArtists",
    "TeamView",
    "gui_unavailable",
    "render_team_snapshot",
    "robot_color",
    "run_team_window",
    "silent_by_stamp",
]

PALETTE = (
    "#ffd000",  # 0 yellow
    "#1e90ff",  # 1 blue
    "#ff3030",  # 2 red
    "#ff8c00",  # 3 orange
    "#b040ff",  # 4 purple
    "#00e5ff",  # 5 cyan
    "#ff66cc",  # 6 pink
    "#8b4513",  # 7 brown
    "#b0ff30",  # 8 lime
    "#0030a0",  # 9 navy
    "#800040",  # 10 maroon
    "#f5deb3",  # 11 wheat
    "#a0a0ff",  # 12 lavender
    "#008080",  # 13 teal
    "#ff9090",  # 14 salmon
    "#202020",  # 15 charcoal
)
"""Robot id -> colour (16 distinct ones, none near the field's greens, the white lines or
:data:`SILENT_COLOR`; the first six, an SSL Division B team, the most distinct)."""
SILENT_COLOR = "#9a9a9a"
"""A silent robot's artists and table row."""
SILENT_S = 3.0
"""A robot whose history got no new Telemetry for this long is silent [s]."""
MARGIN_M = 0.4
"""Room around the fitted trails [m]."""
FAULT_CHARS = 24
"""A row's faults are cut to this many characters."""
ROW_STEP = 0.045
"""Table rows' spacing, in table-axes fractions (17 lines: a header and 16 robots)."""
ROW_X = 0.03
"""Where the table's text starts, right of the colour swatches (table-axes fraction)."""
TEAM_SIZE_IN = (16.0, 8.5)

_HEADER = f"{'id':>3}  {'mode':<10} {'loc':<3} {'v[m/s]':>6} {'err[mm]':>7} {'p99[us]':>7} "
_HEADER += f"{'missed':>6}  faults"


def robot_color(robot_id: int) -> str:
    """The colour of robot ``robot_id`` (ids beyond 15 repeat the palette)."""
    return PALETTE[robot_id % len(PALETTE)]


def silent_by_stamp(
    histories: Mapping[int, TelemetryHistory], silent_s: float = SILENT_S
) -> set[int]:
    """Robots whose newest Telemetry is ``silent_s`` older (by ``stamp_s``) than the team's
    newest, and robots without any: right only when the robots share a clock (one
    simulation), since ``stamp_s`` is each sender's own clock."""
    stamps = {rid: h.latest.stamp_s for rid, h in histories.items() if h.latest is not None}
    newest = max(stamps.values(), default=0.0)
    return {rid for rid in histories if rid not in stamps or stamps[rid] < newest - silent_s}


def _ink(color: str) -> str:
    """Black or white, whichever reads better on ``color``."""
    r, g, b = to_rgb(color)
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"


@dataclass
class RobotArtists:
    """One robot's artists on the team figure (hidden until it has Telemetry)."""

    robot_id: int
    color: str
    estimate: Polygon
    ellipse: Ellipse
    estimate_trail: Line2D
    truth: Polygon
    truth_trail: Line2D
    reference_trail: Line2D
    label: Annotation
    swatch: Rectangle
    row: Text

    def field_artists(self) -> tuple:
        """The artists on the field (not the table's)."""
        return (
            self.estimate,
            self.ellipse,
            self.estimate_trail,
            self.truth,
            self.truth_trail,
            self.reference_trail,
            self.label,
        )

    def paint(self, color: str) -> None:
        """Colour every artist ``color`` (the robot's own, or grey when silent)."""
        rgb = to_rgb(color)
        self.estimate.set_facecolor(color)
        self.ellipse.set_facecolor((*rgb, 0.3))
        self.truth.set_edgecolor(color)
        for line in (self.estimate_trail, self.truth_trail, self.reference_trail):
            line.set_color(color)
        patch = self.label.get_bbox_patch()
        if patch is not None:
            patch.set_facecolor(color)
        self.label.set_color(_ink(color))
        self.swatch.set_facecolor(color)


class TeamView:
    """The artists of the team figure; :meth:`update` redraws them from the histories.

    :attr:`robots` holds each robot's :class:`RobotArtists` (made when the robot first
    appears), :attr:`silent` the robots drawn as silent by the last update.
    """

    def __init__(self, fig: Figure, full_field: bool = False) -> None:
        self.fig = fig
        self.full_field = full_field
        grid = fig.add_gridspec(1, 2, width_ratios=(1.75, 1.0))
        self.field: Axes = fig.add_subplot(grid[0, 0], label="field")
        self.table: Axes = fig.add_subplot(grid[0, 1], label="table")
        self.robots: dict[int, RobotArtists] = {}
        self.silent: set[int] = set()
        self._seen: dict[int, tuple[int, float]] = {}  # id -> (count, when it last changed)
        draw_field(self.field)
        legend_color = "#e8e8e8"
        self.field.legend(
            handles=[
                Line2D([], [], color=legend_color, linewidth=2.0, label="estimate"),
                Line2D([], [], color=legend_color, linestyle="--", label="truth (simulation)"),
                Line2D([], [], color=legend_color, linestyle=":", label="reference"),
                Line2D([], [], color=SILENT_COLOR, linewidth=2.0, label="silent robot"),
            ],
            bbox_to_anchor=(0.5, -0.06),
            ncol=4,
            **LEGEND_STYLE,
        )
        apply_limits(self.field, full_field_limits())
        self.table.axis("off")
        self.header = self.table.text(
            ROW_X,
            1.0 - 0.5 * ROW_STEP,
            _HEADER,
            transform=self.table.transAxes,
            va="center",
            ha="left",
            family="monospace",
            fontsize=8,
            fontweight="bold",
        )
        self.waiting = self.table.text(
            ROW_X,
            1.0 - 1.5 * ROW_STEP,
            "waiting for telemetry ...",
            transform=self.table.transAxes,
            va="center",
            ha="left",
            family="monospace",
            fontsize=8,
        )

    def toggle_full_field(self) -> None:
        """Switch between fitting the team's trails and showing the whole field."""
        self.full_field = not self.full_field

    def _artists(self, robot_id: int) -> RobotArtists:
        """Robot ``robot_id``'s artists, made the first time it is seen."""
        found = self.robots.get(robot_id)
        if found is not None:
            return found
        ax, c = self.field, robot_color(robot_id)
        (reference_trail,) = ax.plot([], [], ":", color=c, linewidth=1.3, alpha=0.5, zorder=3)
        (truth_trail,) = ax.plot([], [], "--", color=c, linewidth=0.9, zorder=4)
        (estimate_trail,) = ax.plot([], [], "-", color=c, linewidth=2.0, zorder=5)
        estimate = robot_patch(0.0, 0.0, 0.0, c, zorder=7)
        truth = robot_patch(0.0, 0.0, 0.0, c, filled=False, zorder=7.5)
        truth.set_linewidth(1.3)
        truth.set_linestyle((0, (2.0, 1.0)))
        ellipse = covariance_patch(0.0, 0.0, 0.0, 0.0, 0.0, c)
        for patch in (estimate, truth, ellipse):
            ax.add_patch(patch)
        label = ax.annotate(
            str(robot_id),
            (0.0, 0.0),
            xytext=(8.0, 8.0),
            textcoords="offset points",
            fontsize=8,
            fontweight="bold",
            color=_ink(c),
            zorder=10,
            bbox={
                "boxstyle": "round,pad=0.2",
                "facecolor": c,
                "edgecolor": "black",
                "linewidth": 0.6,
            },
        )
        swatch = Rectangle(
            (0.0, 0.0),
            0.02,
            0.6 * ROW_STEP,
            transform=self.table.transAxes,
            facecolor=c,
            edgecolor="black",
            linewidth=0.5,
            clip_on=False,
        )
        self.table.add_patch(swatch)
        row = self.table.text(
            0.0,
            0.0,
            "",
            transform=self.table.transAxes,
            va="center",
            ha="left",
            family="monospace",
            fontsize=8,
        )
        artists = RobotArtists(
            robot_id,
            c,
            estimate,
            ellipse,
            estimate_trail,
            truth,
            truth_trail,
            reference_trail,
            label,
            swatch,
            row,
        )
        for artist in (*artists.field_artists(), swatch, row):
            artist.set_visible(False)
        self.robots[robot_id] = artists
        return artists

    def _observe_silence(self, histories: Mapping[int, TelemetryHistory], now_s: float) -> set[int]:
        """Robots whose history's count has not changed for :data:`SILENT_S` of our clock."""
        for rid, history in histories.items():
            seen = self._seen.get(rid)
            if seen is None or seen[0] != history.count:
                self._seen[rid] = (history.count, now_s)
        return {
            rid
            for rid in histories
            if histories[rid].latest is not None and now_s - self._seen[rid][1] > SILENT_S
        }

    def update(
        self,
        histories: Mapping[int, TelemetryHistory],
        silent: Collection[int] | None = None,
        now_s: float | None = None,
    ) -> None:
        """Redraw every robot of ``histories`` (robots no longer in it are hidden).

        ``silent``: the robots to draw as silent; None: those whose history got no new
        Telemetry for :data:`SILENT_S` of ``now_s`` (default ``time.monotonic()``) since
        this view first saw them, i.e. in a window polled over time.
        """
        if silent is None:
            now = time.monotonic() if now_s is None else now_s
            silent = self._observe_silence(histories, now)
        self.silent = set(silent) & set(histories)
        for rid in list(self.robots):
            if rid not in histories:
                for artist in (*self.robots[rid].field_artists(), *self._table_artists(rid)):
                    artist.set_visible(False)
        xs: list[float] = []
        ys: list[float] = []
        for slot, rid in enumerate(sorted(histories)):
            artists = self._artists(rid)
            y = 1.0 - (slot + 1.5) * ROW_STEP
            artists.swatch.set_xy((0.0, y - 0.3 * ROW_STEP))
            artists.row.set_position((ROW_X, y))
            artists.swatch.set_visible(True)
            artists.row.set_visible(True)
            points = self._update_robot(artists, histories[rid], rid in self.silent)
            xs.extend(points[0])
            ys.extend(points[1])
        self.waiting.set_visible(not histories)
        fitted = fit_limits(xs, ys, margin_m=MARGIN_M)
        apply_limits(self.field, full_field_limits() if self.full_field else fitted)

    def _table_artists(self, robot_id: int) -> tuple[Rectangle, Text]:
        artists = self.robots[robot_id]
        return artists.swatch, artists.row

    def _update_robot(
        self, artists: RobotArtists, history: TelemetryHistory, silent: bool
    ) -> tuple[list[float], list[float]]:
        """Draw one robot and its table row; returns its trails' points (for the limits)."""
        rid = artists.robot_id
        color = SILENT_COLOR if silent else artists.color
        artists.paint(color)
        artists.row.set_color(SILENT_COLOR if silent else "black")
        tel = history.latest
        if tel is None:
            for artist in artists.field_artists():
                artist.set_visible(False)
            artists.row.set_text(f"{rid:>3}  no telemetry yet")
            return [], []
        est = np.asarray(history.estimate, dtype=float).reshape(-1, 4)
        ref = np.asarray(history.reference, dtype=float).reshape(-1, 4)
        truth = np.asarray(history.truth, dtype=float).reshape(-1, 4)
        artists.estimate_trail.set_data(est[:, 1], est[:, 2])
        artists.reference_trail.set_data(ref[:, 1], ref[:, 2])
        artists.truth_trail.set_data(truth[:, 1], truth[:, 2])
        pose = tel.pose
        x, y, h = pose.x_m, pose.y_m, pose.heading_rad
        artists.estimate.set_xy(robot_triangle(x, y, h))
        width, height, angle = covariance_ellipse(*tel.covariance[0:2], tel.covariance[3])
        artists.ellipse.set_center((x, y))
        artists.ellipse.set_width(width)
        artists.ellipse.set_height(height)
        artists.ellipse.set_angle(angle)
        artists.label.xy = (x, y)
        true_pose = tel.true_pose
        if true_pose is not None:
            artists.truth.set_xy(
                robot_triangle(true_pose.x_m, true_pose.y_m, true_pose.heading_rad)
            )
        for artist in artists.field_artists():
            artist.set_visible(True)
        artists.truth.set_visible(true_pose is not None)
        artists.row.set_text(_row(rid, tel, silent))
        xs = [*est[:, 1], *truth[:, 1], *ref[:, 1], x]
        ys = [*est[:, 2], *truth[:, 2], *ref[:, 2], y]
        return xs, ys


def _row(robot_id: int, tel: protocol.Telemetry, silent: bool) -> str:
    """One robot's table row (columns as in the header)."""
    err = "-"
    if tel.true_pose is not None:
        t, p = tel.true_pose, tel.pose
        err = f"{1000.0 * math.hypot(p.x_m - t.x_m, p.y_m - t.y_m):.1f}"
    p99 = missed = "-"
    if tel.loop is not None:
        p99, missed = f"{tel.loop.jitter_p99_us:.0f}", str(tel.loop.overruns)
    faults = "; ".join(tel.faults) if tel.faults else "none"
    if len(faults) > FAULT_CHARS:
        faults = faults[: FAULT_CHARS - 1] + "…"
    note = f"(silent) {faults}" if silent else faults
    loc = "yes" if tel.localised else "no"
    return (
        f"{robot_id:>3}  {tel.mode:<10} {loc:<3} {tel.v_mps:>+6.2f} {err:>7} {p99:>7} "
        f"{missed:>6}  {note}"
    )


def render_team_snapshot(
    histories: Mapping[int, TelemetryHistory],
    path: str | Path,
    *,
    full_field: bool = False,
    title: str | None = None,
    silent: Collection[int] | None = None,
) -> Path:
    """The team view of ``histories`` (robot id -> trails) as a PNG at ``path`` (Agg).

    ``full_field``: the whole field instead of the team's trails. ``title``: the figure's
    (default: the number of robots). ``silent``: robots to draw as silent; None: by
    :func:`silent_by_stamp` (robots on one clock, a simulation). Returns the path written.
    """
    fig = snapshot_figure(TEAM_SIZE_IN)
    view = TeamView(fig, full_field=full_field)
    fig.suptitle(title or f"racbot team: {len(histories)} robots", fontsize=10)
    fig.canvas.draw()  # lay out first, so the field limits fit the final box
    view.update(histories, silent=silent_by_stamp(histories) if silent is None else silent)
    return save_snapshot(fig, path)


def run_team_window(
    poll: Callable[[], Mapping[int, TelemetryHistory]],
    title: str = "racbot team",
    *,
    full_field: bool = False,
) -> int:
    """Show the team window until it is closed (0) or Ctrl-C (130).

    ``poll()`` runs on the GUI's thread every refresh and returns the current histories
    (robot id -> trails; the same mapping, updated, is fine); robots whose history stops
    growing turn silent after :data:`SILENT_S`. Keys: ``a`` whole field / fit the team,
    ``e`` erase every robot's trails. Call :func:`gui_unavailable` first.
    """
    fig = window_figure(title, TEAM_SIZE_IN)
    view = TeamView(fig, full_field=full_field)
    latest: dict[str, Mapping[int, TelemetryHistory]] = {"histories": {}}

    def refresh() -> None:
        latest["histories"] = poll()
        view.update(latest["histories"])

    def erase() -> None:
        for history in latest["histories"].values():
            history.clear()

    return poll_window(fig, refresh, {"a": view.toggle_full_field, "e": erase})
