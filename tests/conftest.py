"""Suite-wide settings.

Every daemon a test starts, in this process or as a child, records its flight recording
somewhere: tests that care set ``recorder.directory``; for the others the default
(``$XDG_STATE_HOME/racbotd/recordings``) points into a temporary directory here, so a test
run never leaves recordings in the user's home.

``workdir``: a short private directory under /tmp, for tests that put a daemon's control
socket in it (Unix socket paths must stay under 108 bytes; pytest's tmp_path may not).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest


@pytest.fixture(scope="session", autouse=True)
def _recordings_outside_home() -> Iterator[None]:
    state = tempfile.mkdtemp(prefix="racbotd-test-state-")
    previous = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = state
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("XDG_STATE_HOME", None)
        else:
            os.environ["XDG_STATE_HOME"] = previous
        shutil.rmtree(state, ignore_errors=True)


@pytest.fixture
def workdir() -> Iterator[Path]:
    """A short private directory under /tmp, removed after the test."""
    path = Path(tempfile.mkdtemp(prefix="rbd-", dir="/tmp"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)
