"""Scenario files: the demo parses; every error says FILE:LINE, the field and the code."""

from __future__ import annotations

import re

import pytest

from sim.scenario import (
    ScenarioError,
    demo_scenario_path,
    load_scenario,
    parse_operator_line,
    parse_scenario,
)

GOOD = """\
description = "two commands"

[[command]]
at_s = 0
type = "SetVelocity"
angle_rad = 1.3
speed_mps = 0.3

[[command]]
at_s = 0.5
type = "SetTrajectory"
[[command.waypoints]]
x_m = 0.5
y_m = 0.0
vx_mps = 0.3
vy_mps = 0.0
[[command.waypoints]]
x_m = 1.0
y_m = 0.5
vx_mps = 0.0
vy_mps = 0.3
"""


def test_demo_scenario_is_packaged_and_plays_the_papers_commands():
    scenario = load_scenario(demo_scenario_path())
    types = [c.type for c in scenario.commands]
    distinct = [t for i, t in enumerate(types) if i == 0 or types[i - 1] != t]
    assert distinct[:3] == ["SetVelocity", "SetTrajectory", "Kick"]
    assert types.count("SetVelocity") >= 10  # streamed, as a brain does (deadman)
    assert "Halt" in types and types[-1] == "SetPoint"
    times = [c.at_s for c in scenario.commands]
    assert times == sorted(times)


def test_every_s_repeats_a_command_until_until_s_in_play_order():
    text = (
        '[[command]]\nat_s = 0.5\nevery_s = 0.25\nuntil_s = 1.5\ntype = "SetVelocity"\n'
        "angle_rad = 0.0\nspeed_mps = 0.3\n\n"
        '[[command]]\nat_s = 1.0\ntype = "Kick"\npower = 0.5\n'
    )
    scenario = parse_scenario(text, "repeat.toml")
    assert [(c.at_s, c.type) for c in scenario.commands] == [
        (0.5, "SetVelocity"),
        (0.75, "SetVelocity"),
        (1.0, "SetVelocity"),
        (1.0, "Kick"),
        (1.25, "SetVelocity"),
    ]
    assert {c.line for c in scenario.commands if c.type == "SetVelocity"} == {1}


@pytest.mark.parametrize(
    ("timing", "needle"),
    [
        ("every_s = 0.1", "repeat.toml:3: command 1: every_s needs until_s"),
        ("until_s = 2.0", "repeat.toml:3: command 1: until_s needs every_s"),
        ("every_s = 0.001\nuntil_s = 2.0", "every_s must be >= 0.01 s"),
        ("every_s = 0.1\nuntil_s = 0.2", "until_s must be after at_s"),
        ('every_s = "fast"\nuntil_s = 2.0', "every_s must be a number"),
    ],
)
def test_bad_repetition_is_one_clear_error(timing, needle):
    text = f'[[command]]\nat_s = 0.5\n{timing}\ntype = "Halt"\n'
    with pytest.raises(ScenarioError, match=re.escape(needle)):
        parse_scenario(text, "repeat.toml")


def test_good_scenario_builds_numbered_stamped_messages():
    scenario = parse_scenario(GOOD, "good.toml")
    assert scenario.description == "two commands"
    velocity, trajectory = scenario.commands
    assert (velocity.at_s, velocity.line, trajectory.line) == (0.0, 3, 9)
    message = trajectory.build(seq=7, stamp_s=12.5)
    assert message.seq == 7 and message.stamp_s == 12.5 and len(message.waypoints) == 2
    assert velocity.build(1, 0.0).speed_mps == 0.3  # integers and floats as on the wire


@pytest.mark.parametrize(
    ("edit", "line", "needles"),
    [
        (("speed_mps = 0.3", "speed_mps = 12.0"), 7, ["field 'speed_mps'", "out_of_range"]),
        (("speed_mps = 0.3", "speed = 0.3"), 7, ["field 'speed'", "unknown_field"]),
        (("vy_mps = 0.3\n", "vy = 0.3\n"), 21, ["field 'waypoints.1.vy'", "unknown_field"]),
        (("angle_rad = 1.3", 'angle_rad = "north"'), 6, ["field 'angle_rad'", "wrong_type"]),
        (("vy_mps = 0.3", "vy_mps = 30.0"), 21, ["field 'waypoints.1.vy_mps'", "out_of_range"]),
        (("x_m = 1.0\n", ""), 17, ["'waypoints.1.x_m'", "missing_field"]),
        (('type = "SetVelocity"', 'type = "VisionFrame"'), 5, ["cannot be sent by the brain"]),
        (('type = "SetVelocity"', 'type = "Dance"'), 5, ["'Dance'"]),
        (("at_s = 0.5", "at_s = -1"), 10, ["at_s must be in"]),
        (("at_s = 0.5", ""), 9, ["missing at_s"]),
        (("at_s = 0\n", "at_s = 1\n"), 10, ["before the previous command"]),
        (("at_s = 0\n", "at_s = 0\nseq = 4\n"), 5, ["seq is assigned by the brain"]),
        (("speed_mps = 0.3", "speed_mps = nan"), 7, ["non_finite"]),
        (("angle_rad = 1.3", "angle_rad = "), 6, ["TOML syntax"]),
        (('description = "two commands"', "descr = 1"), 1, ["unknown top-level key"]),
    ],
)
def test_bad_scenarios_report_file_line_field_and_code(edit, line, needles):
    old, new = edit
    assert old in GOOD
    with pytest.raises(ScenarioError) as caught:
        parse_scenario(GOOD.replace(old, new, 1), "plan.toml")
    text = str(caught.value)
    assert text.startswith(f"plan.toml:{line}: "), text
    for needle in needles:
        assert needle in text, text
    assert "\n" not in text


def test_unreadable_file_is_one_error(tmp_path):
    with pytest.raises(ScenarioError, match=r"missing\.toml:0: cannot read"):
        load_scenario(tmp_path / "missing.toml")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"a = 1\n\xff\xfe")
    with pytest.raises(ScenarioError, match=r"bin\.toml:2: not UTF-8"):
        load_scenario(binary)


def test_operator_lines_use_the_same_syntax_and_checks():
    command = parse_operator_line('type = "Kick", power = 0.5', "<stdin>", 4)
    assert command.build(3, 1.0).power == 0.5
    with pytest.raises(ScenarioError, match=r"^<stdin>:4: .*field 'power'.*out_of_range"):
        parse_operator_line('type = "Kick", power = 5', "<stdin>", 4)
    with pytest.raises(ScenarioError, match=r"^<stdin>:2: at_s has no meaning"):
        parse_operator_line('type = "Halt", at_s = 1', "<stdin>", 2)
    with pytest.raises(ScenarioError, match=r"^<stdin>:9: not a TOML inline-table body"):
        parse_operator_line("Halt now", "<stdin>", 9)
