"""racbot-sim: simulator, fake services, demo, scenarios and benchmarks."""

from __future__ import annotations

import argparse
import json
import platform
import sys

from racbotd._cli_common import make_parser


def _bench(args: argparse.Namespace) -> int:
    from sim import bench

    frames, batches = (5_000, 5) if args.quick else (20_000, 9)
    results: dict[str, object] = {
        "machine": {"python": platform.python_version(), "cpu": platform.machine()},
        **bench.decode_rate(frames_per_batch=frames, batches=batches),
    }
    if args.json:
        print(json.dumps(results))
    else:
        for key, value in results.items():
            shown = f"{value:,.0f}" if isinstance(value, float) else value
            print(f"{key:28s} {shown}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of racbot-sim (exposed for tests and docs)."""
    parser = make_parser("racbot-sim", "Simulator, fake services, demo and benchmarks.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    bench = commands.add_parser("bench", help="measure speed figures next to their floors")
    bench.add_argument("--quick", action="store_true", help="fewer repetitions")
    bench.add_argument("--json", action="store_true", help="one JSON object on stdout")
    bench.set_defaults(handler=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``racbot-sim``; returns the process exit status."""
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
