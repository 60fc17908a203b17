"""The calibrations' shell: the move sequencing, the recording window, --apply's edit."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

import protocol
from racbotd._cli_common import CtlError
from racbotd.calibration.runner import ProgramRunner, RestCriteria, recording_window
from racbotd.config_file import load_config
from racbotd.ctl.calibrate import apply_fragment
from racbotd.flight.format import CommandRecord, Recording, VisionRecord


def _moves():
    return [
        protocol.SetPoint(seq=1, stamp_s=0.0, x_m=1.0, y_m=0.0, heading_rad=0.0),
        protocol.SetPoint(seq=2, stamp_s=0.0, x_m=1.0, y_m=0.0, heading_rad=math.pi / 2),
    ]


def test_the_runner_sends_each_move_only_after_a_full_rest_at_the_previous_target():
    runner = ProgramRunner(_moves(), RestCriteria(hold_s=0.5, timeout_s=10.0))
    sent = []

    def feed(t, x, y, h, v=0.0, w=0.0):
        move = runner.observe(t, x, y, h, v, w)
        if move is not None:
            sent.append((t, move.seq))

    feed(0.0, 0.0, 0.0, 0.0)
    feed(0.4, 0.0, 0.0, 0.0)
    assert sent == []  # resting, but not for hold_s yet
    feed(0.5, 0.0, 0.0, 0.0)
    assert sent == [(0.5, 1)]
    feed(1.0, 0.5, 0.0, 0.0, v=0.5)  # driving
    feed(2.0, 0.995, 0.0, 0.0)  # arrived (within 1 cm), still
    feed(2.3, 0.995, 0.0, 0.0, v=0.01)  # a nudge: the rest starts again
    feed(2.4, 0.995, 0.0, 0.0)
    feed(2.8, 0.995, 0.0, 0.0)
    assert sent == [(0.5, 1)]
    feed(2.9, 0.995, 0.0, 0.0)
    assert sent == [(0.5, 1), (2.9, 2)]
    # The turn in place is sent at the point where the robot rests, not 5 mm off at the
    # nominal corner (the point law would back off and approach the corner again).
    assert (runner.moves[1].x_m, runner.moves[1].y_m) == (0.995, 0.0)
    feed(3.5, 1.0, 0.0, 0.5)  # turning: the heading is not there yet
    feed(4.0, 1.0, 0.0, math.pi / 2 - 0.01)
    feed(4.5, 1.0, 0.0, math.pi / 2 - 0.01)
    assert runner.done and runner.failed is None
    assert runner.rests == [(2.4, 2.9), (4.0, 4.5)]


def test_a_move_not_reached_in_time_fails_the_run_with_where_the_robot_is():
    runner = ProgramRunner(_moves(), RestCriteria(hold_s=0.2, timeout_s=3.0))
    assert runner.observe(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) is None
    assert runner.observe(0.2, 0.0, 0.0, 0.0, 0.0, 0.0) is not None
    assert runner.observe(3.0, 0.5, 0.0, 0.0, 0.0, 0.0) is None and runner.failed is None
    assert runner.observe(3.3, 0.5, 0.0, 0.0, 0.0, 0.0) is None
    assert runner.failed is not None and "move 1 of 2" in runner.failed
    assert "+0.500" in runner.failed  # where the robot is
    assert runner.observe(3.4, 1.0, 0.0, 0.0, 0.0, 0.0) is None  # nothing more is sent


def test_the_recording_window_keeps_only_that_time():
    t = np.arange(0.0, 10.0, 0.001)
    rec = Recording(
        header={},
        files=[],
        ticks={"time_s": t, "v_mps": np.ones_like(t)},
        commands=[
            CommandRecord(1.0, "control", {}, "ack", None),
            CommandRecord(6.0, "control", {}, "ack", None),
        ],
        vision=[VisionRecord(s, {}, (s, 0.0, 0.0)) for s in (0.5, 2.5, 4.5, 9.5)],
        truth=np.array([[s, 0.0, 0.0, 0.0] for s in (1.0, 3.0, 8.0)]),
    )
    part = recording_window(rec, 2.0, 5.0)
    assert part.ticks["time_s"][0] >= 2.0 and part.ticks["time_s"][-1] <= 5.0
    assert len(part.ticks["v_mps"]) == len(part.ticks["time_s"]) == 3001
    assert [v.receive_s for v in part.vision] == [2.5, 4.5]
    assert part.commands == [] and part.truth[:, 0].tolist() == [3.0]


def test_apply_writes_the_values_keeps_the_comments_and_a_backup(tmp_path):
    path = tmp_path / "racbotd.toml"
    original = (
        "# the robot of the left goal\n"
        "[robot]\nid = 2 # its shirt\n\n"
        "[control.geometry]\nwheelbase_m = 0.15 # measured with a ruler\n"
    )
    path.write_text(original)
    path.chmod(0o640)
    fragment = (
        "[control.geometry]\nwheel_radius_left_m = 0.0297\n"
        "wheel_radius_right_m = 0.0306\nwheelbase_m = 0.1531\n"
    )
    backup = apply_fragment(str(path), fragment)
    text = path.read_text()
    assert "# the robot of the left goal" in text and "# its shirt" in text
    config = load_config(path)
    g = config.control.geometry
    assert (g.radius_left_m, g.radius_right_m, g.wheelbase_m) == (0.0297, 0.0306, 0.1531)
    assert config.robot.id == 2
    assert (tmp_path / "racbotd.toml.bak").read_text() == original and backup.endswith(".bak")
    assert path.stat().st_mode & 0o777 == 0o640
    assert tomllib.loads(text)["control"]["geometry"]["wheelbase_m"] == 0.1531


def test_apply_refuses_a_result_that_would_not_validate_and_leaves_the_file(tmp_path):
    path = tmp_path / "racbotd.toml"
    path.write_text("[control.geometry]\nwheelbase_m = 0.15\n")
    with pytest.raises(CtlError, match="would not validate"):
        apply_fragment(str(path), "[control.geometry]\nwheel_radius_left_m = 0.03\n")
    assert path.read_text() == "[control.geometry]\nwheelbase_m = 0.15\n"
    assert not (tmp_path / "racbotd.toml.bak").exists()
