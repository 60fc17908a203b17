"""The one link-URL parser: any peer an operator configures, refused input says what and why."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol import LinkUrl, parse_link_url


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("tcp://127.0.0.1:7410", LinkUrl("tcp", "127.0.0.1", 7410)),
        ("udp://127.0.0.1:7411", LinkUrl("udp", "127.0.0.1", 7411)),
        ("tcp://[::1]:7410", LinkUrl("tcp", "::1", 7410)),
        (" TCP://127.0.0.2:1 ", LinkUrl("tcp", "127.0.0.2", 1)),
        ("tcp://192.168.10.2:7410", LinkUrl("tcp", "192.168.10.2", 7410)),
        ("tcp://[2001:DB8::7]:7410", LinkUrl("tcp", "2001:db8::7", 7410)),
        ("tcp://Brain.Team.LAN:7410", LinkUrl("tcp", "brain.team.lan", 7410)),
        ("tcp://brain-1:7410", LinkUrl("tcp", "brain-1", 7410)),
        ("udp://239.255.74.11:7411", LinkUrl("udp", "239.255.74.11", 7411)),
        ("udp://[ff02::74]:7411", LinkUrl("udp", "ff02::74", 7411)),
    ],
)
def test_accepts_literals_and_names_and_round_trips(text, expected):
    url = parse_link_url(text)
    assert url == expected
    assert parse_link_url(str(url)) == url


@pytest.mark.parametrize(
    ("text", "loopback", "multicast"),
    [
        ("tcp://127.0.0.1:1", True, False),
        ("tcp://127.3.2.1:1", True, False),
        ("tcp://[::1]:1", True, False),
        ("tcp://localhost:1", True, False),
        ("tcp://robot.localhost:1", True, False),
        ("tcp://10.0.0.1:1", False, False),
        ("tcp://brain.lan:1", False, False),
        ("tcp://localhost.example:1", False, False),
        ("udp://239.1.2.3:1", False, True),
    ],
)
def test_loopback_and_multicast_are_told_apart(text, loopback, multicast):
    url = parse_link_url(text)
    assert url.is_loopback is loopback
    assert url.is_multicast is multicast


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("http://127.0.0.1:7410", "scheme 'http' is not allowed"),
        ("127.0.0.1:7410", "has no scheme"),
        ("tcp://127.0.0.1", "has no port"),
        ("tcp://127.0.0.1:", "has no port"),
        ("udp://[::1]", "has no port"),
        ("tcp://:7410", "has no host"),
        ("tcp://127.0.0.1:http", "'http' is not a number"),
        ("tcp://127.0.0.1:70000", "70000 is not in 1 .. 65535"),
        ("tcp://127.0.0.1:0", "0 is not in 1 .. 65535"),
        ("tcp://::1:7410", "IPv6 address must be in brackets"),
        ("tcp://[127.0.0.1]:7410", "brackets are for IPv6"),
        ("tcp://[::1:7410", "brackets are for IPv6"),
        ("tcp://[brain]:7410", "brackets are for IPv6"),
        ("tcp://127.0.0.1:7410/brain", "no path"),
        ("tcp://127.0.0.1:7410?x=1", "no path"),
        ("tcp://user@127.0.0.1:7410", "a user is not allowed"),
        ("tcp://0.0.0.0:7410", "the unspecified address"),
        ("tcp://brain_1:7410", "nor a valid host name"),
        ("tcp://-brain:7410", "nor a valid host name"),
        ("tcp://999.1.1.1:7410", "not a valid IPv4 address"),
        ("tcp://239.1.2.3:7410", "only udp:// can join one"),
    ],
)
def test_refuses_with_what_and_why(text, reason):
    with pytest.raises(ValueError, match=r"links\.brain_url") as info:
        parse_link_url(text, field="links.brain_url")
    assert reason in str(info.value)


def test_a_scheme_outside_the_allowed_ones_is_refused():
    with pytest.raises(ValueError, match="scheme 'udp' is not allowed: expected tcp://"):
        parse_link_url("udp://127.0.0.1:7410", schemes=("tcp",))


@given(st.text(max_size=40))
def test_any_text_parses_or_raises_value_error(text):
    try:
        url = parse_link_url(text)
    except ValueError:
        return
    assert 1 <= url.port <= 65535
    assert parse_link_url(str(url)) == url


def test_a_multicast_group_is_a_group_literal_in_canonical_form():
    from protocol import multicast_group

    assert multicast_group(" 239.255.74.11 ") == "239.255.74.11"
    assert multicast_group("FF02::74") == "ff02::74"
    with pytest.raises(ValueError, match="not a multicast group"):
        multicast_group("10.0.0.1", field="--multicast")
    with pytest.raises(ValueError, match="not an IP address"):
        multicast_group("vision.lan")
