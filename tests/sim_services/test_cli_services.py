"""`racbot-sim vision` and `racbot-sim brain` as processes: serve, stop, refuse bad input."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys

import pytest

import protocol
from sim.truth import TruthPublisher, scripted_poses
from tests.sim_services._helpers import WAIT_S, RobotClient

PROCESS_TIMEOUT_S = 60.0
COMMAND = [sys.executable, "-m", "sim.cli"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*COMMAND, *args], capture_output=True, text=True, timeout=PROCESS_TIMEOUT_S, check=False
    )


class Service:
    """A service process with pipes; always killed at the end of the test."""

    def __init__(self, process: asyncio.subprocess.Process) -> None:
        self.process = process

    @classmethod
    async def start(cls, *args: str) -> Service:
        process = await asyncio.create_subprocess_exec(
            *COMMAND,
            *args,
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        return cls(process)

    async def event(self) -> dict:
        line = await asyncio.wait_for(self.process.stdout.readline(), PROCESS_TIMEOUT_S)
        assert line, "service ended without output"
        return json.loads(line)

    async def stop(self, signum: int) -> tuple[int, list[dict], str]:
        self.process.send_signal(signum)
        out, err = await asyncio.wait_for(self.process.communicate(), PROCESS_TIMEOUT_S)
        events = [json.loads(line) for line in out.decode().splitlines() if line.strip()]
        return self.process.returncode, events, err.decode()

    async def kill(self) -> None:
        if self.process.returncode is None:
            self.process.kill()
            await asyncio.wait_for(self.process.wait(), PROCESS_TIMEOUT_S)


@pytest.mark.asyncio
async def test_vision_process_observes_a_truth_feed_serves_tcp_and_exits_0_on_sigterm():
    publisher = TruthPublisher(scripted_poses("circle", (5, 6)), port=0)
    service = client = None
    try:
        host, port = await publisher.start()
        service = await Service.start(
            "vision", "--json", "--tcp-port", "0", "--udp-port", "0",
            "--truth", f"tcp://{host}:{port}", "--latency-ms", "20",
        )  # fmt: skip
        listening = await service.event()
        assert listening["event"] == "listening" and listening["udp"][0] == "127.0.0.1"
        client = await RobotClient.connect(tuple(listening["tcp"]))
        frames = []
        async with asyncio.timeout(WAIT_S):
            while len(frames) < 20:
                message = await client.next()
                if isinstance(message, protocol.VisionFrame) and message.observations:
                    frames.append(message)
        await client.close()
        client = None
        status, events, stderr = await service.stop(signal.SIGTERM)
    finally:
        if client is not None:
            await client.close()
        if service is not None:
            await service.kill()
        await publisher.stop()
    assert {o.robot_id for f in frames for o in f.observations} == {5, 6}
    assert status == 0, stderr
    summary = events[-1]
    assert summary["event"] == "summary" and summary["tcp_frames_sent"] >= 20


@pytest.mark.asyncio
async def test_brain_process_sends_an_operator_stdin_command_and_exits_0_on_sigint(tmp_path):
    empty = tmp_path / "empty.toml"
    empty.write_text("# nothing timed: the operator drives\n")
    service = daemon = None
    try:
        service = await Service.start(
            "brain", "--json", "--port", "0", "--scenario", str(empty), "--stdin"
        )
        listening = await service.event()
        # The brain process's robot_id (0 by default) is the one the robot requires (§6).
        daemon = await RobotClient.connect(tuple(listening["tcp"]), robot_id=0)
        await asyncio.sleep(0.2)  # let the brain register the connection
        service.process.stdin.write(b'type = "Kick", power = 9\ntype = "Halt"\n')
        await service.process.stdin.drain()
        halt = await daemon.next()
        assert isinstance(halt, protocol.Halt) and halt.seq == 1
        daemon.send(protocol.Ack(seq=daemon.session.next_seq(), in_reply_to=halt.seq))
        await asyncio.sleep(0.3)
        status, events, stderr = await service.stop(signal.SIGINT)
    finally:
        if daemon is not None:
            await daemon.close()
        if service is not None:
            await service.kill()
    assert status == 0, stderr
    assert "<stdin>:1: command (Kick): field 'power': out_of_range" in stderr
    summary = events[-1]
    assert summary["event"] == "summary"
    assert summary["injected"] == 1 and summary["acked"] == 1 and summary["commands_sent"] == 1


@pytest.mark.parametrize("command", ["vision", "brain"])
@pytest.mark.slow
def test_services_stop_by_themselves_after_duration(command):
    ports = ["--tcp-port", "0", "--udp-port", "0"] if command == "vision" else ["--port", "0"]
    result = run(command, "--json", "--duration", "1", *ports)
    assert result.returncode == 0, result.stderr
    events = [json.loads(line) for line in result.stdout.splitlines()]
    assert [e["event"] for e in events] == ["listening", "summary"]
    if command == "vision":
        assert events[1]["camera"]["frames_taken"] >= 30


BAD_SCENARIO = '[[command]]\nat_s = 1\ntype = "SetVelocity"\nangle_rad = 0.0\nspeed_mps = 11\n'


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["vision", "--host", "bad_host"], "nor a valid host name"),
        (["vision", "--multicast", "10.0.0.1"], "is not a multicast group"),
        (["vision", "--multicast", "239.1.1.1", "--udp-port", "0"], "fixed --udp-port"),
        (["vision", "--truth", "tcp://10.0.0.2"], "has no port"),
        (["vision", "--truth", "spiral"], "expected one of circle, line, static or tcp://"),
        (["vision", "--rate-hz", "0"], "--rate-hz: must be in [1, 1000] Hz"),
        (["vision", "--blackout", "3:1"], "START:END"),
        (["vision", "--robots", "1,1"], "distinct"),
        (["vision", "--tcp-port", "70000"], "0..65535"),
        (["brain", "--host", "::1:x"], "is not an IP address"),
        (["brain", "--duration", "-1"], "--duration"),
        (["brain", "--scenario", "BAD"], "bad.toml:5: command 1 (SetVelocity): field 'speed_mps'"),
        (["brain", "--scenario", "MISSING"], "missing.toml:0: cannot read"),
    ],
)
@pytest.mark.slow
def test_bad_arguments_host_or_scenario_give_one_line_and_exit_2(tmp_path, args, needle):
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD_SCENARIO)
    replaced = {"BAD": str(bad), "MISSING": str(tmp_path / "missing.toml")}
    result = run(*[replaced.get(a, a) for a in args])
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert needle in lines[0]
    assert result.stdout == ""
