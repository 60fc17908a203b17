"""Pre-shared-key authentication (PROTOCOL.md §9), sans-IO: tags, nonces, replays, key files."""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol as p
from protocol import auth_vectors
from protocol._auth import FRAME_LABEL, HELLO_LABEL, LinkAuth, frame_key

SPEC = Path(p.__file__).with_name("PROTOCOL.md").read_text(encoding="utf-8")
KEY = bytes(range(100, 132))
OTHER_KEY = bytes(range(1, 33))


def body(frame: bytes) -> bytes:
    """The payload of one frame (what Session.read takes): without the length prefix."""
    (length,) = struct.unpack_from(">I", frame)
    assert length == len(frame) - 4
    return frame[4:]


def pair(
    robot_key: bytes | None = KEY, brain_key: bytes | None = KEY
) -> tuple[p.Session, p.Session]:
    """A robot and a brain session after a successful Hello exchange."""
    robot = p.Session("robot", 3, accept_roles=("brain",), key=robot_key)
    brain = p.Session("brain", 3, accept_roles=("robot",), key=brain_key)
    robot_hello = robot.frame(robot.hello())
    brain_hello = brain.frame(brain.hello())
    assert robot.check_hello(robot.read(body(brain_hello))) is None
    assert brain.check_hello(brain.read(body(robot_hello))) is None
    return robot, brain


def halt(session: p.Session) -> bytes:
    return session.frame(p.Halt(seq=session.next_seq(), stamp_s=1.0))


def test_a_good_frame_verifies_both_ways_and_carries_its_tag_as_a_trailer():
    robot, brain = pair()
    frame = halt(brain)
    plain = p.encode_frame(p.Halt(seq=1, stamp_s=1.0))
    assert len(frame) == len(plain) + p.TAG_BYTES
    assert body(frame)[: -p.TAG_BYTES] == plain[4:]  # the map is unchanged
    assert robot.read(body(frame)) == p.Halt(seq=1, stamp_s=1.0)
    ack = robot.frame(p.Ack(seq=robot.next_seq(), in_reply_to=1))
    assert brain.read(body(ack)) == p.Ack(seq=1, in_reply_to=1)


def test_flipping_any_bit_of_the_map_or_the_tag_fails_and_changes_nothing():
    robot, brain = pair()
    frame = body(halt(brain))
    for bit in range(len(frame) * 8):
        altered = bytearray(frame)
        altered[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(p.AuthFailed):
            robot.read(bytes(altered))
    assert robot.read(frame).type == "Halt"  # the failures left the state as it was


def test_a_changed_length_prefix_never_delivers_the_frame():
    robot, brain = pair()
    frame = halt(brain)
    for bit in range(32):
        altered = bytearray(frame)
        altered[bit // 8] ^= 1 << (bit % 8)
        decoder = p.FrameDecoder()
        decoder.feed(bytes(altered))
        try:
            payload = decoder.next_payload()
        except p.FrameTooLarge:
            continue
        if payload is None:  # waits for bytes that never come
            continue
        with pytest.raises(p.AuthFailed):
            robot.read(payload)


def test_a_replayed_or_older_seq_is_refused_and_gaps_are_allowed():
    robot, brain = pair()
    first = body(halt(brain))  # seq 1
    assert robot.read(first).seq == 1
    with pytest.raises(p.AuthFailed, match="replayed or out of order"):
        robot.read(first)
    skipped = body(halt(brain))  # seq 2, never delivered (dropped by a full queue)
    third = body(halt(brain))
    assert robot.read(third).seq == 3
    with pytest.raises(p.AuthFailed):
        robot.read(skipped)  # older than the last accepted


def test_seq_order_wraps_and_a_connection_ends_before_old_seqs_come_after_again():
    auth = LinkAuth(KEY, "robot")
    auth.establish("brain", bytes(16), 2**32 - 2)
    auth.accept_seq(2**32 - 1)
    auth.accept_seq(0)  # wrapped: still after
    auth.accept_seq(5)
    with pytest.raises(p.AuthFailed):
        auth.accept_seq(2**32 - 1)
    auth.accept_seq(5 + 2**30)  # each step < 2**31 ...
    auth.accept_seq(5 + 2**31 - 8)  # ... total advance 2**31 - 1 since the Hello
    with pytest.raises(p.AuthFailed, match="used its"):
        auth.accept_seq(5 + 2**31 - 7)  # the total would reach 2**31: reconnect


def test_a_frame_from_the_other_direction_or_another_connection_fails():
    robot, _brain = pair()
    own = halt(robot)  # reflected back to its sender
    with pytest.raises(p.AuthFailed):
        robot.read(body(own))
    _other_robot, other_brain = pair()
    with pytest.raises(p.AuthFailed):
        robot.read(body(halt(other_brain)))  # same key, other nonces


def test_a_different_key_fails_at_the_hello():
    robot = p.Session("robot", 3, accept_roles=("brain",), key=KEY)
    brain = p.Session("brain", 3, accept_roles=("robot",), key=OTHER_KEY)
    with pytest.raises(p.AuthFailed, match="does not verify") as caught:
        robot.read(body(brain.frame(brain.hello())))
    assert caught.value.fatal and caught.value.code == "auth_failed"
    assert not robot.up


def test_a_peer_without_a_key_is_told_so_both_ways():
    keyed = p.Session("robot", 3, accept_roles=("brain",), key=KEY)
    plain = p.Session("brain", 3, accept_roles=("robot",))
    with pytest.raises(p.AuthRequired, match="carries no authentication"):
        keyed.read(body(plain.frame(plain.hello())))
    with pytest.raises(p.MalformedPayload, match="this side has no key"):
        plain.read(body(keyed.frame(keyed.hello())))


def test_a_refusal_before_the_handshake_is_untagged_and_only_reported():
    keyed = p.Session("robot", 3, accept_roles=("brain",), key=KEY)
    refusal = keyed.frame(keyed.error("auth_required", "no key"))
    assert refusal[4:] == p.encode_payload(p.Error(seq=0, code="auth_required", reason="no key"))
    robot, brain = pair()
    untagged = brain.error("unexpected_role", "go away", in_reply_to=0)
    with pytest.raises(p.AuthFailed) as caught:
        robot.read(p.encode_payload(untagged))  # after the handshake: never taken
    assert caught.value.peer_error == untagged


def test_a_hello_without_nonce_or_with_the_receivers_own_nonce_is_refused():
    robot = p.Session("robot", 3, accept_roles=("brain",), key=KEY)
    mirror = p.Session("brain", 3, accept_roles=("robot",), key=KEY, nonce=robot.hello().auth)
    with pytest.raises(p.AuthFailed, match="own nonce"):
        robot.read(body(mirror.frame(mirror.hello())))
    bare = p.encode_payload(p.Hello(seq=0, version=1, role="brain", robot_id=3))
    tag = hmac.new(KEY, HELLO_LABEL + bare, hashlib.sha256).digest()
    with pytest.raises(p.AuthFailed, match="16-byte nonce"):
        robot.read(bare + tag)


def test_check_hello_refuses_a_hello_that_was_not_verified():
    robot = p.Session("robot", 3, accept_roles=("brain",), key=KEY)
    forged = p.Hello(seq=0, version=1, role="brain", robot_id=3, auth=bytes(16))
    error = robot.check_hello(forged)
    assert error is not None and error.code == "auth_failed" and not robot.up


def test_sessions_without_keys_are_the_plain_codec():
    robot, brain = pair(None, None)
    frame = halt(brain)
    assert frame == p.encode_frame(p.Halt(seq=1, stamp_s=1.0))
    assert robot.read(body(frame)).type == "Halt"
    assert robot.read(body(frame)).type == "Halt"  # no replay rule without a key


def test_the_tag_counts_against_the_frame_size_limit():
    _robot, brain = pair()
    limits = p.CodecLimits(max_frame_bytes=len(p.encode_payload(p.Halt(seq=1, stamp_s=1.0))))
    with pytest.raises(p.FrameTooLarge):
        brain.frame(p.Halt(seq=1, stamp_s=1.0), limits)


def test_the_spec_formulas_give_the_implementations_tags():
    robot, brain = pair()
    robot_nonce, brain_nonce = brain.peer.auth, robot.peer.auth
    k_brain = hmac.new(
        KEY, FRAME_LABEL + b"brain\x00" + brain_nonce + robot_nonce, hashlib.sha256
    ).digest()
    assert k_brain == frame_key(KEY, "brain", brain_nonce, robot_nonce)
    frame = body(halt(brain))
    assert frame[-32:] == hmac.new(k_brain, frame[:-32], hashlib.sha256).digest()
    assert FRAME_LABEL == b"racbot/1 frames\x00" and HELLO_LABEL == b"racbot/1 hello\x00"


def test_the_spec_documents_the_auth_codes_and_embeds_current_vectors():
    section = SPEC[SPEC.index("## 9. Authentication") :]
    listed = set(re.findall(r"^\| `(\w+)` \| yes", section, re.MULTILINE))
    assert listed == set(p.AUTH_ERROR_CODES) == {"auth_required", "auth_failed"}
    assert auth_vectors.render_markdown() in SPEC
    assert all(cls.fatal for cls in p.AUTH_ERROR_CLASSES)


# --- properties -------------------------------------------------------------------------------

messages = st.one_of(
    st.builds(
        p.SetVelocity,
        seq=st.just(0),
        stamp_s=st.floats(0.0, 1e6),
        angle_rad=st.floats(-6.28, 6.28),
        speed_mps=st.floats(0.0, 10.0),
    ),
    st.builds(p.Kick, seq=st.just(0), stamp_s=st.floats(0.0, 1e6), power=st.floats(0.0, 1.0)),
    st.builds(
        p.Error,
        seq=st.just(0),
        code=st.text("abcdefgh_", min_size=1, max_size=64),
        reason=st.text(max_size=200),
    ),
)
keys = st.binary(min_size=p.KEY_MIN_BYTES, max_size=96)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    batch=st.lists(messages, min_size=1, max_size=5),
    key=keys,
    other=keys,
    flip=st.integers(min_value=0),
)
def test_random_messages_verify_with_the_key_only_and_no_bit_can_change(batch, key, other, flip):
    robot, brain = pair(key, key)
    frames = [brain.frame(m.model_copy(update={"seq": brain.next_seq()})) for m in batch]
    stranger = p.Session("robot", 3, accept_roles=("brain",), key=other)
    stranger_hello = brain.frame(
        p.Hello(seq=0, version=1, role="brain", robot_id=3, auth=b"x" * 16)
    )
    if other != key:
        with pytest.raises(p.AuthFailed):
            stranger.read(body(stranger_hello))
    last = body(frames[-1])
    altered = bytearray(last)
    bit = flip % (len(altered) * 8)
    altered[bit // 8] ^= 1 << (bit % 8)
    for frame, message in zip(frames[:-1], batch, strict=False):
        assert robot.read(body(frame)).model_copy(update={"seq": 0}) == message
    with pytest.raises(p.AuthFailed):
        robot.read(bytes(altered))
    assert robot.read(last).model_copy(update={"seq": 0}) == batch[-1]
    with pytest.raises(p.AuthFailed):  # and never twice
        robot.read(last)


# --- key files --------------------------------------------------------------------------------


def test_a_key_file_round_trips_with_mode_0600(tmp_path):
    path = tmp_path / "racbot.key"
    key = p.write_key_file(path)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert p.load_key_file(path) == key and len(key) == 32
    path.write_text("  " + key.hex()[:32] + "\n" + key.hex()[32:].upper() + "\n")
    assert p.load_key_file(path) == key  # whitespace and case do not matter


@pytest.mark.parametrize(
    ("content", "mode", "message"),
    [
        ("ab" * 32, 0o644, "other users can read"),
        ("ab" * 32, 0o602, "other users can read or change"),
        ("ab" * 31, 0o600, "at least 32"),
        ("not hex at all, really not" * 3, 0o600, "hexadecimal"),
        (None, 0o600, "cannot read key file"),
    ],
)
def test_a_bad_key_file_is_a_clear_error(tmp_path, content, mode, message):
    path = tmp_path / "racbot.key"
    if content is not None:
        path.write_text(content)
        path.chmod(mode)
    with pytest.raises(p.KeyFileError, match=message):
        p.load_key_file(path)


def test_a_directory_is_not_a_key_file(tmp_path):
    tmp_path.chmod(0o700)
    with pytest.raises(p.KeyFileError, match="not a regular file"):
        p.load_key_file(tmp_path)
