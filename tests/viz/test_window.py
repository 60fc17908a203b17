"""The live window on a virtual X display (skipped without Xvfb and tkinter): it stays up
while the daemon runs, Ctrl-C ends it with status 130, closing it with status 0."""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator

import pytest

import protocol
from racbotd.control_client import ControlClient
from tests.daemon.harness import WAIT_S, running_stack, wait_until

pytestmark = pytest.mark.skipif(
    shutil.which("Xvfb") is None
    or subprocess.run(
        [sys.executable, "-c", "import tkinter"], capture_output=True, check=False
    ).returncode
    != 0,
    reason="needs Xvfb and tkinter",
)

RUN_S = 120.0
"""Bound on each racbotctl process (imports, window, shutdown on a loaded machine)."""

CLOSE_AFTER_3_S = """
import sys, matplotlib.pyplot as plt
figure = plt.figure
def closing_figure(*args, **kwargs):
    fig = figure(*args, **kwargs)
    timer = fig.canvas.new_timer(interval=3000)
    timer.single_shot = True
    timer.add_callback(lambda: plt.close(fig))   # what the window manager's close does
    timer.start()
    return fig
plt.figure = closing_figure
import racbotd.ctl
sys.exit(racbotd.ctl.main(["--socket", sys.argv[1], "viz"]))
"""


@contextlib.contextmanager
def _virtual_display() -> Iterator[str]:
    """An Xvfb server on a free display number (it picks and tells it), stopped after."""
    read_fd, write_fd = os.pipe()
    server = subprocess.Popen(
        ["Xvfb", "-displayfd", str(write_fd), "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
        pass_fds=(write_fd,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(write_fd)
    try:
        with os.fdopen(read_fd) as pipe:
            number = pipe.readline().strip()
        assert number, "Xvfb did not report its display"
        yield f":{number}"
    finally:
        server.terminate()
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


async def _run(args: list[str], env: dict[str, str], interrupt_after_s: float | None):
    proc = await asyncio.create_subprocess_exec(
        *args, env=env, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    try:
        if interrupt_after_s is not None:
            await asyncio.sleep(interrupt_after_s)
            assert proc.returncode is None, "the window ended by itself"
            proc.send_signal(signal.SIGINT)
        async with asyncio.timeout(RUN_S):
            _, stderr = await proc.communicate()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    return proc.returncode, stderr.decode()


@pytest.mark.asyncio
async def test_live_window_runs_until_ctrl_c_or_closed() -> None:
    with _virtual_display() as display:
        env = {**os.environ, "DISPLAY": display}
        env.pop("MPLBACKEND", None)
        async with running_stack() as stack:
            await wait_until(lambda: stack.core.localised)
            client = await ControlClient.connect(stack.control_path, WAIT_S)
            try:
                seq = client.send(
                    protocol.SetVelocity(seq=0, stamp_s=0.0, angle_rad=0.3, speed_mps=0.2)
                )
                assert isinstance(await client.reply(seq, WAIT_S), protocol.Ack)
            finally:
                await client.close()
            live = [sys.executable, "-m", "racbotd.ctl", "--socket", stack.control_path, "viz"]
            status, stderr = await _run(live, env, interrupt_after_s=6.0)
            assert status == 130, stderr
            assert "Traceback" not in stderr and "Exception" not in stderr, stderr
            closing = [sys.executable, "-c", CLOSE_AFTER_3_S, stack.control_path]
            status, stderr = await _run(closing, env, interrupt_after_s=None)
            assert status == 0, stderr
            assert "Traceback" not in stderr and "Exception" not in stderr, stderr
