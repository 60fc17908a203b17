"""Small pieces shared by the three command-line programs."""

from __future__ import annotations

import argparse

from racbotd import __version__

EXIT_FAILURE = 1
"""Exit status of a failure: the daemon refused, could not be reached, nothing to show."""
EXIT_USAGE = 2
"""Exit status of bad arguments, configurations or files."""


class CtlError(Exception):
    """One line for the operator (without the program's prefix) and the exit status; the
    entry point prints it (racbotctl's subcommands raise it)."""

    def __init__(self, message: str, status: int = EXIT_FAILURE) -> None:
        super().__init__(message)
        self.status = status


def make_parser(
    prog: str, description: str, required: bool = True
) -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """A parser with ``--version`` and a subcommand (``required`` unless the parser has a
    default handler); returns (parser, subcommands).

    Each subcommand sets ``handler``: a function of the parsed namespace returning the exit
    status (see ``dispatch``).
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    commands = parser.add_subparsers(dest="command", required=required, metavar="COMMAND")
    return parser, commands


def dispatch(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse ``argv`` and run the chosen subcommand's handler; returns its exit status."""
    args = parser.parse_args(argv)
    return args.handler(args)
