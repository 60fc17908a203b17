"""Link URLs: ``tcp://HOST:PORT`` and ``udp://HOST:PORT``, the one parser of the project.

Every peer address of the project is written this way: the daemon's ``links.brain_url`` and
``links.vision_url``, the simulator's ``sim.truth_url``, the fake services' ``--truth``.
HOST is an IPv4 literal, an IPv6 literal in brackets, or a host name. A name is kept as a
name: the connecting side resolves it at every connection attempt (a DHCP change on the
team's network is picked up by the next reconnection), so nothing here does I/O.

:meth:`LinkUrl.is_loopback` says whether the peer is certainly on this machine: a loopback
literal (127.0.0.0/8, ::1) or ``localhost`` (RFC 6761 reserves it and its subdomains for
loopback). Any other name counts as off-host, since what it resolves to is not known until
it is resolved. The daemon requires authentication for an off-host link (README,
"Running on the team's network").
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from typing import Literal, cast
from urllib.parse import urlsplit

__all__ = ["LinkUrl", "Scheme", "multicast_group", "parse_link_url"]

Scheme = Literal["tcp", "udp"]

_LABEL = re.compile(r"(?!-)[a-z0-9-]{1,63}(?<!-)")
"""One label of a host name (RFC 1123: letters, digits, hyphens, not at either end)."""


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """Where a link connects (or a service listens): ``scheme://host:port``."""

    scheme: Scheme
    host: str
    """IP literal (IPv6 without brackets) or a lower-case host name."""
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"

    @property
    def address(self) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
        """The host as an IP address; None for a host name."""
        try:
            return ipaddress.ip_address(self.host)
        except ValueError:
            return None

    @property
    def is_loopback(self) -> bool:
        """True when the peer is certainly on this machine (loopback literal or localhost)."""
        address = self.address
        if address is not None:
            return address.is_loopback
        return self.host == "localhost" or self.host.endswith(".localhost")

    @property
    def is_multicast(self) -> bool:
        """True for a multicast group literal (224.0.0.0/4, ff00::/8)."""
        address = self.address
        return address is not None and address.is_multicast


def parse_link_url(
    text: str, *, schemes: tuple[Scheme, ...] = ("tcp", "udp"), field: str = "link URL"
) -> LinkUrl:
    """Parse ``tcp://HOST:PORT`` or ``udp://HOST:PORT``; raise ValueError saying what and why.

    ``field`` names the setting in the message (``links.brain_url``). PORT is 1 .. 65535.
    Nothing but scheme, host and port is allowed (no user, path, query or fragment). A
    multicast group is accepted only for udp.
    """
    raw = text.strip()
    where = f"{field} {text!r}"
    form = " or ".join(f"{scheme}://HOST:PORT" for scheme in schemes)
    if "://" not in raw:
        raise ValueError(f"{where} has no scheme: expected {form}, e.g. tcp://192.168.1.10:7410")
    try:
        parts = urlsplit(raw)
    except ValueError as exc:  # brackets: '[' without ']', or not an IPv6 address inside
        raise ValueError(f"{where}: {exc} (brackets are for IPv6 addresses only)") from None
    scheme = parts.scheme.lower()
    if scheme not in schemes:
        raise ValueError(f"{where}: scheme {scheme or '(none)'!r} is not allowed: expected {form}")
    netloc = parts.netloc
    if "@" in netloc:
        raise ValueError(f"{where}: a user is not allowed: only {scheme}://HOST:PORT")
    if parts.path or parts.query or parts.fragment or raw.endswith(("?", "#")):
        raise ValueError(f"{where}: only {scheme}://HOST:PORT is allowed (no path or query)")
    bracketed = netloc.startswith("[")
    if bracketed:
        end = netloc.find("]")
        if end < 0:
            raise ValueError(f"{where}: '[' without ']' around an IPv6 address")
        host, after = netloc[1:end], netloc[end + 1 :]
    else:
        if netloc.count(":") > 1:
            raise ValueError(
                f"{where}: an IPv6 address must be in brackets, e.g. {scheme}://[::1]:7410"
            )
        host, colon, port_text = netloc.partition(":")
        after = colon + port_text
    if not host:
        raise ValueError(f"{where} has no host: expected {form}")
    if not after.startswith(":") or after == ":":
        raise ValueError(f"{where} has no port: expected {scheme}://HOST:PORT")
    port_text = after[1:]
    if not (port_text.isascii() and port_text.isdigit()) or len(port_text) > 5:
        raise ValueError(f"{where}: port {port_text!r} is not a number in 1 .. 65535")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise ValueError(f"{where}: port {port} is not in 1 .. 65535")
    url = LinkUrl(cast(Scheme, scheme), _check_host(host, bracketed, where), port)
    if url.is_multicast and scheme != "udp":
        raise ValueError(f"{where}: {url.host} is a multicast group; only udp:// can join one")
    return url


def _check_host(host: str, bracketed: bool, where: str) -> str:
    """The host in canonical form: an IP literal, or a valid lower-case host name."""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        address = None
    if address is not None:
        if address.is_unspecified:
            raise ValueError(f"{where}: {host} is not a peer's address (the unspecified address)")
        if bracketed != (address.version == 6):
            raise ValueError(f"{where}: brackets are for IPv6 addresses only, and IPv6 needs them")
        return str(address)
    if bracketed:
        raise ValueError(f"{where}: [{host}] is not an IPv6 address")
    name = host.lower().removesuffix(".")
    labels = name.split(".")
    if len(name) > 253 or not all(_LABEL.fullmatch(label) for label in labels):
        raise ValueError(
            f"{where}: {host!r} is neither an IP address nor a valid host name (letters, "
            "digits and hyphens in dot-separated labels of at most 63)"
        )
    if labels[-1].isdigit():
        raise ValueError(f"{where}: {host!r} is not a valid IPv4 address")
    return name


def multicast_group(text: str, *, field: str = "multicast group") -> str:
    """``text`` as a canonical multicast group literal (224.0.0.0/4, ff00::/8); ValueError."""
    try:
        address = ipaddress.ip_address(text.strip())
    except ValueError:
        raise ValueError(f"{field} {text!r} is not an IP address") from None
    if not address.is_multicast:
        raise ValueError(f"{field} {text!r} is not a multicast group (224.0.0.0/4 or ff00::/8)")
    return str(address)
