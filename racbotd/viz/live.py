"""The live view (the paper's Fig. 6 tool): the field and the robot as Telemetry shows it.

:class:`LiveView` owns the artists of one figure and redraws them from a
:class:`~racbotd.viz.history.TelemetryHistory`; the same view is shown in a window
(:func:`run_window`, pyplot with a GUI backend, polled by a 10 Hz timer) and saved headless
(:func:`render_snapshot`, a bare Agg figure).

Layout: the field on the left (estimate: yellow triangle with its 95 % covariance ellipse
and heading wedge, its path; reference path orange dashed; virtual points cyan; camera
observations magenta, newest as a cross; true pose and path black, simulation only; the
commanded velocity as an arrow, 1 s of travel long); on the right a status block (mode,
estimator, twist, m and I, PWM, loop, links, faults), x and y against the reference and the
tracking errors over the last :data:`WINDOW_S` seconds.
"""

from __future__ import annotations

import math
import os
import signal
import sys
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import FancyArrowPatch

import protocol
from racbotd.viz.feed import TelemetryFeed
from racbotd.viz.field import (
    LEGEND_STYLE,
    apply_limits,
    covariance_patch,
    draw_field,
    fit_limits,
    full_field_limits,
    heading_wedge,
    robot_patch,
    robot_triangle,
)
from racbotd.viz.figures import (
    ESTIMATE_COLOR,
    REFERENCE_COLOR,
    TRUTH_COLOR,
    VIRTUAL_COLOR,
    VISION_COLOR,
    X_COLOR,
    Y_COLOR,
)
from racbotd.viz.history import TelemetryHistory

__all__ = [
    "ARROW_S",
    "REFRESH_MS",
    "WINDOW_S",
    "LiveView",
    "gui_unavailable",
    "poll_window",
    "render_snapshot",
    "run_window",
    "save_snapshot",
    "snapshot_figure",
    "window_figure",
]

WINDOW_S = 30.0
"""Time span of the live time panels [s]."""
REFRESH_MS = 100
"""The window polls the feed and redraws this often (the default telemetry rate)."""
ARROW_S = 1.0
"""The velocity arrow is the distance covered in this time at the commanded speed [s]."""
ARROW_COLOR = "#e00000"
LIVE_SIZE_IN = (15.0, 8.5)
NON_GUI_BACKENDS = frozenset({"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"})


def gui_unavailable() -> str | None:
    """Why no window can open here (no display, no GUI backend), or None when one can."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return "no display ($DISPLAY and $WAYLAND_DISPLAY are not set)"
    import matplotlib

    backend = matplotlib.get_backend()  # resolves the automatic choice
    if backend.lower() in NON_GUI_BACKENDS or backend.startswith("module://matplotlib_inline"):
        return (
            f"matplotlib has no GUI backend here (it chose {backend!r}: install tkinter or "
            "PyQt, or set MPLBACKEND)"
        )
    return None


class LiveView:
    """The artists of the live figure; :meth:`update` redraws them from a history."""

    def __init__(self, fig: Figure, full_field: bool = False) -> None:
        self.fig = fig
        self.full_field = full_field
        grid = fig.add_gridspec(3, 2, width_ratios=(1.7, 1.0), height_ratios=(1.1, 1.0, 1.0))
        self.field: Axes = fig.add_subplot(grid[:, 0], label="field")
        self.status: Axes = fig.add_subplot(grid[0, 1], label="status")
        self.position: Axes = fig.add_subplot(grid[1, 1], label="position")
        self.tracking: Axes = fig.add_subplot(grid[2, 1], label="tracking")
        self._build_field()
        self._build_panels()

    # --- construction ------------------------------------------------------------------------
    def _build_field(self) -> None:
        ax = self.field
        draw_field(ax)
        (self.truth_trail,) = ax.plot([], [], color=TRUTH_COLOR, linewidth=1.0, label="truth")
        (self.reference_trail,) = ax.plot(
            [], [], "--", color=REFERENCE_COLOR, linewidth=1.5, label="reference", zorder=3
        )
        (self.vision_points,) = ax.plot(
            [], [], ".", color=VISION_COLOR, markersize=4, label="vision", zorder=4
        )
        (self.estimate_trail,) = ax.plot(
            [], [], color=ESTIMATE_COLOR, linewidth=2.2, label="estimate", zorder=5
        )
        (self.virtual_points,) = ax.plot(
            [],
            [],
            "o",
            color=VIRTUAL_COLOR,
            markersize=4,
            markeredgecolor="black",
            markeredgewidth=0.4,
            label="virtual points",
            zorder=6,
        )
        (self.vision_newest,) = ax.plot(
            [], [], "x", color=VISION_COLOR, markersize=10, markeredgewidth=2.0, zorder=8
        )
        self.ellipse = covariance_patch(0.0, 0.0, 0.0, 0.0, 0.0, ESTIMATE_COLOR)
        self.wedge = heading_wedge(0.0, 0.0, 0.0, 0.0, ESTIMATE_COLOR)
        self.robot = robot_patch(0.0, 0.0, 0.0, ESTIMATE_COLOR, zorder=7)
        self.true_robot = robot_patch(0.0, 0.0, 0.0, TRUTH_COLOR, filled=False, zorder=7.5)
        self.arrow = FancyArrowPatch(
            (0.0, 0.0),
            (0.0, 0.0),
            arrowstyle="-|>",
            mutation_scale=14,
            color=ARROW_COLOR,
            linewidth=1.8,
            zorder=9,
            label="commanded velocity",
        )
        for patch in (self.ellipse, self.wedge, self.robot, self.true_robot, self.arrow):
            patch.set_visible(False)
            ax.add_patch(patch)
        ax.legend(
            handles=[
                self.estimate_trail,
                self.reference_trail,
                self.virtual_points,
                self.vision_points,
                self.truth_trail,
                Line2D([], [], color=ARROW_COLOR, marker=">", label="commanded velocity"),
            ],
            bbox_to_anchor=(0.5, -0.06),
            ncol=3,
            **LEGEND_STYLE,
        )
        self._limits = full_field_limits()
        apply_limits(ax, self._limits)

    def _build_panels(self) -> None:
        st = self.status
        st.axis("off")
        self.status_text = st.text(
            0.0,
            1.0,
            "waiting for telemetry ...",
            transform=st.transAxes,
            va="top",
            ha="left",
            family="monospace",
            fontsize=8.5,
        )
        ax = self.position
        (self.x_line,) = ax.plot([], [], color=X_COLOR, label="x")
        (self.y_line,) = ax.plot([], [], color=Y_COLOR, label="y")
        (self.x_ref,) = ax.plot([], [], "--", color=X_COLOR, linewidth=0.9, label="x ref")
        (self.y_ref,) = ax.plot([], [], "--", color=Y_COLOR, linewidth=0.9, label="y ref")
        ax.set_ylabel("position [m]")
        ax.legend(fontsize=7, loc="upper left", ncol=4)
        ax = self.tracking
        (self.xe_line,) = ax.plot([], [], color=X_COLOR, label="x_e [m]")
        (self.ye_line,) = ax.plot([], [], color=Y_COLOR, label="y_e [m]")
        (self.he_line,) = ax.plot([], [], color="tab:green", label="h_e [rad]")
        ax.set_ylabel("tracking error")
        ax.set_xlabel("t [s]")
        ax.legend(fontsize=7, loc="upper left", ncol=3)
        for ax in (self.position, self.tracking):
            ax.grid(True, alpha=0.3)

    # --- updates -------------------------------------------------------------------------------
    def toggle_full_field(self) -> None:
        """Switch between following the robot and showing the whole field."""
        self.full_field = not self.full_field

    def update(self, history: TelemetryHistory, connection: str | None = None) -> None:
        """Redraw every artist from ``history``; ``connection`` is shown when not ``up``."""
        tel = history.latest
        if tel is None:
            self.status_text.set_text(
                "waiting for telemetry ..." + (f"\n{connection}" if connection else "")
            )
            return
        est = np.asarray(history.estimate, dtype=float).reshape(-1, 4)
        ref = np.asarray(history.reference, dtype=float).reshape(-1, 4)
        truth = np.asarray(history.truth, dtype=float).reshape(-1, 4)
        vision = np.asarray(history.vision, dtype=float).reshape(-1, 4)
        track = np.asarray(history.tracking, dtype=float).reshape(-1, 4)
        self.estimate_trail.set_data(est[:, 1], est[:, 2])
        self.reference_trail.set_data(ref[:, 1], ref[:, 2])
        self.truth_trail.set_data(truth[:, 1], truth[:, 2])
        self.vision_points.set_data(vision[:, 1], vision[:, 2])
        virtual = tel.virtual_points or []
        self.virtual_points.set_data([p.x_m for p in virtual], [p.y_m for p in virtual])
        self._update_robot(tel)
        self._update_time_panels(est, ref, track)
        self.status_text.set_text(_status_lines(tel, history, connection))
        if self.full_field:
            limits = full_field_limits()
        else:
            xs = [*est[:, 1], *truth[:, 1], *vision[-50:, 1], *(p.x_m for p in virtual)]
            ys = [*est[:, 2], *truth[:, 2], *vision[-50:, 2], *(p.y_m for p in virtual)]
            limits = fit_limits(xs, ys, margin_m=0.4)
        apply_limits(self.field, limits)

    def _update_robot(self, tel: protocol.Telemetry) -> None:
        pose = tel.pose
        x, y, h = pose.x_m, pose.y_m, pose.heading_rad
        self.robot.set_xy(robot_triangle(x, y, h))
        self.robot.set_visible(True)
        xx, xy, _xh, yy, _yh, hh = tel.covariance
        fresh = covariance_patch(x, y, xx, xy, yy, ESTIMATE_COLOR)
        self.ellipse.set_center((x, y))
        self.ellipse.set_width(fresh.width)
        self.ellipse.set_height(fresh.height)
        self.ellipse.set_angle(fresh.angle)
        self.ellipse.set_visible(True)
        wedge = heading_wedge(x, y, h, hh, ESTIMATE_COLOR)
        self.wedge.set_center((x, y))
        self.wedge.set_theta1(wedge.theta1)
        self.wedge.set_theta2(wedge.theta2)
        self.wedge.set_visible(True)
        v = tel.v_d_mps if tel.v_d_mps is not None else tel.v_mps
        if abs(v) > 1e-3:
            tip = (x + v * ARROW_S * math.cos(h), y + v * ARROW_S * math.sin(h))
            self.arrow.set_positions((x, y), tip)
            self.arrow.set_visible(True)
        else:
            self.arrow.set_visible(False)
        vision = tel.vision_pose
        if vision is not None:
            self.vision_newest.set_data([vision.x_m], [vision.y_m])
        true_pose = tel.true_pose
        if true_pose is not None:
            self.true_robot.set_xy(
                robot_triangle(true_pose.x_m, true_pose.y_m, true_pose.heading_rad)
            )
            self.true_robot.set_visible(True)

    def _update_time_panels(self, est: np.ndarray, ref: np.ndarray, track: np.ndarray) -> None:
        if not len(est):
            return
        t_end = est[-1, 0]
        keep = est[:, 0] >= t_end - WINDOW_S
        self.x_line.set_data(est[keep, 0], est[keep, 1])
        self.y_line.set_data(est[keep, 0], est[keep, 2])
        keep_r = ref[:, 0] >= t_end - WINDOW_S
        self.x_ref.set_data(ref[keep_r, 0], ref[keep_r, 1])
        self.y_ref.set_data(ref[keep_r, 0], ref[keep_r, 2])
        keep_t = track[:, 0] >= t_end - WINDOW_S
        self.xe_line.set_data(track[keep_t, 0], track[keep_t, 1])
        self.ye_line.set_data(track[keep_t, 0], track[keep_t, 2])
        self.he_line.set_data(track[keep_t, 0], track[keep_t, 3])
        t0 = max(t_end - WINDOW_S, 0.0)
        for ax in (self.position, self.tracking):
            ax.relim()
            ax.autoscale_view()
            ax.set_xlim(t0, max(t_end, t0 + 1.0))


def _fmt(value: float | None, unit: str, spec: str = ".3f") -> str:
    return "-" if value is None else f"{value:{spec}} {unit}"


def _status_lines(
    tel: protocol.Telemetry, history: TelemetryHistory, connection: str | None
) -> str:
    """The status block: what an operator checks at a glance."""
    p = tel.pose
    sx, sy = math.sqrt(max(tel.covariance[0], 0.0)), math.sqrt(max(tel.covariance[3], 0.0))
    lines = [
        f"mode       {tel.mode}   estimator {tel.estimator or '-'}   localised {tel.localised}",
        f"pose       x {p.x_m:+.3f}  y {p.y_m:+.3f} m  h {p.heading_rad:+.3f} rad",
        f"std        x {1000 * sx:.1f}  y {1000 * sy:.1f} mm   vision age "
        + _fmt(tel.vision_age_s, "s", ".2f"),
        f"measured   v {tel.v_mps:+.3f} m/s  w {tel.w_radps:+.3f} rad/s",
        f"commanded  v {_fmt(tel.v_d_mps, 'm/s', '+.3f')}  "
        f"w {_fmt(tel.w_d_radps, 'rad/s', '+.3f')}",
        f"adaptive   m {tel.mass_kg:.3f} kg  I {tel.inertia_kgm2:.5f} kg m^2",
        f"PWM        left {tel.pwm[0]:+6d}  right {tel.pwm[1]:+6d}",
    ]
    if tel.true_pose is not None:
        t = tel.true_pose
        err = math.hypot(p.x_m - t.x_m, p.y_m - t.y_m)
        lines.append(
            f"truth      x {t.x_m:+.3f}  y {t.y_m:+.3f} m  (estimate off {1000 * err:.1f} mm)"
        )
    if tel.loop is not None:
        lp = tel.loop
        lines.append(
            f"loop       {lp.rate_hz:.0f} Hz  overruns {lp.overruns}  jitter p99 "
            f"{lp.jitter_p99_us:.0f} us"
        )
    if tel.links:
        lines.append("links      " + "  ".join(f"{k} {v}" for k, v in sorted(tel.links.items())))
    lines.append("faults     " + ("; ".join(tel.faults)[:120] if tel.faults else "none"))
    lines.append(f"telemetry  {history.count} messages")
    if connection and connection != "up":
        lines.append(f"CONNECTION {connection}")
    return "\n".join(lines)


# --- the two front ends -----------------------------------------------------------------------


def snapshot_figure(size_in: tuple[float, float] = LIVE_SIZE_IN) -> Figure:
    """A bare Agg figure (no pyplot, no GUI) for a headless snapshot."""
    fig = Figure(figsize=size_in, dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_snapshot(fig: Figure, path: str | Path) -> Path:
    """Save ``fig`` as a PNG at ``path`` (its folder created); returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    return out


def render_snapshot(
    telemetry: list[protocol.Telemetry], path: str | Path, title: str, full_field: bool = False
) -> Path:
    """The live view after ``telemetry`` (oldest first) as a PNG at ``path`` (Agg)."""
    history = TelemetryHistory()
    for message in telemetry:
        history.add(message)
    fig = snapshot_figure()
    view = LiveView(fig, full_field=full_field)
    fig.suptitle(title, fontsize=10)
    fig.canvas.draw()  # lay out first, so the field limits fit the final box
    view.update(history)
    return save_snapshot(fig, path)


def window_figure(title: str, size_in: tuple[float, float] = LIVE_SIZE_IN) -> Figure:
    """A pyplot figure for a window titled ``title`` (the GUI backend's)."""
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=size_in, layout="constrained")
    fig.canvas.manager.set_window_title(title)  # type: ignore[union-attr]
    fig.suptitle(title, fontsize=10)
    return fig


def poll_window(
    fig: Figure, refresh: Callable[[], None], keys: Mapping[str, Callable[[], None]]
) -> int:
    """Show ``fig`` and call ``refresh`` (then redraw) every :data:`REFRESH_MS` until the
    window is closed (0) or Ctrl-C (130); a key in ``keys`` runs its action, then refreshes.

    Ctrl-C: a GUI toolkit's main loop swallows a KeyboardInterrupt raised in its callbacks
    (Tk prints it and goes on), so SIGINT only sets a flag here and the next refresh closes
    the window.
    """
    import matplotlib.pyplot as plt

    interrupted = False

    def on_sigint(_signum: int, _frame: object) -> None:
        nonlocal interrupted
        interrupted = True

    def tick() -> None:
        if interrupted:
            plt.close(fig)
            return
        refresh()
        fig.canvas.draw_idle()

    def on_key(event: object) -> None:
        action = keys.get(getattr(event, "key", None) or "")
        if action is not None:
            action()
        tick()

    timer = fig.canvas.new_timer(interval=REFRESH_MS)
    timer.add_callback(tick)
    fig.canvas.mpl_connect("key_press_event", on_key)
    fig.canvas.mpl_connect("close_event", lambda _event: timer.stop())
    previous = signal.signal(signal.SIGINT, on_sigint)
    timer.start()
    try:
        plt.show()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        signal.signal(signal.SIGINT, previous)
        timer.stop()
        plt.close("all")
    return 130 if interrupted else 0


def run_window(feed: TelemetryFeed, title: str, full_field: bool = False) -> int:
    """Show the live window until it is closed (0) or Ctrl-C (130); ``feed`` is running.

    Keys (besides matplotlib's own): ``a`` whole field / follow the robot, ``e`` erase the
    trails (see :func:`poll_window` for Ctrl-C).
    """
    history = TelemetryHistory()
    fig = window_figure(title)
    view = LiveView(fig, full_field=full_field)

    def refresh() -> None:
        for message in feed.drain():
            history.add(message)
        view.update(history, feed.state)

    return poll_window(fig, refresh, {"a": view.toggle_full_field, "e": history.clear})
