"""The brain's sans-IO core: reply matching, timeouts, bounds, admission, percentiles."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import protocol
from racbotd.brain._core import ReplyBook, RobotStats, admit, summarize_ms


def ack(seq: int) -> protocol.Ack:
    return protocol.Ack(seq=0, in_reply_to=seq)


def error(seq: int | None, code: str = "not_localised") -> protocol.Error:
    return protocol.Error(seq=0, in_reply_to=seq, code=code, reason="x")


def status(seq: int) -> protocol.Status:
    return protocol.Status(
        seq=0,
        in_reply_to=seq,
        daemon_version="0",
        uptime_s=1.0,
        mode="idle",
        localised=False,
        links={},
        faults=[],
        counters={},
    )


def book(timeout_s: float = 1.0, max_pending: int = 8) -> ReplyBook[str]:
    return ReplyBook(RobotStats(), reply_timeout_s=timeout_s, max_pending=max_pending)


def test_answers_are_matched_by_in_reply_to_and_counted_by_kind() -> None:
    b = book()
    for seq, kind in ((1, "SetPoint"), (2, "Kick"), (3, "StatusRequest"), (4, "Halt")):
        assert b.sent(seq, kind, 10.0, f"t{seq}") == []
    answer = b.answer(error(2, "kicker_recharging"), 10.004)
    assert answer is not None and answer.pending.token == "t2" and answer.pending.kind == "Kick"
    assert answer.after_s == pytest.approx(0.004)
    assert b.answer(ack(1), 10.01).pending.token == "t1"
    assert b.answer(status(3), 10.02).pending.kind == "StatusRequest"
    assert b.answer(ack(1), 10.03) is None  # answered already: a late duplicate
    assert b.answer(ack(99), 10.03) is None  # names nothing we sent
    assert b.answer(error(None, "malformed_payload"), 10.03) is None  # about a frame of ours
    s = b.stats
    assert (s.commands_sent, s.acked, s.errors, s.status_replies) == (
        4,
        1,
        {"kicker_recharging": 1},
        1,
    )
    assert (s.unmatched_replies, s.peer_errors, s.unanswered, len(b)) == (2, 1, 0, 1)
    assert list(s.reply_samples_ms) == pytest.approx([4.0, 10.0])  # Status not mixed in
    assert s.answered == 3


def test_a_request_times_out_at_its_deadline_oldest_first() -> None:
    b = book(timeout_s=0.5)
    assert b.next_deadline_s() is None
    b.sent(1, "SetVelocity", 1.0, "a")
    b.sent(2, "SetVelocity", 1.2, "b")
    assert b.next_deadline_s() == 1.5
    assert b.expire(1.4999) == []
    assert [p.token for p in b.expire(1.5)] == ["a"]
    assert b.next_deadline_s() == pytest.approx(1.7)
    assert b.answer(ack(1), 1.6) is None  # too late: unmatched, not acked
    assert [p.token for p in b.close()] == ["b"]
    s = b.stats
    assert (s.unanswered, s.acked, s.unmatched_replies, len(b)) == (2, 0, 1, 0)


def test_beyond_max_pending_the_oldest_is_given_up() -> None:
    b = book(max_pending=2)
    b.sent(1, "Halt", 0.0, "a")
    b.sent(2, "Halt", 0.0, "b")
    assert [p.token for p in b.sent(3, "Halt", 0.0, "c")] == ["a"]
    assert [p.token for p in b.sent(3, "Halt", 0.1, "d")] == ["c"]  # a seq come round again
    assert len(b) == 2 and b.stats.unanswered == 2 and b.stats.commands_sent == 4


def test_a_book_takes_only_sane_bounds() -> None:
    with pytest.raises(ValueError):
        ReplyBook(RobotStats(), reply_timeout_s=0.0)
    with pytest.raises(ValueError):
        ReplyBook(RobotStats(), reply_timeout_s=1.0, max_pending=0)


OPS = st.lists(
    st.one_of(
        st.tuples(st.just("send"), st.sampled_from(["SetPoint", "StatusRequest", "Halt"])),
        st.tuples(st.just("ack"), st.integers(0, 40)),
        st.tuples(st.just("error"), st.integers(0, 40)),
        st.tuples(st.just("status"), st.integers(0, 40)),
        st.tuples(st.just("advance"), st.floats(0.0, 0.6)),
        st.tuples(st.just("close"), st.none()),
    ),
    max_size=80,
)


@settings(max_examples=300, deadline=None)
@given(OPS, st.integers(1, 6))
@pytest.mark.slow
def test_every_request_leaves_the_book_exactly_once_and_the_counts_add_up(ops, max_pending):
    """Whatever the robot answers (or not) and whenever: each request is resolved once
    (answer, timeout, eviction or close), the book never exceeds its bound, and
    ``commands_sent == answered + unanswered + pending``."""
    b: ReplyBook[int] = ReplyBook(RobotStats(), reply_timeout_s=1.0, max_pending=max_pending)
    now = 0.0
    seq = 0
    outstanding: set[int] = set()
    resolved: list[int] = []

    def gone(pendings) -> None:
        for p in pendings:
            assert p.token in outstanding
            outstanding.discard(p.token)
            resolved.append(p.token)

    for op, arg in ops:
        if op == "send":
            seq += 1
            gone(b.sent(seq, arg, now, seq))
            outstanding.add(seq)
        elif op == "advance":
            now += arg
            gone(b.expire(now))
        elif op == "close":
            gone(b.close())
        else:
            reply = {"ack": ack, "error": error, "status": status}[op](arg)
            answer = b.answer(reply, now)
            if answer is not None:
                assert answer.pending.seq == arg and answer.after_s < 1.0
                gone([answer.pending])
            else:
                assert arg not in outstanding
        assert len(b) == len(outstanding) <= max_pending
        s = b.stats
        assert s.commands_sent == s.answered + s.unanswered + len(b)
        deadline = b.next_deadline_s()
        assert (deadline is None) == (not outstanding)
    assert len(resolved) == len(set(resolved))


def test_admission_by_id_and_by_place() -> None:
    assert admit(3, accepted=None, connected=[], max_robots=1) is None
    assert "does not match 5" in admit(3, accepted={5}, connected=[], max_robots=4)
    assert "not one of this brain's robots (0, 1)" in admit(
        3, accepted={1, 0}, connected=[], max_robots=4
    )
    assert "at most 2 robots" in admit(3, accepted=None, connected=[0, 1], max_robots=2)
    assert admit(1, accepted=None, connected=[0, 1], max_robots=2) is None  # replaces itself


def test_round_trip_figures_interpolate_between_ranks() -> None:
    empty = summarize_ms([])
    assert empty["count"] == 0 and all(math.isnan(empty[k]) for k in ("p50", "p99", "max"))
    figures = summarize_ms(float(v) for v in range(1, 101))
    assert figures == {"count": 100, "p50": 50.5, "p99": pytest.approx(99.01), "max": 100.0}
    assert RobotStats().reply_ms()["count"] == 0
