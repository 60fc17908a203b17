"""Authenticated brain and control links against a live daemon (PROTOCOL.md §9), and the
start-up checks of the key file and the control socket. Real sockets on 127.0.0.1 only."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import stat
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

import protocol as p
from racbotd.config import RacbotdConfig
from racbotd.config_file import ConfigError, check_files, load_config, parse_config
from racbotd.control_client import ControlClient, ControlSocketError
from racbotd.daemon.notify import Notifier
from racbotd.daemon.security import InsecureControlSocket, exposure_warnings
from racbotd.daemon.service import Daemon
from racbotd.daemon.streams import StreamMessages
from sim.brain_service import BrainService
from sim.scenario import Scenario, ScenarioCommand
from tests.daemon.harness import WAIT_S, running_stack, velocity, wait_until

OTHER_KEY = bytes(range(1, 33))


def key_file(tmp_path: Path) -> tuple[Path, bytes]:
    path = tmp_path / "racbot.key"
    return path, p.write_key_file(path)


def auth(path: Path, *, brain: bool = False, control: bool = False) -> dict[str, Any]:
    return {"auth": {"key_file": str(path), "brain": brain, "control": control}}


@contextlib.asynccontextmanager
async def brain_service(key: bytes | None) -> AsyncIterator[tuple[BrainService, int]]:
    """A fake brain of our own (the harness's one has no key) on a free port."""
    brain = BrainService(Scenario("test", ()), port=0, auth_key=key)
    _, port = await brain.start()
    try:
        yield brain, port
    finally:
        await brain.stop()


def brain_at(port: int) -> dict[str, Any]:
    return {"brain_url": f"tcp://127.0.0.1:{port}"}


async def status_over_control(path: str, **kwargs: Any) -> p.Status:
    client = await ControlClient.connect(path, **kwargs)
    try:
        status = await client.reply(client.send(p.StatusRequest(seq=0)), WAIT_S)
        assert isinstance(status, p.Status)
        return status
    finally:
        await client.close()


@pytest.mark.asyncio
@pytest.mark.slow
async def test_a_brain_with_the_key_is_obeyed_and_a_control_client_with_a_key_is_not(tmp_path):
    path, key = key_file(tmp_path)
    async with brain_service(key) as (brain, port):
        overrides = {**auth(path, brain=True), "links": brain_at(port)}
        async with running_stack(overrides) as stack:
            await wait_until(lambda: brain.connections == 1 and stack.core.localised)
            assert brain.inject(ScenarioCommand(0.0, velocity(0.0, 0.2), 0)) == 1
            await wait_until(lambda: brain.summary().acked == 1)
            assert stack.core.planner.mode == "velocity"  # (core.mode: "fault" on a stall)
            await wait_until(lambda: brain.summary().telemetry >= 2)  # tagged both ways
            # The control socket is not authenticated here: no key is right, a key is not
            # (a key on one side only is refused, never silently dropped).
            status = await status_over_control(stack.control_path)
            with pytest.raises(ControlSocketError, match="auth_required"):
                await ControlClient.connect(stack.control_path, key=key)
    assert status.counters["auth_failures"] == 0 and status.counters["brain_auth_failures"] == 0
    assert status.links["brain"] == "up"
    assert brain.summary().auth_failures == 0 and brain.summary().protocol_errors == 0


@pytest.mark.asyncio
@pytest.mark.parametrize("brain_key", [OTHER_KEY, None], ids=["wrong-key", "no-key"])
@pytest.mark.slow
async def test_a_brain_without_the_key_is_refused_and_the_daemon_runs_on(tmp_path, brain_key):
    path, _ = key_file(tmp_path)
    async with brain_service(brain_key) as (brain, port):
        overrides = {**auth(path, brain=True), "links": brain_at(port)}
        async with running_stack(overrides) as stack:
            link = stack.daemon.brain
            # The link starts before the control loop ticks: failures are counted from here.
            failures, ticks = link.stats.auth_failures, stack.core.counters.ticks
            await wait_until(lambda: link.stats.auth_failures >= failures + 3)  # it retries
            status = await status_over_control(stack.control_path)
            await wait_until(lambda: stack.core.counters.ticks > ticks + 100)  # loop runs on
            assert stack.daemon.vision.up
    assert status.counters["brain_auth_failures"] >= 3
    assert status.counters["auth_failures"] == status.counters["brain_auth_failures"]
    assert link.stats.ups == 0 and stack.core.counters.commands == 0
    summary = brain.summary()
    assert summary.connections == 0 and summary.commands_sent == 0
    if brain_key is not None:  # the brain, with its own key, refuses the daemon too
        assert summary.auth_failures >= 1


class CaptureBrain:
    """A brain server the test drives by hand, one accepted connection at a time."""

    def __init__(self) -> None:
        self.connections: asyncio.Queue[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = (
            asyncio.Queue()
        )
        self._writers: list[asyncio.StreamWriter] = []
        self.server: asyncio.Server | None = None

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._on, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    async def _on(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.append(writer)
        await self.connections.put((reader, writer))

    async def accept(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        async with asyncio.timeout(WAIT_S):
            return await self.connections.get()

    async def stop(self) -> None:
        for writer in self._writers:
            writer.close()
        if self.server is not None:
            self.server.close()


async def next_reply(messages: StreamMessages) -> p.Message | None:
    """The next message that is not Telemetry (None: the daemon closed)."""
    async with asyncio.timeout(WAIT_S):
        while True:
            message = await messages.next()
            if not isinstance(message, p.Telemetry):
                return message


@pytest.mark.asyncio
@pytest.mark.slow
async def test_a_replayed_frame_is_refused_in_its_connection_and_over_a_new_one(tmp_path):
    path, key = key_file(tmp_path)
    capture = CaptureBrain()
    port = await capture.start()
    try:
        overrides = {**auth(path, brain=True), "links": brain_at(port)}
        async with running_stack(overrides) as stack:
            # 1. A brain with the key: one Halt, executed; the same frame again is refused.
            reader, writer = await capture.accept()
            session = p.Session("brain", 0, accept_roles=("robot",), key=key)
            messages = StreamMessages(reader, session=session)
            hello = session.frame(session.hello())
            writer.write(hello)
            async with asyncio.timeout(WAIT_S):
                assert session.check_hello(await messages.next()) is None
            halt = session.frame(p.Halt(seq=session.next_seq(), stamp_s=0.0))
            writer.write(halt)
            ack = await next_reply(messages)
            assert isinstance(ack, p.Ack) and ack.in_reply_to == 1
            assert stack.core.counters.halts == 1
            writer.write(halt)  # replayed within its own connection
            refusal = await next_reply(messages)
            assert isinstance(refusal, p.Error) and refusal.code == "auth_failed"
            assert "replayed" in refusal.reason
            assert await next_reply(messages) is None  # and the daemon closed
            # 2. The recorded Hello and Halt played to the daemon's next connection: the
            # Hello passes (it can be replayed), the Halt cannot (new nonces, new keys).
            reader2, writer2 = await capture.accept()
            writer2.write(hello + halt)
            async with asyncio.timeout(WAIT_S):
                await reader2.read()  # everything until the daemon closes
            await wait_until(lambda: stack.daemon.brain.stats.auth_failures == 2)
            assert stack.core.counters.halts == 1 and stack.core.counters.commands == 1
            status = stack.daemon.status(0, 0)
            assert status.counters["brain_auth_failures"] == 2
    finally:
        await capture.stop()


async def racbotctl(*args: str) -> tuple[int, str, str]:
    """``racbotctl ARGS`` as a subprocess (its own event loop), bounded."""
    process = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "racbotd.ctl",
        *args,
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        async with asyncio.timeout(60.0):
            out, err = await process.communicate()
    except TimeoutError:
        process.kill()
        await process.wait()
        raise
    assert process.returncode is not None
    return process.returncode, out.decode(), err.decode()


@pytest.mark.asyncio
@pytest.mark.slow
async def test_the_control_socket_needs_the_key_when_authenticated(tmp_path):
    path, _ = key_file(tmp_path)
    async with running_stack(auth(path, control=True)) as stack:
        client = await ControlClient.connect(stack.control_path, key_file=path)
        try:
            with pytest.raises(ControlSocketError, match="auth_required"):
                await ControlClient.connect(stack.control_path)  # no key
            with pytest.raises(ControlSocketError, match="auth_failed"):
                await ControlClient.connect(stack.control_path, key=OTHER_KEY)
            await wait_until(lambda: stack.daemon.control.auth_failures == 2)
            socket_option = ("--socket", stack.control_path)
            (good, out, _), (bad, _, err) = await asyncio.gather(
                racbotctl(*socket_option, "--key-file", str(path), "status"),
                racbotctl(*socket_option, "status"),
            )
            assert good == 0 and out.strip(), out
            assert bad != 0 and "auth_required" in err, err
            assert len(err.strip().splitlines()) == 1, err  # one clear line, no traceback
            await wait_until(lambda: stack.daemon.control.auth_failures == 3)
            # The keyed client was served all along: commands, Status, Telemetry.
            halt = client.send(p.Halt(seq=0, stamp_s=0.0))
            assert isinstance(await client.reply(halt, WAIT_S), p.Ack)
            status = await client.reply(client.send(p.StatusRequest(seq=0)), WAIT_S)
            assert isinstance(status, p.Status)
            async with asyncio.timeout(WAIT_S):
                while not isinstance(await client.next(), p.Telemetry):
                    pass
        finally:
            await client.close()
    assert status.counters["control_auth_failures"] == 3 and status.counters["auth_failures"] == 3
    assert stack.core.counters.halts == 1  # only the keyed client's


# --- start-up checks ----------------------------------------------------------------------------


def daemon_config(tmp_path: Path, **sections: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "links": {"control_socket_path": str(tmp_path / "ctl" / "ctl.sock")},
        "sim": {"truth_url": ""},
    }
    data.update(sections)
    return data


@pytest.mark.asyncio
async def test_a_world_readable_key_file_stops_the_start_before_anything_runs(tmp_path):
    path, _ = key_file(tmp_path)
    path.chmod(0o644)
    config = parse_config(daemon_config(tmp_path, **auth(path, brain=True)))
    daemon = Daemon(config, notifier=Notifier.from_env({}))
    with pytest.raises(p.KeyFileError, match="other users can read"):
        async with asyncio.timeout(WAIT_S):
            await daemon.run()
    assert daemon.backend is None and daemon.loop is None  # nothing was started
    assert not (tmp_path / "ctl").exists()


@pytest.mark.slow
def test_load_config_and_racbotd_refuse_a_bad_key_file_with_exit_2(tmp_path):
    config_path = tmp_path / "racbotd.toml"
    missing = tmp_path / "missing.key"
    config_path.write_text(
        f'[auth]\nkey_file = "{missing}"\ncontrol = true\n'
        f'[links]\ncontrol_socket_path = "{tmp_path / "ctl.sock"}"\n'
    )
    with pytest.raises(ConfigError) as caught:
        check_files(load_config(config_path))
    assert caught.value.problems[0][0] == "auth.key_file"
    for command in (["--config", str(config_path)], ["check-config", str(config_path)]):
        run = subprocess.run(
            [sys.executable, "-m", "racbotd.cli", *command],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert run.returncode == 2, command
        assert "auth.key_file" in run.stderr and "cannot read key file" in run.stderr
    assert not (tmp_path / "ctl.sock").exists()
    with pytest.raises(ConfigError, match=r"needs auth\.key_file"):
        parse_config({"auth": {"brain": True}})


@pytest.mark.asyncio
async def test_a_world_writable_socket_directory_is_refused(tmp_path):
    directory = tmp_path / "ctl"
    directory.mkdir()
    directory.chmod(0o777)
    daemon = Daemon(parse_config(daemon_config(tmp_path)), notifier=Notifier.from_env({}))
    with pytest.raises(InsecureControlSocket, match="world-writable"):
        async with asyncio.timeout(WAIT_S):
            await daemon.run()
    assert not (directory / "ctl.sock").exists() and daemon.loop is None


@pytest.mark.asyncio
@pytest.mark.slow
async def test_a_sticky_directory_and_an_open_socket_mode_are_warned_about(tmp_path, caplog):
    directory = tmp_path / "shared"
    directory.mkdir()
    directory.chmod(0o1777)
    socket_path = directory / "ctl.sock"
    overrides = {"links": {"control_socket_path": str(socket_path), "control_socket_mode": 0o666}}
    with caplog.at_level(logging.INFO, logger="racbotd"):
        async with running_stack(overrides):
            assert stat.S_IMODE(os.stat(socket_path).st_mode) == 0o666
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("world-writable (sticky)" in line for line in warnings), warnings
    assert any("lets every local user command the robot" in line for line in warnings)
    infos = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert any("brain link" in line and "not authenticated" in line for line in infos)


def test_an_off_host_link_without_auth_is_refused_or_warned_about_when_allowed():
    with pytest.raises(ValueError, match=r"links\.brain_url .* off this machine"):
        RacbotdConfig.model_validate({"links": {"brain_url": "tcp://10.0.0.5:7410"}})
    with pytest.raises(ValueError, match=r"links\.vision_url .* set auth\.vision = true"):
        RacbotdConfig.model_validate({"links": {"vision_url": "udp://brain.lan:7411"}})
    config = RacbotdConfig.model_validate(
        {
            "links": {"brain_url": "tcp://10.0.0.5:7410", "vision_url": "udp://239.1.2.3:7411"},
            "auth": {"allow_plaintext_network": True},
        }
    )
    lines = exposure_warnings(config)
    for what in ("10.0.0.5", "239.1.2.3"):
        assert any(
            level == logging.WARNING and what in line and "allow_plaintext_network" in line
            for level, line in lines
        ), lines
    keyed = RacbotdConfig.model_validate(
        {
            "links": {"brain_url": "tcp://10.0.0.5:7410", "vision_url": "udp://239.1.2.3:7411"},
            "auth": {"brain": True, "vision": True, "key_file": "k"},
        }
    )
    assert not [line for _, line in exposure_warnings(keyed) if "link" in line]
