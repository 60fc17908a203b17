"""Without the viz extra (the robot's install): racbotctl viz says to install racbotd[viz]."""

from __future__ import annotations

import subprocess
import sys

import pytest

TIMEOUT_S = 60.0
# matplotlib made unimportable in the child, as on a robot installed without racbotd[viz].
HIDE = (
    "import sys, runpy; sys.modules['matplotlib'] = None; sys.argv = ['racbotctl', *sys.argv[1:]]; "
)
RUN = "runpy.run_module('racbotd.ctl', run_name='__main__')"


@pytest.mark.parametrize(
    "args",
    [["viz", "--png", "out.png", "recording"], ["viz", "--png", "out.png"], ["viz"]],
    ids=["recording", "snapshot", "window"],
)
def test_viz_without_matplotlib_is_one_line_naming_the_extra(tmp_path, args):
    result = subprocess.run(
        [sys.executable, "-c", HIDE + RUN, "--socket", str(tmp_path / "no.sock"), *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
        cwd=tmp_path,
    )
    assert result.returncode == 1, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "matplotlib is not installed" in lines[0] and "racbotd[viz]" in lines[0]
    assert not (tmp_path / "out.png").exists()


def test_the_other_commands_need_no_matplotlib():
    result = subprocess.run(
        [sys.executable, "-c", HIDE + RUN, "encode", '{"type": "Halt", "seq": 1, "stamp_s": 0.0}'],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().startswith("00000021")
