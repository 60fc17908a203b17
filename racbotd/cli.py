"""racbotd: the motion-control service's command line."""

from __future__ import annotations

import argparse
import sys

from racbotd._cli_common import dispatch, make_parser


def _check_config(args: argparse.Namespace) -> int:
    from racbotd.config_file import ConfigError, dump_config, load_config

    try:
        config = load_config(args.path)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(f"# effective configuration of {args.path or 'the embedded default'}")
    print(dump_config(config), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of racbotd (exposed for tests and docs)."""
    parser, commands = make_parser("racbotd", "Motion-control service of a soccer robot.")
    check = commands.add_parser(
        "check-config",
        help="validate a configuration file and print the effective configuration",
        description="Print the effective configuration (defaults filled in) as TOML, or "
        "every error with its field path and reason and exit with status 2.",
    )
    check.add_argument("path", nargs="?", help="TOML file; omitted: the embedded default")
    check.set_defaults(handler=_check_config)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``racbotd``; returns the process exit status."""
    return dispatch(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
