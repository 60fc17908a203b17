"""``racbot-sim scenario NAME --out DIR`` also writes the visualiser's overview figure: the
figure ``racbotctl viz`` draws of a flight recording, from the recording of the scenario's
nominal run, so every panel is filled."""

from __future__ import annotations

import json
import subprocess
import sys

import matplotlib
import pytest

matplotlib.use("Agg")

import matplotlib.image as mpimg
import numpy as np
from matplotlib.colors import to_rgb

import racbotd.viz.figures
from racbotd.flight.format import TICK_FIELDS, TICK_INPUT_FIELDS
from racbotd.viz.figures import ESTIMATE_COLOR, LEFT_COLOR, RIGHT_COLOR, overview_figure
from racbotd.viz.series import PANELS
from sim.scenarios_lib import run_scenario
from sim.scenarios_lib.plots import write_overview

TIMEOUT_S = 180.0
SCENARIO = "setvelocity-disturbed"
"""One of the shortest scenarios (a single 10.5 s run) that has an estimate to draw."""


@pytest.mark.slow
def test_scenario_out_writes_a_non_empty_overview_next_to_its_figures(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "sim.cli", "scenario", SCENARIO, "--out", str(tmp_path), "--json"],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)["figures"]
    overview = tmp_path / f"{SCENARIO}-overview.png"
    assert str(overview) in figures and len(figures) >= 2  # with the scenario's own
    assert sorted(str(p) for p in tmp_path.glob("*.png")) == sorted(figures)
    assert overview.stat().st_size > 50_000
    pixels = mpimg.imread(overview)[..., :3]
    ink = np.mean(np.any(np.abs(pixels - pixels[0, 0]) > 0.05, axis=-1))
    assert ink > 0.1  # the field carpet alone is more than that
    estimate = np.all(np.abs(pixels - np.array(to_rgb(ESTIMATE_COLOR))) < 0.12, axis=-1)
    assert estimate.sum() > 500  # the EKF's path across the field panel
    for colour in (LEFT_COLOR, RIGHT_COLOR):  # wheel speeds and PWM words, left and right
        wheel = np.all(np.abs(pixels - np.array(to_rgb(colour))) < 0.08, axis=-1)
        assert wheel.sum() > 1000, colour


def test_scenario_overview_is_its_recording_with_every_panel_filled(monkeypatch, tmp_path):
    result = run_scenario(SCENARIO, 1)
    recording = result.overview
    assert recording is not None and recording.robot_id == 0
    assert set(recording.ticks) == {"time_s", *TICK_INPUT_FIELDS, *TICK_FIELDS}
    n = recording.tick_count
    assert n == 10_500 and all(len(column) == n for column in recording.ticks.values())
    assert np.count_nonzero(np.diff(recording.ticks["counts_left"])) > n // 2  # the driver's reads
    assert recording.vision and all(v.pose is not None for v in recording.vision)
    truth_hz = (len(recording.truth) - 1) / (recording.truth[-1, 0] - recording.truth[0, 0])
    assert 45.0 < truth_hz < 55.0
    assert [(c.message["type"], c.result) for c in recording.commands] == [("SetVelocity", "ack")]

    drawn = []
    monkeypatch.setattr(
        racbotd.viz.figures, "write_overview_png", lambda series, path: drawn.append(series)
    )
    write_overview(result, tmp_path)
    (series,) = drawn
    for name in (
        "wheel_left_mps",
        "wheel_right_mps",
        "v_mps",
        "pwm_left",
        "pwm_right",
        "x_e_m",
        "y_e_m",
        "h_e_rad",
        "estimate_error_m",
        "mass_kg",
        "inertia_kgm2",
    ):
        values = getattr(series, name)
        assert values is not None and len(values) == n, name
        assert np.isfinite(values).sum() > n // 2, name
    assert np.abs(series.pwm_left).max() > 0 and np.abs(series.wheel_right_mps).max() > 0.2
    figure = overview_figure(series)
    axes = {ax.get_label(): ax for ax in figure.axes}
    for panel in PANELS:
        assert axes[panel].get_lines(), panel
        assert not [t for t in axes[panel].texts if "not in this run" in t.get_text()], panel
