"""The robot and the team's services on different hosts: two network namespaces and a veth.

The field namespace runs the brain and the vision, the robot namespace runs racbotd and its
simulated card (sim/netns.py); they talk over private addresses (10.233.N.0/24) and a
multicast group that exist only inside the pair. Authenticated both ways (the brain over
TCP, the vision as an authenticated multicast stream); a plaintext off-host configuration is
refused. Skipped, with the reason, where namespaces cannot be created (not root).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tomli_w

from sim.netns import (
    Hosts,
    namespace_pair,
    namespaces_available,
    run_team_stack,
    stack_config,
    team_stack,
)
from sim.scenario import demo_scenario_path

BIN = Path(sys.executable).parent
SCENARIO = """\
description = "the demo's command kinds, short: streamed setVelocity, Kick, Halt, setPoint"

[[command]]
at_s = 0.3
every_s = 0.1
until_s = 1.5
type = "SetVelocity"
angle_rad = 0.0
speed_mps = 0.3

[[command]]
at_s = 1.5
type = "Kick"
power = 0.5

[[command]]
at_s = 1.8
type = "Halt"

[[command]]
at_s = 2.5
type = "SetPoint"
x_m = 0.2
y_m = 0.1
heading_rad = 0.0
"""

_reason = namespaces_available()
pytestmark = [pytest.mark.skipif(_reason is not None, reason=_reason or ""), pytest.mark.slow]


def test_a_plaintext_off_host_config_is_refused_naming_the_field(tmp_path):
    with namespace_pair("plain") as pair:
        config = tmp_path / "plaintext.toml"
        config.write_text(
            tomli_w.dumps(stack_config(tmp_path, Hosts.of(pair), authenticated=False))
        )
        result = subprocess.run(
            pair.command(pair.robot, str(BIN / "racbotd"), "--config", str(config), "run"),
            capture_output=True,
            text=True,
            timeout=60.0,
        )
    assert result.returncode == 2
    assert "links.brain_url" in result.stderr and "not authenticated" in result.stderr
    assert "auth.allow_plaintext_network" in result.stderr


def test_the_demo_commands_run_across_hosts_authenticated(tmp_path):
    """The demo's own scenario (setVelocity streamed, setTrajectory, Kick, Halt,
    StatusRequest, setPoint home) from a brain on the field's host."""
    with namespace_pair("demo") as pair:
        run = run_team_stack(
            tmp_path, Hosts.of(pair), demo_scenario_path().read_text(), brain_duration_s=16.0
        )
    summary, status = run["brain"], run["status"]
    assert summary["connections"] >= 1 and summary["scenarios_completed"] >= 1
    assert summary["commands_sent"] >= 20 and summary["status_replies"] >= 1
    answered = summary["acked"] + sum(summary["errors"].values()) + summary["status_replies"]
    assert answered == summary["commands_sent"]
    assert summary["unanswered"] == 0 and summary["auth_failures"] == 0
    assert set(summary["errors"]) <= {"kicker_recharging", "fault_active"}, summary["errors"]
    assert summary["reply_ms"]["count"] == summary["commands_sent"] - summary["status_replies"]
    assert status is not None
    counters = status["status"]["counters"]
    assert counters["auth_failures"] == 0, {k: v for k, v in counters.items() if "auth" in k}
    assert status["status"]["links"]["vision"] == "up"  # the brain has ended by now
    pose = status["telemetry"]["pose"]
    assert math.hypot(pose["x_m"], pose["y_m"]) < 0.02, pose  # the final setPoint: home
    assert run["exit_codes"] == {"racbotd": 0, "vision": 0, "card": 0}


STREAM = """\
description = "setVelocity streamed for half a minute"

[[command]]
at_s = 0.3
every_s = 0.1
until_s = 30.0
type = "SetVelocity"
angle_rad = 1.57
speed_mps = 0.05
"""


def _poll(stack, predicate, timeout_s: float) -> tuple[float, dict]:
    """Seconds until ``predicate(status)`` holds (polling racbotctl), and that status."""
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        status = stack.status()
        if status is not None and predicate(status):
            return time.monotonic() - start, status
        time.sleep(0.2)
    pytest.fail(f"not within {timeout_s:g} s; last status: {status}")


def test_ssl_vision_localises_and_a_brain_that_vanishes_is_noticed_the_robot_stops_it_comes_back(
    tmp_path,
):
    """The field's side of the veth goes down (no FIN, no RST: a brain out of radio range).

    The vision here is SSL-Vision's own multicast (blue team, mm, 224.5.23.2:10006): the
    robot localised on it is the first check."""
    with (
        namespace_pair("gone") as pair,
        team_stack(tmp_path, Hosts.of(pair), STREAM, ssl_vision=True) as stack,
    ):
        status = stack.status()
        assert status is not None and status["telemetry"]["estimator"] == "fused", status
        stack.start_brain(60.0)
        _poll(stack, lambda s: s["status"]["links"]["brain"] == "up" and
              s["telemetry"]["mode"] == "velocity", 30.0)  # fmt: skip
        subprocess.run(["ip", "-n", pair.field, "link", "set", "vfield", "down"], check=True,
                       timeout=10.0)  # fmt: skip
        stopped_s, _ = _poll(stack, lambda s: s["telemetry"]["mode"] != "velocity", 10.0)
        gone_s, _ = _poll(stack, lambda s: s["status"]["links"]["brain"] != "up", 20.0)
        subprocess.run(["ip", "-n", pair.field, "link", "set", "vfield", "up"], check=True,
                       timeout=10.0)  # fmt: skip
        back_s, _ = _poll(stack, lambda s: s["status"]["links"]["brain"] == "up", 30.0)
    # The deadman stops the robot first (0.5 s without a command); the link is given up
    # within links.peer_timeout_s (3 s) of the last acknowledged byte, not the kernel's
    # ~15 minutes of retransmissions; then it reconnects once the network is back.
    print(f"robot stopped {stopped_s:.1f} s, link given up {stopped_s + gone_s:.1f} s after "
          f"the cut, back {back_s:.1f} s after the network")  # fmt: skip
    assert stopped_s < 3.0
    assert stopped_s + gone_s < 3.0 + 4.0  # both counted from the cut (polled in turn)
    assert back_s < 20.0
