"""The Hello exchange as a sans-IO state machine (protocol.Connection, PROTOCOL.md §6, §9).

Two machines talk through bytes only (their ``data_to_send`` fed to the other's decoder):
who says Hello when, what each side refuses and sends, which events come, and, by
hypothesis, that no order of frames brings a connection up without a valid Hello.
"""

from __future__ import annotations

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import protocol as p

KEY = bytes(range(100, 132))
OTHER_KEY = bytes(range(1, 33))
ROBOT_ID = 3


def payloads(data: bytes) -> list[bytes]:
    """The payloads of the frames in ``data`` (what a FrameDecoder yields)."""
    decoder = p.FrameDecoder()
    decoder.feed(data)
    out = []
    while (payload := decoder.next_payload()) is not None:
        out.append(bytes(payload))
    return out


def plain(data: bytes) -> list[p.Message]:
    """The frames of ``data`` decoded without a key (tags cut off when present)."""
    out = []
    for payload in payloads(data):
        try:
            out.append(p.decode_payload(payload))
        except p.MalformedPayload:
            out.append(p.decode_payload(payload[: -p.TAG_BYTES]))
    return out


def deliver(data: bytes, to: p.Connection) -> list[p.StreamEvent]:
    """Every frame of ``data`` fed to ``to``; all the events."""
    events: list[p.StreamEvent] = []
    for payload in payloads(data):
        events += to.receive_payload(payload)
    return events


def robot(key: bytes | None = None, role: str = "brain") -> p.Connection:
    return p.Connection(p.Session("robot", ROBOT_ID, accept_roles={role}, key=key))


def brain(key: bytes | None = None, **kwargs: object) -> p.Connection:
    session = p.Session("brain", 0, accept_roles={"robot"}, key=key)
    return p.Connection(session, echo_robot_id=True, **kwargs)  # type: ignore[arg-type]


def kinds(events: list[p.StreamEvent]) -> list[str]:
    return [type(event).__name__ for event in events]


@pytest.mark.parametrize("key", [None, KEY], ids=["plain", "authenticated"])
def test_a_robot_and_an_echoing_brain_come_up_and_then_exchange_messages(key) -> None:
    r, b = robot(key), brain(key)
    assert b.initiate() == b""  # a brain waits for the robot's Hello (§6)
    hello = r.initiate()
    assert r.hello_seq == 0 and r.state is p.ConnectionState.AWAITING_HELLO
    events = deliver(hello, b)
    assert kinds(events) == ["HelloAccepted"] and b.up
    answer = b.data_to_send()
    [brain_hello] = plain(answer)
    assert isinstance(brain_hello, p.Hello) and brain_hello.robot_id == ROBOT_ID  # echoed
    assert kinds(deliver(answer, r)) == ["HelloAccepted"] and r.up
    assert r.peer is not None and r.peer.role == "brain"
    events = deliver(b.send(p.Halt(seq=0, stamp_s=1.0)), r)
    assert events == [p.MessageReceived(p.Halt(seq=1, stamp_s=1.0))]
    assert r.data_to_send() == b""  # nothing to answer on its own


def test_a_robot_does_not_echo_the_peers_id() -> None:
    with pytest.raises(ValueError, match="id of its own"):
        p.Connection(p.Session("robot", ROBOT_ID, accept_roles={"brain"}), echo_robot_id=True)


def test_an_error_instead_of_the_peers_hello_is_its_refusal_and_is_never_answered() -> None:
    r = robot()
    r.initiate()
    busy = p.encode_frame(p.Error(seq=0, code="busy", reason="another robot has this slot"))
    events = deliver(busy, r)
    assert kinds(events) == ["PeerRefused", "Closed"]
    refused, closed = events
    assert isinstance(refused, p.PeerRefused) and (refused.code, refused.untagged) == (
        "busy",
        False,
    )
    assert not refused.auth
    assert isinstance(closed, p.Closed) and closed.reason.startswith("refused by the peer: busy")
    assert r.data_to_send() == b"" and r.state is p.ConnectionState.CLOSED


def test_a_refusal_after_the_peers_hello_answers_our_hello_and_closes() -> None:
    r, b = robot(), brain(admit=lambda hello: ("out_of_range", "not one of ours"))
    deliver(r.initiate(), b)
    events = deliver(b.data_to_send(), r)  # the brain's Hello, then its refusal
    assert kinds(events) == ["HelloAccepted", "PeerRefused", "Closed"]
    refusal = events[1]
    assert isinstance(refusal, p.PeerRefused)
    assert (refusal.code, refusal.error.in_reply_to) == ("out_of_range", r.hello_seq)
    assert r.state is p.ConnectionState.CLOSED and r.data_to_send() == b""


def test_an_admission_refusal_is_sent_after_our_hello_in_reply_to_the_peers() -> None:
    b = brain(admit=lambda hello: ("out_of_range", f"robot {hello.robot_id} is not taken"))
    events = deliver(robot().initiate(), b)
    assert kinds(events) == ["WeRefused", "Closed"]
    sent = plain(b.data_to_send())
    assert [type(m).__name__ for m in sent] == ["Hello", "Error"]
    error = sent[1]
    assert isinstance(error, p.Error) and error.code == "out_of_range" and error.in_reply_to == 0
    assert error.reason == f"robot {ROBOT_ID} is not taken"


@pytest.mark.parametrize(
    ("hello", "code"),
    [
        ({"role": "vision"}, "unexpected_role"),
        ({"robot_id": ROBOT_ID + 1}, "out_of_range"),
    ],
)
def test_a_hello_the_robot_does_not_take_is_refused_with_its_code(hello, code) -> None:
    r = robot()
    r.initiate()
    fields = {"seq": 5, "version": p.PROTOCOL_VERSION, "role": "brain", "robot_id": ROBOT_ID}
    frame = p.encode_frame(p.Hello(**{**fields, **hello}))
    events = deliver(frame, r)
    assert kinds(events) == ["WeRefused", "Closed"]
    refused = events[0]
    assert isinstance(refused, p.WeRefused) and refused.code == code
    assert refused.hello is not None and refused.hello.seq == 5
    [error] = plain(r.data_to_send())
    assert isinstance(error, p.Error) and (error.code, error.in_reply_to) == (code, 5)


def test_another_version_is_refused_unsupported_version_first() -> None:
    r = robot()
    r.initiate()
    hello = {"type": "Hello", "seq": 0, "version": 2, "role": "vision", "robot_id": 9}
    events = r.receive_payload(msgpack.packb(hello))
    assert kinds(events) == ["WeRefused", "Closed"]
    refused = events[0]
    assert isinstance(refused, p.WeRefused) and refused.code == "unsupported_version"
    assert isinstance(refused.cause, p.UnsupportedVersion)


@pytest.mark.parametrize("echo", [False, True], ids=["hello-first", "echo"])
def test_no_hello_in_time_is_hello_expected_after_our_own_hello(echo) -> None:
    session = p.Session("brain", 0, accept_roles={"robot"})
    conn = p.Connection(session, echo_robot_id=echo)
    first = conn.initiate()
    events = conn.hello_timeout(5.0)
    assert kinds(events) == ["WeRefused", "Closed"]
    assert isinstance(events[0], p.WeRefused) and events[0].timed_out
    sent = plain(first + conn.data_to_send())
    assert [type(m).__name__ for m in sent] == ["Hello", "Error"]
    error = sent[1]
    assert isinstance(error, p.Error) and error.code == "hello_expected"
    assert (error.seq, error.in_reply_to, error.reason) == (1, None, "no Hello within 5 s")
    assert conn.hello_timeout(5.0) == []  # over: nothing more happens


def test_end_of_stream_and_a_lost_transport_close_with_their_reason() -> None:
    r = robot()
    r.initiate()
    assert r.receive_end() == [p.Closed("closed by the peer during the handshake")]
    assert r.receive_end() == []
    up = robot()
    up.initiate()
    deliver(p.encode_frame(p.Hello(seq=0, version=1, role="brain", robot_id=ROBOT_ID)), up)
    reset = ConnectionResetError("reset by peer")
    [closed] = up.connection_lost(reset)
    assert closed == p.Closed("connection lost: ConnectionResetError: reset by peer", reset)


def test_bad_frames_once_up_are_answered_and_only_a_fatal_one_closes() -> None:
    r, b = robot(KEY), brain(KEY)
    deliver(r.initiate(), b)
    deliver(b.data_to_send(), r)
    assert r.up and b.up
    events = r.receive_error(p.MalformedPayload("not msgpack"))
    assert kinds(events) == ["BadFrame"] and r.up
    answer = r.data_to_send()
    assert [type(e).__name__ for e in deliver(answer, b)] == ["MessageReceived"]  # tagged
    events = r.receive_error(p.FrameTooLarge("4 GiB"))
    assert kinds(events) == ["BadFrame", "Closed"] and r.state is p.ConnectionState.CLOSED
    assert r.data_to_send() != b""  # its answer, sent before closing


def hello_from(key: bytes | None) -> bytes:
    """The Hello frame a brain with ``key`` (and an id of its own) sends at once."""
    return p.Connection(p.Session("brain", ROBOT_ID, accept_roles={"robot"}, key=key)).initiate()


@pytest.mark.parametrize(
    ("ours", "theirs", "code", "cause"),
    [
        (None, KEY, "malformed_payload", p.KeyNeeded),  # a tagged Hello, no key here
        (OTHER_KEY, KEY, "auth_failed", p.AuthFailed),  # another key
        (KEY, None, "auth_required", p.AuthRequired),  # a peer without the key
    ],
    ids=["no-key-here", "wrong-key", "no-key-there"],
)
def test_key_problems_are_typed_refusals_never_text(ours, theirs, code, cause) -> None:
    conn = robot(ours)
    conn.initiate()
    events = deliver(hello_from(theirs), conn)
    assert kinds(events) == ["WeRefused", "Closed"]
    refused = events[0]
    assert isinstance(refused, p.WeRefused) and refused.auth
    assert refused.code == code and isinstance(refused.cause, cause)
    [error] = plain(conn.data_to_send())  # untagged, so a peer without the key reads it
    assert isinstance(error, p.Error) and error.code == code


def test_a_refusal_that_is_no_key_problem_is_not_an_authentication_failure() -> None:
    conn = robot()
    conn.initiate()
    [refused, _closed] = deliver(hello_from(None).replace(b"brain", b"xrain"), conn)
    assert isinstance(refused, p.WeRefused) and not refused.auth


def test_the_peers_untagged_refusal_after_its_hello_is_a_peer_refusal() -> None:
    r, b = robot(KEY), brain(KEY)
    deliver(r.initiate(), b)
    deliver(b.data_to_send(), r)
    refusal = p.Error(seq=1, in_reply_to=r.hello_seq, code="out_of_range", reason="no")
    events = deliver(p.encode_frame(refusal), r)  # untagged: the peer may lack the key (§9)
    assert kinds(events) == ["PeerRefused", "Closed"]
    refused = events[0]
    assert isinstance(refused, p.PeerRefused) and refused.untagged
    assert refused.code == "out_of_range" and isinstance(refused.cause, p.AuthFailed)


def test_after_our_refusal_the_peers_own_refusal_is_still_told() -> None:
    r = robot()
    r.initiate()
    deliver(p.encode_frame(p.Halt(seq=0, stamp_s=0.0)), r)  # refused: hello_expected
    assert r.state is p.ConnectionState.CLOSED
    verdict = p.Error(seq=1, in_reply_to=0, code="hello_expected", reason="yours too")
    assert kinds(deliver(p.encode_frame(verdict), r)) == ["PeerRefused"]
    assert deliver(p.encode_frame(p.Halt(seq=2, stamp_s=0.0)), r) == []


# --- any order of frames ----------------------------------------------------------------------


def hello_payload(role: str, robot_id: int = ROBOT_ID) -> bytes:
    return p.encode_frame(p.Hello(seq=0, version=1, role=role, robot_id=robot_id))[4:]  # type: ignore[arg-type]


VALID_HELLO = hello_payload("brain")
FRAMES = {
    "brain_hello": VALID_HELLO,
    "brain_hello_other_id": hello_payload("brain", ROBOT_ID + 1),
    "robot_hello": hello_payload("robot"),
    "robot_hello_other_id": hello_payload("robot", ROBOT_ID + 1),
    "vision_hello": hello_payload("vision"),
    "hello_version_2": msgpack.packb(
        {"type": "Hello", "seq": 0, "version": 2, "role": "brain", "robot_id": ROBOT_ID}
    ),
    "hello_unknown_key": msgpack.packb(
        {"type": "Hello", "seq": 0, "version": 1, "role": "brain", "robot_id": 3, "x": 1}
    ),
    "halt": p.encode_frame(p.Halt(seq=1, stamp_s=0.0))[4:],
    "ack": p.encode_frame(p.Ack(seq=1, in_reply_to=0))[4:],
    "refusal": p.encode_frame(p.Error(seq=1, in_reply_to=0, code="busy", reason="x"))[4:],
    "error": p.encode_frame(p.Error(seq=1, code="x", reason="y"))[4:],
    "garbage": b"\xc1",
    "not_a_map": msgpack.packb([1, 2]),
}
VALID = {
    # a robot takes a brain for its own id; an echoing brain any robot (it echoes the id)
    False: {FRAMES["brain_hello"]},
    True: {FRAMES["robot_hello"], FRAMES["robot_hello_other_id"]},
}
INPUTS = st.one_of(
    st.sampled_from(sorted(FRAMES)),
    st.sampled_from(["end", "timeout", "lost", "fatal"]),
    st.binary(max_size=40),
)
REFUSAL_CODES = {c.code for c in p.ALL_ERROR_CLASSES} | set(p.SESSION_ERROR_CODES)


def feed(conn: p.Connection, item: str | bytes) -> list[p.StreamEvent]:
    if isinstance(item, bytes):
        return conn.receive_payload(item)
    if item in FRAMES:
        return conn.receive_payload(FRAMES[item])
    if item == "end":
        return conn.receive_end()
    if item == "timeout":
        return conn.hello_timeout(5.0)
    if item == "lost":
        return conn.connection_lost(BrokenPipeError())
    return conn.receive_error(p.FrameTooLarge("too large"))


def payload_of(item: str | bytes) -> bytes | None:
    return item if isinstance(item, bytes) else FRAMES.get(item)


@settings(max_examples=400, deadline=None)
@given(items=st.lists(INPUTS, min_size=1, max_size=12), echo=st.booleans())
def test_no_order_of_frames_brings_a_connection_up_without_a_valid_hello(items, echo) -> None:
    if echo:  # a brain without an id of its own: waits for the robot's Hello, echoes its id
        session = p.Session("brain", 0, accept_roles={"robot"})
    else:
        session = p.Session("robot", ROBOT_ID, accept_roles={"brain"})
    conn = p.Connection(session, echo_robot_id=echo)
    conn.initiate()
    first_valid = payload_of(items[0]) in VALID[echo]
    was_closed = False
    for index, item in enumerate(items):
        events = feed(conn, item)
        accepted = [e for e in events if isinstance(e, p.HelloAccepted)]
        if accepted:  # only ever for a first frame that is a valid Hello
            assert index == 0 and first_valid
        if conn.up:
            assert first_valid
        for event in events:
            if isinstance(event, p.WeRefused):  # typed, with a code of the spec
                assert event.code in REFUSAL_CODES
            elif isinstance(event, p.PeerRefused):
                assert isinstance(event.error, p.Error)
        if was_closed:  # closed is for good, and nothing more is sent
            assert conn.state is p.ConnectionState.CLOSED and not accepted
            assert conn.data_to_send() == b""
        closes = [e for e in events if isinstance(e, p.Closed)]
        assert len(closes) <= 1 and (not closes or events[-1] is closes[0])
        was_closed = conn.state is p.ConnectionState.CLOSED
        conn.data_to_send()


@settings(max_examples=200, deadline=None)
@given(
    forged=st.lists(st.binary(min_size=1, max_size=120), min_size=1, max_size=6),
    with_plain_hello=st.booleans(),
)
def test_without_the_key_no_frame_brings_an_authenticated_connection_up(
    forged, with_plain_hello
) -> None:
    conn = robot(KEY)
    conn.initiate()
    items = ([VALID_HELLO] if with_plain_hello else []) + forged  # untagged or made up
    events: list[p.StreamEvent] = []
    for payload in items:
        events += conn.receive_payload(payload)
        assert not conn.up
    refusals = [e for e in events if isinstance(e, p.HandshakeFailed)]
    assert refusals and all(isinstance(e, p.WeRefused | p.PeerRefused) for e in refusals)
    if with_plain_hello:
        assert isinstance(refusals[0], p.WeRefused) and refusals[0].code == "auth_required"
        assert refusals[0].auth
