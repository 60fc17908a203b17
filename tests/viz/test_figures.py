"""``racbotctl viz --png FILE RECORDING``: the overview figure shows the trajectory itself.

The recording is a synthetic circle written in the documented file format; the check reads
the PNG back and finds the estimate's colour where the circle must be, all the way round.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.colors import to_rgb

import racbotd.ctl
from racbotd.flight.format import load_recording
from racbotd.viz.figures import ESTIMATE_COLOR, FIGURE_DPI, FIGURE_SIZE_IN, overview_figure
from racbotd.viz.series import (
    RunSeries,
    VizError,
    covariance_ellipse,
    from_named_series,
    from_recording,
    unwrap_like,
)
from tests.viz._synthetic import (
    CIRCLE_CENTRE_M,
    CIRCLE_RADIUS_M,
    write_circle_recording,
    write_empty_recording,
)


def _ctl_viz(argv: list[str]) -> int:
    """``racbotctl viz ARGV`` in this process (racbotctl's own parser and dispatch)."""
    return racbotd.ctl.main(["viz", *argv])


def _colour_pixels_in_field(png: Path, series: RunSeries, colour: str, tol: float = 0.12):
    """Data coordinates [m] of the pixels of ``colour`` inside the field panel of the PNG."""
    fig = overview_figure(series, require_path=True)
    fig.canvas.draw()  # the same layout savefig computed
    ax = next(a for a in fig.axes if a.get_label() == "field")
    box = ax.get_window_extent()
    image = mpimg.imread(png)[..., :3]
    height, width = image.shape[:2]
    assert (width, height) == tuple(round(v * FIGURE_DPI) for v in FIGURE_SIZE_IN)
    match = np.all(np.abs(image - np.array(to_rgb(colour))) < tol, axis=-1)
    rows, cols = np.nonzero(match)
    disp = np.column_stack([cols + 0.5, height - (rows + 0.5)])
    inside = (
        (disp[:, 0] > box.x0 + 2)
        & (disp[:, 0] < box.x1 - 2)
        & (disp[:, 1] > box.y0 + 2)
        & (disp[:, 1] < box.y1 - 2)
    )
    return ax.transData.inverted().transform(disp[inside]), int(match.sum())


@pytest.mark.slow
def test_png_of_a_circle_recording_shows_the_circle_in_the_field_panel(tmp_path, capsys):
    rec = write_circle_recording(tmp_path / "circle.rec")
    out = tmp_path / "circle.png"
    assert _ctl_viz(["--png", str(out), str(rec)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert out.stat().st_size > 50_000
    points, total = _colour_pixels_in_field(
        out, from_recording(load_recording(str(rec))), ESTIMATE_COLOR
    )
    assert len(points) > 1500, f"only {len(points)} estimate-coloured pixels ({total} in all)"
    cx, cy = CIRCLE_CENTRE_M
    radius = np.hypot(points[:, 0] - cx, points[:, 1] - cy)
    # On the circle (the end-pose triangle adds a little around one point of it).
    assert abs(float(np.median(radius)) - CIRCLE_RADIUS_M) < 0.03
    assert np.mean(np.abs(radius - CIRCLE_RADIUS_M) < 0.12) > 0.95
    # All the way round: every one of 24 sectors holds part of the path.
    angle = np.arctan2(points[:, 1] - cy, points[:, 0] - cx)
    sectors = np.unique(np.floor((angle + math.pi) / (2 * math.pi) * 24).astype(int) % 24)
    assert len(sectors) == 24


def test_empty_recording_is_refused_with_one_line(tmp_path, capsys):
    rec = write_empty_recording(tmp_path / "empty.rec")
    out = tmp_path / "empty.png"
    assert _ctl_viz(["--png", str(out), str(rec)]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "nothing to draw" in err
    assert not out.exists()
    with pytest.raises(VizError):
        overview_figure(from_recording(load_recording(str(rec))), require_path=True)
    # A file with a header only is refused by the recording reader, also in one line.
    rec = write_empty_recording(tmp_path / "header.rec", header_only=True)
    assert _ctl_viz(["--png", str(out), str(rec)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(rec) in err
    assert not out.exists()


@pytest.mark.parametrize(
    ("argv", "status", "words"),
    [
        (["--png", "OUT", "MISSING"], 2, "cannot open"),
        (["RECORDING"], 2, "--png"),
        (["--png", "OUT", "--duration", "-1"], 2, "--duration"),
    ],
)
def test_bad_arguments_are_one_line_errors(tmp_path, capsys, argv, status, words):
    rec = write_circle_recording(tmp_path / "c.rec", duration_s=0.5)
    argv = [
        {
            "OUT": str(tmp_path / "o.png"),
            "MISSING": str(tmp_path / "nope.rec"),
            "RECORDING": str(rec),
        }.get(a, a)
        for a in argv
    ]
    assert _ctl_viz(argv) == status
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and words in err, err


def test_an_unwritable_png_is_a_clear_error(tmp_path, capsys):
    rec = write_circle_recording(tmp_path / "c.rec", duration_s=0.5)
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert _ctl_viz(["--png", str(blocker / "sub" / "o.png"), str(rec)]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_recording_series_masks_the_reference_where_nothing_is_tracked(tmp_path):
    series = from_recording(load_recording(str(write_circle_recording(tmp_path / "c.rec", 1.0))))
    assert series.t_s[0] == 0.0 and np.isfinite(series.ref_x_m).all()
    assert series.truth_t_s is not None and series.vision_t_s is not None
    assert np.nanmax(series.estimate_error_m) < 0.02  # noise 2 mm per axis
    assert series.events == [(0.0, "SetTrajectory")]


def test_named_series_of_a_scenario_feed_the_same_figure():
    t = np.linspace(0.0, 2.0, 201)
    named = {
        "t_s": t,
        "x_m": 0.3 * t,
        "y_m": 0.0 * t,
        "h_rad": 0.0 * t,
        "est_x_m": 0.3 * t + 0.001,
        "est_y_m": 0.0 * t,
        "x_0": -t,
        "y_0": t,
        "m_heavy": 1.5 + 0.0 * t,
        "i_heavy": 0.9 + 0.0 * t,  # the scenarios keep I x 100
        "err_heavy_adaptive": 0.01 + 0.0 * t,
        "ky": np.array([10.0, 20.0]),  # a sweep summary, not a time series
    }
    series = from_named_series(named, "test")
    assert series.truth_x_m is not None and series.x_m is not None and series.has_path
    assert [p.label for p in series.extra_paths] == ["run 0"]
    assert series.extra_curves["inertia"][0].values[0] == pytest.approx(0.009)
    assert {c.label for c in series.extra_curves["mass"]} == {"m estimate heavy"}
    assert "tracking" in series.extra_curves
    fig = overview_figure(series)
    assert {a.get_label() for a in fig.axes} >= {"field", "position", "mass", "inertia"}


def test_covariance_ellipse_and_heading_unwrap():
    width, height, angle = covariance_ellipse(4e-4, 0.0, 1e-4)
    k = -2.0 * math.log(0.05)  # chi-square 2 dof, 95 %
    assert width == pytest.approx(2 * math.sqrt(k * 4e-4))
    assert height == pytest.approx(2 * math.sqrt(k * 1e-4))
    assert angle % 180.0 == pytest.approx(0.0, abs=1e-6)
    _, _, angle = covariance_ellipse(1e-4, 0.0, 4e-4)
    assert angle % 180.0 == pytest.approx(90.0)
    base_t = np.array([0.0, 1.0])
    base_h = np.array([7.0, 7.0])
    assert unwrap_like(base_t, base_h, np.array([0.5]), np.array([0.7]))[0] == pytest.approx(
        0.7 + 2 * math.pi
    )


def test_long_runs_are_decimated_before_drawing():
    t = np.arange(100_000) / 1000.0
    series = RunSeries("long", t_s=t, x_m=np.cos(t), y_m=np.sin(t), h_rad=t)
    small = series.decimated(20_000)
    assert len(small.t_s) <= 20_000 and len(small.x_m) == len(small.t_s)
    assert series.decimated(200_000) is series
