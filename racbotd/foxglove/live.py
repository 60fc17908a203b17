"""The live Foxglove view: a Foxglove WebSocket server publishing racbotd's channels.

The daemon's soft side (``foxglove.enabled``) and ``racbot-sim team --foxglove PORT`` run
one :class:`LiveView` each: a server of foxglove-sdk in a :class:`foxglove.Context` of its
own (its channels go to this server only), one set of channels per robot
(:func:`~racbotd.foxglove.messages.channel_specs`, the export's), protobuf encoded, each
channel's schema the ``FileDescriptorSet`` of its type (a viewer needs nothing of racbotd).

What it costs: nothing is built or serialized unless a client is subscribed
(:attr:`LiveView.watched`, :meth:`LiveView.offer`); the server's threads are foxglove-sdk's
(tokio), in the soft process, never in the control loop's (another process). A failure
while publishing is logged once and the caller goes on.

Times: the soft side's clock is CLOCK_MONOTONIC; log times are wall-clock nanoseconds
(``clock_offset_s = time.time() - time.monotonic()``, taken once at start), so Foxglove
shows dates and a live view lines up with an export of the same run.

foxglove-sdk and the protobuf types are imported when a LiveView is made, not with this
module: ``racbotd --help`` and a daemon with ``foxglove.enabled = false`` never need them.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import protocol
    from racbotd.daemon.core import SoftCore
    from racbotd.foxglove.messages import Channels, Out

__all__ = [
    "INSTALL_HINT",
    "FoxgloveMissing",
    "LiveView",
    "LiveViewError",
    "is_loopback",
    "soft_messages",
]

log = logging.getLogger("racbotd.foxglove")

INSTALL_HINT = "pip install 'racbotd[foxglove]'"


class LiveViewError(OSError):
    """The live view cannot start; the message says why (an OSError: racbotd's command line
    reports it as one line, like the other start-up failures)."""


class FoxgloveMissing(LiveViewError):
    """foxglove-sdk (or the protobuf types of the ``foxglove`` extra) is not installed."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address (``localhost``, 127.0.0.0/8, ``::1``): a
    server there is reachable from this machine only."""
    import ipaddress  # here: a daemon without the live view never needs it

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


_sdk_threads: set[int] = set()
"""Thread ids of foxglove-sdk's runtime in this process (made with its first server, shared
by every later one)."""


def _threads() -> set[int]:
    try:
        return {int(tid) for tid in os.listdir("/proc/self/task")}
    except OSError:  # not Linux: no thread to place
        return set()


def _place_sdk_threads(cpus: set[int]) -> None:
    """Keep foxglove-sdk's threads on ``cpus`` (a thread they start later inherits it)."""
    for tid in list(_sdk_threads):
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError:  # ended, or not ours to move
            _sdk_threads.discard(tid)


def _address(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _import_foxglove() -> Any:
    """foxglove-sdk and the protobuf types, or FoxgloveMissing naming the extra."""
    try:
        import foxglove
        import foxglove.websocket
        import foxglove_schemas_protobuf  # noqa: F401
        import mcap_protobuf  # noqa: F401
    except ImportError as exc:
        raise FoxgloveMissing(
            f"the live Foxglove view needs foxglove-sdk and the protobuf schemas ({exc.name} "
            f"is not installed): {INSTALL_HINT}"
        ) from None
    return foxglove


def _listener(view: LiveView, foxglove: Any) -> Any:
    """foxglove-sdk's server callbacks (called on the server's thread; every callback of
    its ServerListener must exist): a subscription to /field asks for the field at the
    next publication, which runs on the caller's thread."""
    from racbotd.foxglove.messages import FIELD_TOPIC

    class Listener(foxglove.websocket.ServerListener):  # type: ignore[misc,name-defined]
        def on_subscribe(self, client: Any, channel: Any) -> None:
            if channel.topic == FIELD_TOPIC:
                view._field_wanted = True

    return Listener()


class LiveView:
    """A Foxglove WebSocket server listening on ``host:port`` (port 0: an ephemeral one, see
    :attr:`port`) with the channels of the robots :meth:`add_robot` registers.

    ``cpus``: the CPUs the server's threads run on (the daemon keeps them off the control
    loop's CPU, where their sends and the kernel's loopback work would delay its wake-ups);
    None: this thread's.

    Raises FoxgloveMissing without foxglove-sdk, LiveViewError when the address cannot be
    bound (host:port and the system's reason in the message).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8765,
        name: str = "racbotd",
        cpus: set[int] | None = None,
    ) -> None:
        foxglove = _import_foxglove()
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        from racbotd.foxglove import messages

        self._foxglove = foxglove
        self._messages = messages
        self.host = host
        self.clock_offset_s = time.time() - time.monotonic()
        """Wall clock minus CLOCK_MONOTONIC [s], at start: the builders' ``clock_offset_s``."""
        self.errors = 0
        """Publications that raised (the first is logged with its traceback)."""
        self._context = foxglove.Context()
        self._channels: dict[str, Any] = {}
        self._field_wanted = False
        self._field_due_s = 0.0
        mask = os.sched_getaffinity(0) if cpus else None
        before = _threads()
        try:
            if cpus:  # threads inherit the mask of the thread that starts them
                os.sched_setaffinity(0, cpus)
            self._server = foxglove.start_server(
                name=name,
                host=host,
                port=port,
                context=self._context,
                server_listener=_listener(self, foxglove),
            )
        except RuntimeError as exc:  # foxglove-sdk's FoxgloveError: bind, address lookup
            reason = str(exc).removeprefix("FoxgloveError: ")
            raise LiveViewError(
                f"the Foxglove server cannot listen on {_address(host, port)}: {reason}"
            ) from None
        finally:  # a failed start may have made the runtime too
            if mask is not None:
                os.sched_setaffinity(0, mask)
            _sdk_threads.update(_threads() - before - {threading.get_native_id()})
        if cpus:  # also when an earlier server of this process made the runtime
            _place_sdk_threads(cpus)
        self._port = int(self._server.port)
        self._stopped = False
        self._register(messages.FIELD_TOPIC, SceneUpdate)

    @property
    def port(self) -> int:
        """The TCP port the server listens on (the ephemeral one when started with 0)."""
        return self._port

    @property
    def address(self) -> str:
        """``host:port`` (``[host]:port`` for IPv6), for log lines."""
        return _address(self.host, self._port)

    @property
    def topics(self) -> list[str]:
        """Every registered topic, in registration order."""
        return list(self._channels)

    def _register(self, topic: str, message_class: Any) -> None:
        from racbotd.foxglove.schemas import schema_data

        foxglove = self._foxglove
        schema = foxglove.Schema(
            name=str(message_class.DESCRIPTOR.full_name),
            encoding="protobuf",
            data=schema_data(message_class),
        )
        self._channels[topic] = foxglove.Channel(
            topic, schema=schema, message_encoding="protobuf", context=self._context
        )

    def add_robot(self, prefix: str) -> Channels:
        """Register one robot's channels (topic prefix ``prefix``, /field shared); returns
        its :class:`~racbotd.foxglove.messages.Channels` for the builders."""
        for spec in self._messages.channel_specs(prefix):
            if spec.topic not in self._channels:
                self._register(spec.topic, spec.message_class)
        return self._messages.Channels(prefix)

    @property
    def watched(self) -> bool:
        """Whether any client is subscribed to any channel (else publishing is skipped)."""
        return any(channel.has_sinks() for channel in self._channels.values())

    def publish(self, outs: Iterable[Out]) -> None:
        """Log each message on its channel, serialized only when that channel has a
        subscriber; /field first when a client just subscribed to it or it is due.
        Raises KeyError for a topic :meth:`add_robot` did not register."""
        channels = self._channels
        field = channels[self._messages.FIELD_TOPIC]
        now = time.monotonic()
        if (self._field_wanted or now >= self._field_due_s) and field.has_sinks():
            self._field_wanted = False
            self._field_due_s = now + self._messages.FIELD_PERIOD_S
            out = self._messages.field_message(now, self.clock_offset_s)
            field.log(out.message.SerializeToString(), log_time=out.log_time_ns)
        for out in outs:
            channel = channels[out.topic]
            if channel.has_sinks():
                channel.log(out.message.SerializeToString(), log_time=out.log_time_ns)

    def offer(self, build: Callable[[], Iterable[Out]]) -> None:
        """``publish(build())`` when a client is subscribed (nothing is built otherwise).
        Never raises: the first failure is logged with its traceback, later ones counted
        in :attr:`errors` (a viewer's trouble must not stop a robot's daemon)."""
        if self._stopped or not self.watched:
            return
        try:
            self.publish(build())
        except Exception:
            self.errors += 1
            if self.errors == 1:
                log.exception("foxglove: publishing failed (logged once; the live view goes on)")

    def stop(self) -> None:
        """Stop the server (clients are disconnected); idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self._server.stop()


def soft_messages(
    channels: Channels, core: SoftCore, telemetry: protocol.Telemetry, clock_offset_s: float
) -> list[Out]:
    """What the daemon's live view publishes with each Telemetry: the export's channels from
    the snapshot (:func:`~racbotd.foxglove.messages.telemetry_messages`) and P/tick from
    the newest tick record (``core.last``)."""
    from racbotd.foxglove import messages

    out = messages.telemetry_messages(channels, telemetry, clock_offset_s)
    record = core.last
    if record is not None:
        fields = (*record.timing, *record.inputs, *record.output)
        out.append(messages.tick_message(channels, fields, clock_offset_s))
    return out
