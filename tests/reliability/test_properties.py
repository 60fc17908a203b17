"""Hypothesis properties beyond tests/protocol/test_properties.py (which throws random bytes,
chunkings and mutated frames at the codec):

- message validation: any field of any message type, at any depth, replaced by any msgpack
  value (NaN, infinities, huge numbers, long lists and strings included) or removed, or an
  unknown key added: the payload decodes to a finite, re-encodable message of that type, or
  fails with one non-fatal ``ProtocolError`` of the spec's table that names the message's
  seq, and the ``Error`` answering it always fits a frame (the daemon can always answer);
- a live daemon (in a thread of its own, a brain commanding it) fed random bytes on its
  control socket keeps answering a StatusRequest on the next connection, and the brain
  loses nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import threading
from collections.abc import Iterator
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol as p
from protocol import FrameDecoder, Session, error_for
from protocol.vectors import EXAMPLES
from tests.daemon.harness import WAIT_S, running_stack
from tests.reliability._helpers import Commander, assert_comes_to_rest, brain_channel, ready_brain

pytestmark = pytest.mark.slow  # live processes or long runs: not in the fast lane

SPEC_CODES = {cls.code for cls in p.ALL_ERROR_CLASSES}
NASTY_FLOATS = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -0.0, 5e-324])
values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | NASTY_FLOATS
    | st.text(max_size=8)
    | st.text(min_size=1020, max_size=1100)
    | st.binary(max_size=300),
    lambda children: (
        st.lists(children, max_size=4)
        | st.dictionaries(st.text(max_size=8), children, max_size=4)
        | st.lists(st.just(0.0), min_size=60, max_size=300)
    ),
    max_leaves=10,
)


def _finite(obj: Any) -> bool:
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, list):
        return all(_finite(v) for v in obj)
    return True


@st.composite
def mutated(draw: st.DrawFn) -> tuple[dict[str, Any], list[Any]]:
    """A message of EXAMPLES as a map with one place (path) changed: replaced, removed, or
    given an unknown key; returns (map, path)."""
    message = draw(st.sampled_from(EXAMPLES))
    root: dict[str, Any] = message.model_dump(exclude_none=True)
    node: Any = root
    path: list[Any] = []
    while True:
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        if not keys:
            break
        key = draw(st.sampled_from(keys))
        child = node[key]
        if not isinstance(child, dict | list) or draw(st.booleans()):
            action = draw(st.sampled_from(["replace", "replace", "replace", "remove", "extra"]))
            path.append(key)
            if action == "replace":
                node[key] = draw(values)
            elif action == "remove":
                del node[key]
            elif isinstance(node, dict):
                node[draw(st.text(min_size=1, max_size=12))] = draw(values)
            return root, path
        path.append(key)
        node = child
    return root, path


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=mutated())
def test_any_field_mutated_validates_finite_or_fails_with_an_answerable_error(case) -> None:
    obj, path = case
    payload = msgpack.packb(obj, use_bin_type=True)
    try:
        message = p.decode_payload(payload)
    except p.ProtocolError as exc:
        assert exc.code in SPEC_CODES and not exc.fatal, exc
        if path[0] not in ("seq", "type") and type(obj.get("seq")) is int:
            # The Error names the message (type and seq lead the map; a mutated type that
            # msgpack refuses to build hides the seq behind it).
            assert exc.seq == obj["seq"], (exc, path)
        error = error_for(Session("robot", 0, accept_roles=()), exc)
        assert len(p.encode_frame(error)) <= 4 + p.DEFAULT_MAX_FRAME_BYTES
        return
    if path[:1] != ["type"]:
        assert message.type == obj["type"]
    dumped = message.model_dump()
    assert _finite(dumped), dumped  # NaN or an infinity never gets through
    assert p.decode_payload(p.encode_payload(message)) == message


# --- a live daemon in a thread ----------------------------------------------------------------


class ThreadedStack:
    """running_stack() in its own thread and event loop, a brain commanding it throughout,
    so a synchronous hypothesis test can talk to it with blocking sockets."""

    def __init__(self) -> None:
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self.path = ""
        self.daemon: Any = None
        self.answers: list[Any] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="stack", daemon=True)

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported by stop()
            self.error = exc
            self.ready.set()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with running_stack(scripted_brain=True) as stack:
            brain = await ready_brain(stack)
            commander = Commander(brain_channel(brain), rate_hz=20.0).start()
            self.path, self.daemon = stack.control_path, stack.daemon
            self.ready.set()
            await self._stop.wait()
            self.answers = await commander.finish()
            await assert_comes_to_rest(stack)

    def start(self) -> ThreadedStack:
        self._thread.start()
        assert self.ready.wait(WAIT_S * 2), "the daemon did not start"
        if self.error is not None:
            raise self.error
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(WAIT_S * 2)
        assert not self._thread.is_alive(), "the daemon's thread did not stop"
        if self.error is not None:
            raise self.error


@pytest.fixture(scope="module")
def threaded_stack() -> Iterator[ThreadedStack]:
    stack = ThreadedStack().start()
    try:
        yield stack
    finally:
        stack.stop()
    assert stack.answers  # the brain commanded throughout: every command answered, in order


def _connect(path: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(WAIT_S)
    sock.connect(path)
    return sock


def _read_until(sock: socket.socket, decoder: FrameDecoder, kind: type) -> Any:
    """Frames from ``sock`` until a message of ``kind`` (Telemetry in between skipped)."""
    while True:
        message = decoder.next_message()
        if isinstance(message, kind):
            return message
        if message is None:
            data = sock.recv(65536)
            assert data, f"the daemon closed before a {kind.__name__}"
            decoder.feed(data)


def _hello(sock: socket.socket, session: Session, decoder: FrameDecoder) -> None:
    sock.sendall(p.encode_frame(session.hello()))
    _read_until(sock, decoder, p.Hello)


@settings(
    max_examples=10,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    data=st.binary(min_size=1, max_size=4096)
    | st.lists(st.binary(max_size=50), min_size=1, max_size=30).map(
        lambda ps: b"".join(len(x).to_bytes(4, "big") + x for x in ps)
    ),
    after_hello=st.booleans(),
)
def test_random_bytes_on_the_control_socket_leave_the_daemon_serving(
    threaded_stack, data, after_hello
) -> None:
    with contextlib.closing(_connect(threaded_stack.path)) as hostile:
        if after_hello:
            _hello(hostile, Session("control", 0, ("robot",)), FrameDecoder())
        with contextlib.suppress(OSError):  # the daemon may close first
            hostile.sendall(data)
    with contextlib.closing(_connect(threaded_stack.path)) as client:
        session = Session("control", 0, ("robot",))
        decoder = FrameDecoder()
        _hello(client, session, decoder)
        client.sendall(p.encode_frame(p.StatusRequest(seq=session.next_seq())))
        status = _read_until(client, decoder, p.Status)
        assert status.mode != "fault" and status.links["brain"] == "up"
    assert threaded_stack.daemon.core.counters.faults == 0
