"""`racbotd check-config`: effective configuration, or every error with its path; exit 2."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import pytest

from racbotd.config import RacbotdConfig
from racbotd.config_file import ConfigError, load_config

TIMEOUT_S = 60.0


def check_config(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "racbotd.cli", "check-config", *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )


def test_default_is_printed_as_a_valid_config_file_that_reads_back_identically(tmp_path):
    result = check_config()
    assert result.returncode == 0, result.stderr
    written = tmp_path / "effective.toml"
    written.write_text(result.stdout, encoding="utf-8")
    assert load_config(written) == RacbotdConfig()
    assert tomllib.loads(result.stdout)["control"]["motor"]["current_per_torque_a_per_nm"] == 48.7


def test_a_partial_file_overrides_only_what_it_names(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text("[control.geometry]\nwheel_radius_m = 0.025\n", encoding="utf-8")
    config = load_config(path)
    assert config.control.geometry.wheel_radius_m == 0.025
    assert config.control.geometry.wheelbase_m == RacbotdConfig().control.geometry.wheelbase_m
    result = check_config(str(path))
    assert result.returncode == 0 and "wheel_radius_m = 0.025" in result.stdout


def test_every_error_is_listed_with_its_field_path_and_exit_status_2(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(
        '[protocol]\nmax_frame_bytes = "big"\n'
        "[control.motor]\nmax_current_a = -1\nmax_curent_a = 0.4\n"
        "[control.kinematic]\nk_x_per_s = nan\n",
        encoding="utf-8",
    )
    result = check_config(str(path))
    assert result.returncode == 2 and result.stdout == ""
    for needle in (
        "4 configuration error(s)",
        "protocol.max_frame_bytes",
        "control.motor.max_current_a: Input should be greater than 0",
        "control.motor.max_curent_a: unknown key",
        "control.kinematic.k_x_per_s",
    ):
        assert needle in result.stderr


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (None, "(file): No such file or directory"),
        ("x = [", "(syntax)"),
        ("[control.adaptive]\nmass_min_kg = 2.0\n", "dynamics.mass_kg must lie strictly inside"),
        ("[control.point]\narrive_radius_m = 0.05\n", "leave_radius_m must exceed"),
        ("[control.motor]\npwm_full_scale_count = 1000.0\n", "control.motor.pwm_full_scale_count"),
    ],
)
def test_unusable_files_raise_a_config_error_naming_the_problem(tmp_path, content, needle):
    path = tmp_path / "c.toml"
    if content is not None:
        path.write_text(content, encoding="utf-8")
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert needle in str(caught.value) and str(path) in str(caught.value)


def test_codec_limits_follow_the_protocol_section(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[protocol]\nmax_waypoints = 16\n", encoding="utf-8")
    limits = load_config(path).protocol.codec_limits()
    assert limits.max_waypoints == 16 and limits.max_frame_bytes == 65536
