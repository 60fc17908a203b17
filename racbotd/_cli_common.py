"""Small pieces shared by the three command-line programs."""

from __future__ import annotations

import argparse

from racbotd import __version__


def make_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """An argparse parser with ``--version`` and a required subcommand group."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return parser
