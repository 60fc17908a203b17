"""matplotlib only where drawing happens; no display: one line, exit 1, a hint at --png."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

TIMEOUT_S = 60.0


def _python(code: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
        env=env,
    )


def test_the_daemon_and_racbotctl_never_import_matplotlib():
    result = _python(
        'import racbotd.daemon.service, racbotd.ctl, sys; assert "matplotlib" not in sys.modules'
    )
    assert result.returncode == 0, result.stderr


def test_the_viz_pieces_without_drawing_do_not_import_matplotlib_either():
    code = (
        "import sys, racbotd.viz, racbotd.viz.cli, racbotd.viz.series, racbotd.viz.feed, "
        "racbotd.viz.history, racbotd.daemon.core, racbotd.ctl, sim.scenarios_lib.plots, "
        "sim.cli; racbotd.ctl.build_parser(); "
        'assert "matplotlib" not in sys.modules, sorted(m for m in sys.modules if "matpl" in m)'
    )
    result = _python(code)
    assert result.returncode == 0, result.stderr


@pytest.mark.slow
def test_live_window_without_a_display_is_one_line_and_status_1(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.pop("MPLBACKEND", None)
    result = subprocess.run(
        [sys.executable, "-m", "racbotd.ctl", "--socket", str(tmp_path / "no.sock"), "viz"],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
        env=env,
    )
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "no display" in lines[0] and "--png" in lines[0]
    assert result.stdout == ""
