"""racbotctl's wording helpers shared by every subcommand: a usage error (exit 2) and the
collapsing of a multi-line text (the daemon's reasons, exceptions) into the one line a
failure may print."""

from __future__ import annotations

from racbotd._cli_common import EXIT_USAGE, CtlError

__all__ = ["one_line", "usage_error"]


def usage_error(message: str) -> CtlError:
    """A CtlError with the exit status of bad arguments or configuration (2)."""
    return CtlError(message, EXIT_USAGE)


def one_line(text: str) -> str:
    """``text`` with every run of white space (newlines too) folded into one space."""
    return " ".join(text.split())
