"""``racbot-sim scenario`` and ``racbot-sim report`` as a user runs them, plus the helpers the
metrics rest on (goals, settle time, JSON conversion)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from sim.scenarios_lib import SCENARIO_NAMES, SCENARIOS
from sim.scenarios_lib.registry import json_metrics
from sim.scenarios_lib.report import write_report
from sim.scenarios_lib.types import Goal, settle_time_s

TIMEOUT_S = 120.0
SETPOINT_KEYS = {
    "time_to_pose_ratio",
    "final_error_m",
    "final_error_cable_m",
    "final_heading_error_cable_rad",
    "settle_time_s",
}


def _sim(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )


def _ink_fraction(path) -> float:
    """Fraction of pixels that differ from the figure's background (its corner pixel)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    pixels = mpimg.imread(path)[..., :3]
    background = pixels[0, 0]
    return float(np.mean(np.any(np.abs(pixels - background) > 0.05, axis=-1)))


def test_registry_matches_the_issue_names():
    assert tuple(SCENARIOS) == SCENARIO_NAMES
    assert set(SCENARIO_NAMES) >= {
        "filter-test",
        "setpoint",
        "setvelocity-disturbed",
        "setvelocity-sequence",
        "model-error",
        "gain-tradeoff",
    }
    fixed = {
        "filter-test": {"estimate_rms_m", "vision_rms_m"},
        "setpoint": SETPOINT_KEYS,
        "setvelocity-disturbed": {
            "recovered",
            "max_lateral_deviation_m",
            "heading_rms_after_recovery_rad",
            "estimate_error_max_m",
        },
        "setvelocity-sequence": {"heading_settle_time_s", "speed_error_rms_mps"},
        "model-error": {
            "tracking_rms_adaptive_m",
            "tracking_rms_fixed_m",
            "mass_error_light",
            "mass_error_heavy",
            "inertia_error_light",
            "inertia_error_heavy",
        },
        "calibration": {
            "wheel_radius_left_error",
            "wheel_radius_right_error",
            "wheelbase_error",
            "mass_error",
            "inertia_error",
        },
    }
    for name, keys in fixed.items():
        assert keys <= {m.key for m in SCENARIOS[name].metrics}, name


@pytest.mark.slow
def test_scenario_json_is_one_object_with_the_fixed_keys(scenario_run):
    # setvelocity-disturbed: a cheap scenario whose seed 2 the metric tests run anyway.
    result = _sim("scenario", "setvelocity-disturbed", "--seed", "2", "--json")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert len(lines) == 1
    payload = json.loads(lines[0])
    assert payload["scenario"] == "setvelocity-disturbed" and payload["seed"] == 2
    assert payload.keys() >= {m.key for m in SCENARIOS["setvelocity-disturbed"].metrics}
    # Deterministic: the process computes what the library computes for the same seed.
    expected = json_metrics(scenario_run("setvelocity-disturbed", 2).metrics)
    assert {k: payload[k] for k in expected} == expected


@pytest.mark.slow
def test_scenario_out_writes_figures_that_are_not_blank(tmp_path):
    result = _sim("scenario", "setvelocity-disturbed", "--out", str(tmp_path), "--json")
    assert result.returncode == 0, result.stderr
    payload = json.loads(result.stdout)
    pngs = sorted(tmp_path.glob("*.png"))
    assert [str(p) for p in pngs] == sorted(payload["figures"]) and pngs
    for png in pngs:
        assert png.stat().st_size > 10_000
        assert _ink_fraction(png) > 0.02  # axes, curves and text: not an empty canvas


@pytest.mark.slow
def test_scenario_text_output_lists_metrics():
    result = _sim("scenario", "filter-test")
    assert result.returncode == 0, result.stderr
    assert "estimate_rms_m" in result.stdout and "vision_rms_m" in result.stdout


def test_unknown_scenario_is_a_one_line_error_with_status_2():
    result = _sim("scenario", "no-such-scenario", "--json")
    assert result.returncode == 2
    assert result.stdout == ""
    assert len(result.stderr.strip().splitlines()) == 1
    assert "no-such-scenario" in result.stderr


@pytest.mark.slow
def test_report_has_tables_next_to_the_paper_and_links_existing_figures(tmp_path):
    path = write_report(tmp_path, seeds=(1, 2), names=("setvelocity-disturbed",))
    text = path.read_text()
    assert "| metric | unit | mean | worst | goal | met | paper |" in text
    assert "`recovered` | bool | 2/2 yes | yes | == True | yes |" in text
    assert "All goals met on every seed: yes" in text
    links = [line[line.index("(") + 1 : -1] for line in text.splitlines() if line.startswith("![")]
    assert links and all((tmp_path / link).stat().st_size > 0 for link in links)


def test_goal_settle_time_and_json_helpers():
    assert Goal("<", 1.0).holds(0.5) and not Goal("<", 1.0).holds(1.0)
    assert not Goal("<", 1.0).holds(math.nan) and Goal("==", True).holds(True)
    t = np.arange(10) * 0.1
    err = np.array([5, 4, 3, 0.5, 2, 0.5, 0.4, 0.3, 0.2, 0.1])
    assert settle_time_s(t, err, 1.0, 0.0) == pytest.approx(0.5)  # after the re-entry
    assert math.isnan(settle_time_s(t, err[::-1], 1.0, 0.0))  # outside at the end
    assert json_metrics({"a": math.nan, "b": np.float64(1.5), "c": True}) == {
        "a": None,
        "b": 1.5,
        "c": True,
    }
