"""racbotd: the motion-control service's command line."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import subprocess
import sys

from racbotd import __version__
from racbotd._cli_common import dispatch, make_parser
from racbotd.config import RacbotdConfig


def _check_config(args: argparse.Namespace) -> int:
    from racbotd.config_file import ConfigError, check_files, dump_config, load_config

    try:
        config = load_config(args.path)
        check_files(config, args.path or "the embedded default")
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(f"# effective configuration of {args.path or 'the embedded default'}")
    print(dump_config(config), end="")
    return 0


def _hw_check(args: argparse.Namespace) -> int:
    from racbotd.bringup.hwcheck import hw_check_command

    return hw_check_command(args)


STOP_TIMEOUT_S = 5.0
"""A control loop left over by a start that failed is killed after this [s]."""
SINGLE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Set to 1 before numpy loads (numpy reads them once, at import)."""


def setup_logging(level: str = "INFO", environ: dict[str, str] | None = None) -> None:
    """One line per event on stderr; no timestamps under journald (it stamps each line)."""
    env = os.environ if environ is None else environ
    fmt = "%(levelname)s %(name)s: %(message)s"
    if not env.get("JOURNAL_STREAM"):
        fmt = "%(asctime)s " + fmt
    logging.basicConfig(level=level, format=fmt, stream=sys.stderr, force=True)


def run_daemon(config: RacbotdConfig, source: str) -> int:
    """Run the daemon on ``config`` until SIGTERM/SIGINT (logging already set up).

    Returns 0 after a clean stop, 1 when it cannot start (FPGA, sockets): the error is
    logged with its cause and nothing was left running.
    """
    # 3x3 matrices gain nothing from BLAS threads, and idle spinning BLAS threads would
    # compete with the control loop: one thread, unless the operator says otherwise.
    for name in SINGLE_THREAD_ENV:
        os.environ.setdefault(name, "1")
    from racbotd.daemon.backend import window_of
    from racbotd.daemon.hard import ControlLoop, ControlLoopError

    log = logging.getLogger("racbotd")
    log.info("racbotd %s starting on %s", __version__, source)
    # The control loop's process first: its start-up (interpreter, imports, card) overlaps
    # this side's heavy imports (numpy, filterpy). It waits for its card; if the start
    # fails further on, the daemon's shutdown stops it.
    control_loop = ControlLoop(config, window_of(config))
    try:
        control_loop.spawn()
    except ControlLoopError as exc:
        log.error("cannot start: %s", exc)
        return 1
    from racbotd.daemon.service import Daemon
    from racbotd.eventloop import loop_factory
    from racbotd.fpga import FpgaOpenError

    factory, loop_name = loop_factory()
    log.info("soft side on the %s event loop", loop_name)

    async def main() -> int:
        daemon = Daemon(config, control_loop=control_loop)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, daemon.request_stop)
        return await daemon.run()

    try:
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(main())
    except FpgaOpenError as exc:
        log.error("cannot open the FPGA: %s", exc)
    except OSError as exc:
        log.error("cannot start: %s", exc)
    finally:
        process = control_loop.process
        if process is not None and process.poll() is None:  # a start that failed early
            process.terminate()
            try:
                process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
    return 1


def _run(args: argparse.Namespace) -> int:
    from racbotd.config_file import ConfigError, check_files, load_config

    setup_logging(args.log_level)
    try:
        config = load_config(args.config)
        check_files(config, args.config or "the embedded default")  # the [auth] key file
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    return run_daemon(config, args.config or "the embedded default configuration")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of racbotd (exposed for tests and docs)."""
    parser, commands = make_parser(
        "racbotd",
        "Motion-control service of a soccer robot. Without a command it runs the daemon "
        "(`racbotd --config PATH`; no --config: the embedded default, simulated robot).",
        required=False,
    )
    parser.add_argument(
        "--config", metavar="PATH", default=None, help="TOML configuration (default: embedded)"
    )
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        help="logging threshold (default INFO)",
    )
    parser.set_defaults(handler=_run)
    run = commands.add_parser("run", help="run the daemon (the default command)")
    run.set_defaults(handler=_run)
    check = commands.add_parser(
        "check-config",
        help="validate a configuration file and print the effective configuration",
        description="Print the effective configuration (defaults filled in) as TOML, or "
        "every error with its field path and reason and exit with status 2.",
    )
    check.add_argument("path", nargs="?", help="TOML file; omitted: the embedded default")
    check.set_defaults(handler=_check_config)
    from racbotd.bringup.hwcheck import add_arguments as add_hw_check_arguments

    hw_check = commands.add_parser(
        "hw-check",
        help="bring-up: check the card, the wheels' wiring, the watchdog and the kicker "
        "(robot on blocks, racbotd stopped)",
        description="Read the card's registers, pulse each wheel both ways, let the watchdog "
        "trip, pulse the kicker; each check PASS/FAIL with its measured figure and, on a "
        "FAIL, the config field to change. Exit 0 all passed, 1 a check did not, 2 refused "
        "(racbotd runs), bad configuration or no card. How to read it: "
        'HARDWARE.md, "Bring-up: `racbotd hw-check`".',
    )
    add_hw_check_arguments(hw_check)
    hw_check.set_defaults(handler=_hw_check)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``racbotd``; returns the process exit status."""
    return dispatch(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
