"""What a brain's command can end in, besides its answer."""

from __future__ import annotations

from protocol import Message

__all__ = ["BrainError", "CommandRefused", "NotConnected", "ReplyTimeout"]


class BrainError(Exception):
    """Base of the brain library's errors: a command that did not get an Ack (or Status)."""

    def __init__(self, robot_id: int, message: str) -> None:
        super().__init__(f"robot {robot_id}: {message}")
        self.robot_id = robot_id


class CommandRefused(BrainError):
    """The robot answered the command with an ``Error`` (PROTOCOL.md §7): ``code`` is the
    protocol's or the daemon's code (``not_localised``, ``exceeds_limit``, ...), ``reason``
    the robot's words, ``command`` the message as sent (numbered). Nothing changed on the
    robot."""

    def __init__(self, robot_id: int, code: str, reason: str, command: Message) -> None:
        super().__init__(robot_id, f"{command.type} seq {command.seq} refused: {code}: {reason}")
        self.code = code
        self.reason = reason
        self.command = command


class NotConnected(BrainError):
    """The robot is not connected, or its connection ended (lost, replaced by a newer one,
    the brain stopped) before the answer came: the command may or may not have been
    carried out."""


class ReplyTimeout(BrainError):
    """No answer within the brain's ``reply_timeout_s`` (or the command was given up to
    bound the requests awaiting one): take it as lost (PROTOCOL.md §5, *A slow reader*)."""

    def __init__(self, robot_id: int, message: str, command: Message) -> None:
        super().__init__(robot_id, message)
        self.command = command
