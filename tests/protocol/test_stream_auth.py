"""Authenticated UDP vision, sans-IO: stream keys, answers bound to the robot's nonce, replays."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol import PROTOCOL_VERSION, AuthFailed, Hello
from protocol._codec import encode_payload
from protocol._stream_auth import (
    REPLAY_WINDOW,
    ReplayWindow,
    StreamPublisher,
    StreamSubscriber,
)

KEY = bytes(range(40, 72))
OTHER_KEY = bytes(range(100, 132))


def _answer(vision: StreamPublisher, robot_nonce: bytes) -> bytes:
    hello = Hello(seq=0, version=PROTOCOL_VERSION, role="vision", robot_id=3, auth=vision.nonce)
    return vision.seal_answer(encode_payload(hello), robot_nonce)


def test_a_frame_verifies_only_after_an_answer_to_our_current_nonce():
    vision, robot = StreamPublisher(KEY), StreamSubscriber(KEY)
    frame = vision.seal(b"\x81\xa1a\x01")
    with pytest.raises(AuthFailed, match="no stream key"):
        robot.open(frame)
    answer = _answer(vision, robot.nonce)
    robot.open_answer(answer)
    assert robot.adopt(vision.nonce) is True
    assert robot.open(frame) == b"\x81\xa1a\x01"
    assert robot.adopt(vision.nonce) is False  # the same stream: nothing changes


def test_a_restarted_vision_is_adopted_and_an_old_answer_never_brings_the_old_stream_back():
    robot = StreamSubscriber(KEY)
    first = StreamPublisher(KEY)
    first_answer = _answer(first, robot.nonce)
    robot.open_answer(first_answer)
    robot.adopt(first.nonce)
    second = StreamPublisher(KEY)  # the service restarted: a new stream nonce
    with pytest.raises(AuthFailed, match="stream key"):
        robot.open(second.seal(b"\x80"))
    second_answer = _answer(second, robot.nonce)
    robot.open_answer(second_answer)
    assert robot.adopt(second.nonce) is True
    with pytest.raises(AuthFailed, match="older Hello"):
        robot.open_answer(first_answer)  # recorded earlier: bound to a nonce we dropped
    with pytest.raises(AuthFailed):
        robot.open(first.seal(b"\x80"))


def test_a_second_answer_to_the_same_hello_opens_only_as_a_repeat():
    vision, robot = StreamPublisher(KEY), StreamSubscriber(KEY)
    answer = _answer(vision, robot.nonce)
    robot.open_answer(answer)
    robot.adopt(vision.nonce)
    with pytest.raises(AuthFailed, match="older Hello"):
        robot.open_answer(answer)  # our nonce moved on
    assert robot.open_repeated_answer(answer) == answer[:-32]
    restarted = StreamPublisher(KEY)
    robot.open_answer(_answer(restarted, robot.nonce))
    robot.adopt(restarted.nonce)
    with pytest.raises(AuthFailed, match="adopted stream"):
        robot.open_repeated_answer(answer)  # two streams ago: refused


def test_another_key_verifies_nothing():
    vision, robot = StreamPublisher(OTHER_KEY), StreamSubscriber(KEY)
    with pytest.raises(AuthFailed, match="does not verify"):
        robot.open_answer(_answer(vision, robot.nonce))
    assert StreamPublisher(KEY).open_hello(robot.seal_hello(b"\x80")) == b"\x80"
    with pytest.raises(AuthFailed, match="another key"):
        StreamPublisher(OTHER_KEY).open_hello(robot.seal_hello(b"\x80"))


def test_an_altered_frame_or_a_short_one_is_refused():
    vision, robot = StreamPublisher(KEY), StreamSubscriber(KEY)
    robot.adopt(vision.nonce)
    frame = bytearray(vision.seal(b"\x81\xa1a\x01"))
    frame[2] ^= 1
    with pytest.raises(AuthFailed):
        robot.open(bytes(frame))
    with pytest.raises(AuthFailed, match="cannot hold"):
        robot.open(b"\x00" * 32)


def test_the_window_takes_late_frames_once_and_refuses_duplicates_and_old_ones():
    window = ReplayWindow(REPLAY_WINDOW)
    for seq in (10, 12, 11, 40):
        window.accept(seq)
    for seq in (10, 11, 12, 40):
        with pytest.raises(AuthFailed, match="already taken"):
            window.accept(seq)
    window.accept(13)  # late, inside the window, never seen: taken
    with pytest.raises(AuthFailed, match="too old"):
        window.accept(40 - REPLAY_WINDOW)


def test_the_window_wraps_at_2_32():
    window = ReplayWindow()
    window.accept(2**32 - 2)
    window.accept(1)  # 3 ahead across the wrap
    window.accept(2**32 - 1)  # late but inside
    with pytest.raises(AuthFailed):
        window.accept(2**32 - 2)


@given(st.lists(st.integers(0, 200), min_size=1, max_size=300))
def test_each_seq_is_taken_at_most_once_and_never_far_behind_the_newest(seqs):
    window = ReplayWindow(16)
    taken: list[int] = []
    for seq in seqs:
        try:
            window.accept(seq)
        except AuthFailed:
            continue
        taken.append(seq)
        assert seq > max(taken[:-1], default=-1) - 16
    assert len(taken) == len(set(taken))


@given(st.permutations(list(range(1, REPLAY_WINDOW))))
def test_any_reordering_within_the_window_is_taken_whole(order):
    window = ReplayWindow()
    window.accept(REPLAY_WINDOW)  # the newest arrives first, the 63 before it in any order
    for seq in order:
        window.accept(seq)
    with pytest.raises(AuthFailed):
        window.accept(0)  # 64 behind: outside
