"""The three installed commands, run as a user runs them: as processes, with timeouts."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import protocol
import racbotd

COMMAND_TIMEOUT_S = 120.0

ENTRY_POINTS = {
    "racbotd": "racbotd.cli",
    "racbotctl": "racbotd.ctl",
    "racbot-sim": "sim.cli",
}


def run(
    command: str, *args: str, timeout_s: float = COMMAND_TIMEOUT_S
) -> subprocess.CompletedProcess[str]:
    """Run an installed command through its module (same code, no PATH dependence)."""
    return subprocess.run(
        [sys.executable, "-m", ENTRY_POINTS[command], *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


@pytest.mark.parametrize("command", sorted(ENTRY_POINTS))
@pytest.mark.slow
def test_every_command_answers_version_and_help_with_subcommands(command):
    version = run(command, "--version")
    assert version.returncode == 0
    assert version.stdout.strip() == f"{command} {racbotd.__version__}"
    helped = run(command, "--help")
    assert helped.returncode == 0 and "COMMAND" in helped.stdout
    if command == "racbotd":
        return  # bare `racbotd` runs the daemon (tests/daemon/test_daemon_process.py)
    bare = run(command)
    assert bare.returncode == 2 and "required" in bare.stderr


def test_encode_then_decode_round_trips_a_message():
    message = {"type": "SetPoint", "seq": 5, "stamp_s": 1.5, "x_m": 0.25, "y_m": -1.0}
    encoded = run("racbotctl", "encode", json.dumps(message))
    assert encoded.returncode == 0, encoded.stderr
    frame = bytes.fromhex(encoded.stdout.strip())
    assert protocol.decode_datagram(frame) == protocol.SetPoint(**message)
    decoded = run("racbotctl", "decode", encoded.stdout)
    assert decoded.returncode == 0
    assert json.loads(decoded.stdout) == message


@pytest.mark.parametrize(
    ("args", "status", "needle"),
    [
        (["encode", "{not json"], 2, "not JSON"),
        (["encode", "[1, 2]"], 2, "JSON object"),
        (
            ["encode", '{"type": "Kick", "seq": 1, "stamp_s": 0.0, "power": 3}'],
            2,
            "out_of_range (Kick, seq 1, field 'power')",
        ),
        (["decode", "zz"], 2, "not hex"),
        (["decode", "ffffffff00"], 1, "frame_too_large"),
        (["decode", "0000002183a4"], 1, "truncated_frame"),
    ],
)
@pytest.mark.slow
def test_bad_input_gets_one_clear_line_and_a_nonzero_exit(args, status, needle):
    result = run("racbotctl", *args)
    assert result.returncode == status
    assert needle in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_lockstep_demo_drives_the_robot_to_its_setpoint_and_answers_every_command():
    result = run("racbot-sim", "demo", "--lockstep", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["commands_sent"] == summary["commands_acked"] >= 6
    assert len(summary["kicker_pulses"]) == 1
    assert summary["errors"] == 0 and summary["faults"] == 0
    assert summary["final_pose_error_m"] < 0.01  # the setPoint goal: under 1 cm
    assert summary["final_heading_error_rad"] < 0.1
    assert summary["vision_frames_fused"] > 500  # 60 Hz camera over 16 s
    assert summary["estimate_error_max_m"] < 0.02
    assert summary["max_abs_duty"] <= 1.0


BENCH_FIGURES = (
    "step_us",
    "step_vision_us",
    "soft_tick_us",
    "soft_frame_us",
    "recorder_tick_us",
    "ekf_floor_us",
    "tick_after_sleep_us",
    "jitter_us",
    "timer_floor_us",
    "hard_tick_us",
    "load_jitter_us",
    "load_floor_us",
    "halt_ms",
    "loopback_ms",
    "command_ack_loopback_ms",
)
"""Percentile figures of ``racbot-sim bench``: {p50, p99, max} each."""
BENCH_TARGETS = {
    "jitter_p99",
    "load_overruns",
    "hard_tick_p99",
    "halt_p99",
    "hard_rss_mb",
    "pss_total_mb",
    "hard_cpu_percent",
    "startup_s",
    "sim_speed_x",
}


@pytest.mark.slow
def test_bench_json_emits_every_figure_and_target():
    # --smoke: every part of --quick and of the full bench, with the fewest repetitions.
    result = run("racbot-sim", "bench", "--smoke", "--json", timeout_s=400.0)
    assert result.returncode == 0, result.stderr[-3000:]
    figures = json.loads(result.stdout)
    for key in (
        "decode_msgs_per_s",
        "sim_speed_x",
        "rss_mb",
        "hard_rss_mb",
        "pss_total_mb",
        "hard_cpu_percent",
        "card_cpu_percent",
        "startup_s",
    ):
        assert figures[key] > 0, key  # each was measured: a process that ran, a rate
    # The ingest figure is the highest rate of the leading steps that held (0: none held,
    # a verdict a loaded machine may give); every step sent its commands.
    steps = figures["ingest_steps"]
    assert steps and all(step["sent"] > 0 and step["acked"] <= step["sent"] for step in steps)
    leading = []
    for step in steps:
        if not step["held"]:
            break
        leading.append(step["rate"])
    assert figures["ingest_msgs_per_s"] == (leading[-1] if leading else 0), steps
    for key in BENCH_FIGURES:
        value = figures[key]
        assert 0 <= value["p50"] <= value["p99"] <= value["max"], (key, value)
    for key in ("overruns", "timer_floor_overruns", "load_overruns", "load_floor_overruns"):
        assert isinstance(figures[key], int) and figures[key] >= 0, key
    # The floor runs under the control loop's own scheduling (SCHED_FIFO where permitted).
    floors = figures["floor_runs"]
    for phase in ("alone", "hog"):
        assert set(floors[phase]) == {"before", "after"}
        assert {f["policy"] for f in floors[phase].values()} == {figures["hard_policy"]}
    # Every Halt is a sample; the card sees the clear only when it samples between the
    # clear and the braking tick that follows it.
    assert figures["halts"] + figures["halts_missing"] >= 10
    assert figures["halts"] >= 1
    assert figures["daemon_exit_codes"] and set(figures["daemon_exit_codes"].values()) == {0}
    assert len(figures["startup_runs_s"]) >= 3
    assert all(step["rate"] > 0 for step in figures["ingest_steps"])
    for gone in ("jitter_500_us", "overruns_500", "step_no_ekf_us", "snapshot_us"):
        assert gone not in figures, gone
    # Across two network namespaces where they can be made (root), else the reason.
    if "network_skipped" in figures:
        assert set(figures["targets"]) == BENCH_TARGETS
    else:
        assert set(figures["targets"]) == BENCH_TARGETS | {"command_ack_netns_p99"}
        netns = figures["command_ack_netns_ms"]
        assert 0 < netns["p50"] <= netns["p99"] <= netns["max"]
        assert figures["command_ack_netns_unanswered"] == 0
    assert figures["command_ack_loopback_samples"] >= 20
    assert all(isinstance(t["met"], bool) for t in figures["targets"].values())
