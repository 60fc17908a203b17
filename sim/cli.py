"""racbot-sim: simulator, fake services, demo, scenarios and benchmarks."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, NoReturn

from racbotd._cli_common import dispatch, make_parser

if TYPE_CHECKING:
    from sim.live_demo import LiveDemoSummary


def _bench(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sim.bench import format_bench, format_markdown, run_bench
    from sim.team_bench import replace_team_section, team_section_of

    if args.team:
        return _bench_team(args)
    results = run_bench(
        quick=args.quick, progress=None if args.json else _stderr_line, smoke=args.smoke
    )
    print(json.dumps(results) if args.json else format_bench(results))
    if args.markdown:
        command = "racbot-sim bench" + (" --quick" if args.quick else "")
        command += " --smoke" if args.smoke else ""
        command += f" --markdown {args.markdown}"
        text = format_markdown(results, command)
        path = Path(args.markdown)
        kept = team_section_of(path.read_text()) if path.exists() else None
        if kept is not None:  # the team section is racbot-sim bench --team's
            text = replace_team_section(text, kept)
        path.write_text(text)
    return 0


def _bench_team(args: argparse.Namespace) -> int:
    """``racbot-sim bench --team``: the team's cost by size (sim/team_bench.py)."""
    from pathlib import Path

    from sim.team_bench import format_team_section, measure_team, write_team_section

    # Unicast vision on loopback: the same on every machine, root or not.
    results = measure_team(progress=None if args.json else _stderr_line)
    command = "racbot-sim bench --team" + (f" --markdown {args.markdown}" if args.markdown else "")
    section = format_team_section(results, command)
    print(json.dumps(results) if args.json else section)
    if args.markdown:
        write_team_section(Path(args.markdown), section)
    return 0 if all(row.get("passed") for row in results["team_runs"]) else 1


def _stderr_line(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _soak(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sim.soak import SoakError, format_report, run_soak

    progress = None if args.json else (lambda line: print(line, flush=True))
    try:
        report = run_soak(
            args.minutes,
            args.seed,
            args.fault_every,
            on_progress=progress,
            keep_logs=Path(args.keep_logs) if args.keep_logs else None,
        )
    except SoakError as exc:
        print(f"racbot-sim soak: error: {exc}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, asyncio.CancelledError):  # every child was stopped first
        print("racbot-sim soak: interrupted", file=sys.stderr)
        return 130
    print(json.dumps(report) if args.json else format_report(report))
    return 0 if report["passed"] else 1


def _demo(args: argparse.Namespace) -> int:
    if args.lockstep and args.network != "none":
        print(
            "racbot-sim demo: error: --network needs the live demo, not --lockstep",
            file=sys.stderr,
        )
        return 2
    if args.lockstep:
        return _lockstep_demo(args)
    from dataclasses import asdict
    from pathlib import Path

    from sim.live_demo import LiveDemoError, run_live_demo

    repeat = args.repeat
    if not args.json:
        print(
            "racbot-sim demo: the simulated card, fake vision, racbotd and the fake brain as "
            "separate processes on loopback; the brain plays the built-in scenario"
            + (f"; {repeat} runs" if repeat > 1 else "")
            + (f"; network {args.network} (sim/impair.py)" if args.network != "none" else "")
        )
    runs = []
    for index in range(repeat):
        keep = Path(args.keep_logs) if args.keep_logs else None
        if keep is not None and repeat > 1:
            keep = keep / f"run{index + 1}"
        try:
            summary = run_live_demo(
                args.duration,
                on_progress=None if args.json or repeat > 1 else print,
                keep_logs=keep,
                network=args.network,
            )
        except LiveDemoError as exc:
            print(f"racbot-sim demo: error: {exc}", file=sys.stderr)
            return 1
        runs.append(summary)
        if not args.json:
            if repeat > 1:
                print(_demo_run_line(index + 1, summary))
            else:
                _print_demo(summary)
    passed = sum(not run.failures for run in runs)
    if args.json:
        if repeat == 1:
            print(json.dumps(asdict(runs[0])))
        else:
            errors = [r.final_pose_error_m for r in runs if r.final_pose_error_m is not None]
            print(
                json.dumps(
                    {
                        "repeat": repeat,
                        "passed": passed,
                        "final_pose_error_max_m": max(errors) if errors else None,
                        "runs": [asdict(run) for run in runs],
                    }
                )
            )
    elif repeat > 1:
        errors = [r.final_pose_error_m for r in runs if r.final_pose_error_m is not None]
        worst = f"; worst final setPoint error {max(errors) * 100:.2f} cm" if errors else ""
        print(f"{passed} of {repeat} runs passed{worst}")
    return 0 if passed == repeat else 1


def _demo_run_line(index: int, s: LiveDemoSummary) -> str:
    error = "-" if s.final_pose_error_m is None else f"{s.final_pose_error_m * 100:.2f} cm"
    missed = "-" if s.missed_tick_fraction is None else f"{s.missed_tick_fraction:.2%}"
    verdict = "ok" if not s.failures else "FAILED: " + "; ".join(s.failures)
    if s.logs_dir:
        verdict += f" (logs and recording kept in {s.logs_dir})"
    vision = s.network_counters.get("vision_udp", {}).get("down")
    link = f", vision lost {vision['lost']}/{vision['received']}" if vision else ""
    return (
        f"run {index}: setPoint error {error}, acked {s.commands_acked}/{s.commands_sent}, "
        f"missed ticks {missed}, faults {len(s.faults)}, re-sent {s.resent}{link}: {verdict}"
    )


def _print_demo(s: LiveDemoSummary) -> None:
    codes = ", ".join(f"{k} {v}" for k, v in s.error_codes.items()) or "none"
    print(
        f"commands sent / acked / errors: {s.commands_sent} / {s.commands_acked} / "
        f"{s.errors} ({codes}); unanswered {s.unanswered}"
    )
    if s.final_pose_error_m is not None:
        heading = s.final_heading_error_rad
        print(
            f"final setPoint error (true robot): {s.final_pose_error_m * 100:.2f} cm"
            + (f", heading {heading:.3f} rad" if heading is not None else "")
        )
    from sim.live_demo import format_network

    for line in format_network(s):
        print(line)
    for fault in s.faults:
        print(f"daemon fault: {fault}")
    if s.resent:
        print(f"the brain re-sent its command in force {s.resent} times after a fault")
    if s.logs_dir:
        print(f"this run failed: its logs and flight recording are kept in {s.logs_dir}")
    stop = f" (stopped {s.halt_stop_s:.2f} s after it)" if s.halt_stop_s else ""
    print(f"Halt stopped the robot: {'yes' if s.halt_ok else 'NO'}{stop}")
    if s.loop_overruns is not None:
        missed = (
            f", {s.missed_tick_fraction:.2%} of deadlines missed"
            if s.missed_tick_fraction is not None
            else ""
        )
        print(
            f"control loop: {s.loop_rate_hz:.0f} Hz, start jitter p99 "
            f"{s.loop_jitter_p99_us:.0f} us, {s.loop_overruns} overruns{missed}"
        )
    print("passed" if not s.failures else "FAILED: " + "; ".join(s.failures))


def _lockstep_demo(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from sim.demo import run_demo

    duration = args.duration if args.duration is not None else 16.0
    if args.json:
        summary = run_demo(duration_s=duration, seed=args.seed)
        print(json.dumps({k: v for k, v in asdict(summary).items() if k != "progress"}))
        return 0
    print(
        "racbot-sim demo --lockstep: lock-step run of the daemon's control step, EKF and "
        f"HOSTMOT-4 driver on the simulated robot ({duration:g} s of simulated time)"
    )
    summary = run_demo(duration_s=duration, seed=args.seed, on_progress=print)
    print(
        f"commands sent / acked / errors: {summary.commands_sent} / "
        f"{summary.commands_acked} / {summary.errors}"
    )
    if summary.final_pose_error_m is not None:
        heading = summary.final_heading_error_rad
        print(
            f"final setPoint error: {summary.final_pose_error_m * 100:.2f} cm"
            + (f", heading {heading:.3f} rad" if heading is not None else "")
        )
    print(
        f"estimate error (EKF vs true): final {summary.estimate_error_m * 1000:.1f} mm, "
        f"max {summary.estimate_error_max_m * 1000:.1f} mm; "
        f"{summary.vision_frames_fused} camera frames"
    )
    print(
        f"adaptive mass estimate {summary.final_mass_estimate_kg:.2f} kg "
        f"(true {summary.true_mass_kg:.2f} kg); max |duty| {summary.max_abs_duty:.1%}, "
        f"saturated ticks {summary.saturated_ticks}; fault ticks {summary.faults}; "
        f"{summary.sim_speed_x:.0f}x real time"
    )
    return 0


def _robot(args: argparse.Namespace) -> int:
    import subprocess

    from racbotd.cli import run_daemon, setup_logging
    from racbotd.config_file import ConfigError, load_config
    from racbotd.fpga.simcard import SimCardError, SimCardFile
    from racbotd.paths import sim_card_path

    setup_logging(args.log_level)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"racbot-sim robot: error: {exc}", file=sys.stderr)
        return 2
    if config.fpga.backend != "sim":
        config = config.model_copy(
            update={"fpga": config.fpga.model_copy(update={"backend": "sim"})}
        )
    path = sim_card_path(config)
    command = [sys.executable, "-m", "sim.cli", "card", "--path", path]
    if args.config:
        command += ["--config", args.config]
    card = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    try:
        try:
            deadline = time.monotonic() + 15.0
            while not os.path.exists(path) and card.poll() is None:
                if time.monotonic() > deadline:
                    raise SimCardError(f"no card file at {path} after 15 s")
                time.sleep(0.01)
            if card.poll() is not None:
                raise SimCardError(f"the simulated card exited ({card.returncode})")
            with SimCardFile(path) as info:
                info.wait_running(15.0)
        except SimCardError as exc:
            print(f"racbot-sim robot: error: {exc}", file=sys.stderr)
            return 1
        return run_daemon(config, f"{args.config or 'the embedded default'} (sim backend forced)")
    finally:
        if card.poll() is None:
            card.terminate()
            try:
                card.wait(10.0)
            except subprocess.TimeoutExpired:
                card.kill()
                card.wait()


def _positive_seconds(text: str) -> float:
    value = float(text)
    if not 0.0 < value <= 3600.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 3600] seconds, got {text}")
    return value


# --- fake services: vision and brain ----------------------------------------------------------

SERVICE_LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def _scenario(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sim.scenarios_lib.registry import SCENARIOS, json_metrics, run_scenario

    spec = SCENARIOS[args.name]
    result = run_scenario(args.name, args.seed)
    figures = []
    if args.out is not None:
        from sim.scenarios_lib.plots import write_figures, write_overview

        figures = [str(p) for p in write_figures(result, Path(args.out))]
        figures.append(str(write_overview(result, Path(args.out))))
    if args.json:
        payload = {"scenario": args.name, "seed": args.seed, **json_metrics(result.metrics)}
        if args.out is not None:
            payload["figures"] = figures
        print(json.dumps(payload))
        return 0
    print(f"racbot-sim scenario {args.name} ({spec.figure}), seed {args.seed}: {spec.description}")
    shown = json_metrics(result.metrics)
    goals = {m.key: m for m in spec.metrics}
    ordered = [m.key for m in spec.metrics] + [k for k in shown if k not in goals]
    for key in ordered:
        value = shown[key]
        metric = goals.get(key)
        goal = "" if metric is None or metric.goal is None else str(metric.goal)
        met = "" if not goal else ("ok" if metric.goal.holds(result.metrics[key]) else "FAIL")
        text = (
            "null" if value is None else (str(value) if isinstance(value, bool) else f"{value:.5g}")
        )
        print(f"  {key:36s} {text:>12s}  {goal:>10s} {met}")
    for note in result.notes:
        print(f"  note: {note}")
    for path in figures:
        print(f"  figure: {path}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sim.scenarios_lib.report import write_report

    path = write_report(
        Path(args.out),
        seeds=tuple(range(1, args.seeds + 1)),
        on_progress=lambda line: print(f"running {line}", file=sys.stderr, flush=True),
    )
    print(f"racbot-sim report: wrote {path}")
    return 0


def _one_line_errors(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Make ``parser`` report a bad argument as one line (no usage block), exit status 2."""

    def error(message: str) -> NoReturn:
        parser.exit(2, f"{parser.prog}: error: {message}\n")

    parser.error = error  # type: ignore[method-assign]
    return parser


def _bind_host(text: str) -> str:
    """An address to listen on: an IP literal (0.0.0.0 and :: included) or a host name."""
    import ipaddress

    from protocol import parse_link_url

    try:
        ipaddress.ip_address(text)
        return text
    except ValueError:
        if ":" in text:
            raise argparse.ArgumentTypeError(f"--host {text!r} is not an IP address") from None
    try:
        return parse_link_url(f"tcp://{text}:1", field="--host").host
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _multicast_group(text: str) -> str:
    from protocol import multicast_group

    try:
        return multicast_group(text, field="--multicast")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _port(text: str) -> int:
    if not text.isdigit() or not 0 <= int(text) <= 65535:
        raise argparse.ArgumentTypeError(f"port must be an integer in 0..65535, got {text!r}")
    return int(text)


def _number(low: float, high: float, unit: str = "") -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise argparse.ArgumentTypeError(f"must be in [{low:g}, {high:g}]{unit}, got {text}")
        return value

    return parse


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= 1000:
        raise argparse.ArgumentTypeError(f"expected an integer in 1..1000, got {text!r}")
    return value


def _robot_ids(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ids like 0,1,2, got {text!r}") from None
    if not all(0 <= i <= 255 for i in ids) or len(set(ids)) != len(ids) or len(ids) > 64:
        raise argparse.ArgumentTypeError(
            f"robot ids must be 1..64 distinct values in 0..255: {text}"
        )
    return ids


def _robot_id(text: str) -> int:
    if not text.isdigit() or not 0 <= int(text) <= 255:
        raise argparse.ArgumentTypeError(f"robot id must be an integer in 0..255, got {text!r}")
    return int(text)


def _truth(text: str) -> str:
    from sim.truth import SCRIPTED_KINDS, parse_truth_url

    if text in SCRIPTED_KINDS:
        return text
    try:
        parse_truth_url(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _blackout(text: str) -> tuple[float, float]:
    start, sep, end = text.partition(":")
    try:
        window = (float(start), float(end))
    except ValueError:
        window = (math.nan, math.nan)
    if not sep or not (math.isfinite(window[0]) and 0.0 <= window[0] < window[1] < math.inf):
        raise argparse.ArgumentTypeError(
            f"expected START:END seconds with 0 <= START < END: {text}"
        )
    return window


def _emit(args: argparse.Namespace, event: str, fields: dict[str, object], text: str) -> None:
    """One stdout line: JSON with ``--json``, else ``text``; flushed (tests read it live)."""
    if args.json:
        print(json.dumps({"event": event, **fields}), flush=True)
    else:
        print(text, flush=True)


def _run_service(body: Callable[[asyncio.Event], Awaitable[int]], duration_s: float | None) -> int:
    """Run ``body(stop)`` on the project's event loop; ``stop`` is set by SIGINT, SIGTERM or
    the end of ``duration_s``. ``body`` starts its service, awaits ``stop``, shuts down."""
    from racbotd.eventloop import loop_factory

    async def main() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, stop.set)
        if duration_s is not None:
            loop.call_later(duration_s, stop.set)
        try:
            return await body(stop)
        finally:
            for signum in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(signum)

    factory, _name = loop_factory()
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main())


def _vision(args: argparse.Namespace) -> int:
    from sim.truth import (
        SCRIPTED_KINDS,
        ScriptedTruth,
        TruthSubscriber,
        parse_truth_url,
        scripted_poses,
    )
    from sim.vision_service import VisionService, VisionSettings

    key = _service_key(args, "vision")
    if key is False:
        return 2
    if args.format == "ssl_vision" and (args.multicast is None or args.key_file is not None):
        print(
            "racbot-sim vision: error: --format ssl_vision needs --multicast GROUP and no "
            "--key-file (SSL-Vision datagrams carry no authentication)",
            file=sys.stderr,
        )
        return 2
    if args.multicast is not None and (args.no_udp or args.udp_port == 0):
        print(
            "racbot-sim vision: error: --multicast needs UDP on a fixed --udp-port", file=sys.stderr
        )
        return 2
    try:
        settings = VisionSettings(
            rate_hz=args.rate_hz,
            position_std_m=args.noise_mm / 1000.0,
            heading_std_rad=math.radians(args.heading_noise_deg),
            latency_s=args.latency_ms / 1000.0,
            latency_jitter_s=args.jitter_ms / 1000.0,
            drop_probability=args.drop,
            blackouts=tuple(args.blackout),
            outlier_probability=args.outlier,
            outlier_magnitude_m=args.outlier_m,
            clock_offset_s=args.clock_offset_s,
            seed=args.seed,
            robot_ids=args.robots,
        )
    except ValueError as exc:
        print(f"racbot-sim vision: error: {exc}", file=sys.stderr)
        return 2
    if args.no_tcp and args.no_udp:
        print(
            "racbot-sim vision: error: --no-tcp and --no-udp leave nothing to serve",
            file=sys.stderr,
        )
        return 2
    logging.basicConfig(level=logging.INFO, format=SERVICE_LOG_FORMAT, stream=sys.stderr)

    async def body(stop: asyncio.Event) -> int:
        subscriber = None
        if args.truth in SCRIPTED_KINDS:
            truth = ScriptedTruth(scripted_poses(args.truth, args.robots or (0, 1, 2)))
        else:
            subscriber = TruthSubscriber(*parse_truth_url(args.truth))
            await subscriber.start()
            truth = subscriber
        service = VisionService(
            truth,
            settings,
            host=args.host,
            tcp_port=None if args.no_tcp else args.tcp_port,
            udp_port=None if args.no_udp else args.udp_port,
            key=key if isinstance(key, bytes) else None,
            multicast_group=args.multicast,
            multicast_interface=args.multicast_interface,
            output_format=args.format,
            ssl_team_color=args.team_color,
        )
        try:
            await service.start()
            tcp, udp = service.tcp_address, service.udp_address
            urls = [f"tcp://{tcp[0]}:{tcp[1]}"] if tcp else []
            urls += [f"udp://{udp[0]}:{udp[1]}"] if udp else []
            _emit(
                args,
                "listening",
                {"tcp": list(tcp) if tcp else None, "udp": list(udp) if udp else None},
                f"racbot-sim vision: listening on {' '.join(urls)} (truth {args.truth})",
            )
            await stop.wait()
        finally:
            await service.stop()
            if subscriber is not None:
                await subscriber.stop()
        stats = service.stats().as_dict()
        _emit(args, "summary", stats, "vision summary: " + json.dumps(stats))
        return 0

    try:
        return _run_service(body, args.duration)
    except OSError as exc:
        print(f"racbot-sim vision: error: {exc}", file=sys.stderr)
        return 1


def _service_key(args: argparse.Namespace, service: str) -> bytes | bool | None:
    """The ``--key-file`` key (None: none given); False after printing why it is unusable."""
    if args.key_file is None:
        return None
    from protocol import KeyFileError, load_key_file

    try:
        return load_key_file(args.key_file)
    except KeyFileError as exc:
        print(f"racbot-sim {service}: error: {exc}", file=sys.stderr)
        return False


def _brain(args: argparse.Namespace) -> int:
    from sim.brain_service import BrainService, start_stdin_reader
    from sim.scenario import ScenarioError, demo_scenario_path, load_scenario

    try:
        scenario = load_scenario(args.scenario or demo_scenario_path())
    except ScenarioError as exc:
        print(f"racbot-sim brain: error: {exc}", file=sys.stderr)
        return 2
    key = _service_key(args, "brain")
    if key is False:
        return 2
    logging.basicConfig(level=logging.INFO, format=SERVICE_LOG_FORMAT, stream=sys.stderr)

    async def body(stop: asyncio.Event) -> int:
        service = BrainService(
            scenario,
            host=args.host,
            port=args.port,
            accept_robot_id=args.expect_robot_id,
            reply_timeout_s=args.reply_timeout,
            auth_key=key,
        )
        try:
            host, port = await service.start()
            _emit(
                args,
                "listening",
                {"tcp": [host, port], "scenario": scenario.path},
                f"racbot-sim brain: listening on tcp://{host}:{port} "
                f"(scenario {scenario.path}, {len(scenario.commands)} commands)",
            )
            if args.stdin:
                start_stdin_reader(service.inject)
            await stop.wait()
        finally:
            await service.stop()
        summary = service.summary().as_dict()
        errors = ", ".join(f"{k} {v}" for k, v in summary["errors"].items()) or "none"
        _emit(
            args,
            "summary",
            summary,
            f"brain summary: {summary['connections']} connection(s); commands sent "
            f"{summary['commands_sent']}, acked {summary['acked']}, errors {errors}, "
            f"unanswered {summary['unanswered']}; status {summary['status_replies']}, "
            f"telemetry {summary['telemetry']}, unmatched {summary['unmatched_replies']}",
        )
        return 0

    try:
        return _run_service(body, args.duration)
    except OSError as exc:
        print(f"racbot-sim brain: error: {exc}", file=sys.stderr)
        return 1


def _add_service_parsers(commands: argparse._SubParsersAction) -> None:
    from sim.brain_service import DEFAULT_BRAIN_PORT
    from sim.truth import DEFAULT_TRUTH_PORT
    from sim.vision_service import DEFAULT_VISION_PORT

    vision = _one_line_errors(
        commands.add_parser(
            "vision",
            help="fake vision service: noisy, late, lossy VisionFrames over TCP and UDP",
            description="Photographs a truth source (scripted robots, or the plant's truth "
            f"feed at tcp://127.0.0.1:{DEFAULT_TRUTH_PORT}) and serves VisionFrames over TCP "
            "and UDP (PROTOCOL.md §6), optionally to a multicast group and authenticated.",
        )
    )
    vision.add_argument(
        "--host",
        type=_bind_host,
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 or an interface's address to "
        "serve robots on the network)",
    )
    vision.add_argument(
        "--tcp-port",
        type=_port,
        default=DEFAULT_VISION_PORT,
        help=f"default {DEFAULT_VISION_PORT}; 0: any free port",
    )
    vision.add_argument(
        "--udp-port",
        type=_port,
        default=DEFAULT_VISION_PORT,
        help=f"default {DEFAULT_VISION_PORT}; 0: any free port",
    )
    vision.add_argument(
        "--multicast",
        type=_multicast_group,
        default=None,
        metavar="GROUP",
        help="publish UDP frames to this multicast group at --udp-port, for the whole team "
        "(robots' vision_url udp://GROUP:PORT); robots' Hellos to the group are answered",
    )
    vision.add_argument(
        "--multicast-interface",
        default="",
        metavar="IF",
        help="interface (name or IPv4 address) to publish the group on (default: routing)",
    )
    vision.add_argument(
        "--key-file",
        default=None,
        metavar="FILE",
        help="pre-shared key (hex, mode 0600): TCP clients authenticate and UDP frames are "
        "tagged, as racbotd's [auth] vision = true (PROTOCOL.md section 9)",
    )
    vision.add_argument(
        "--format",
        choices=("racbot", "ssl_vision"),
        default="racbot",
        help="UDP datagrams: racbot VisionFrames (default) or SSL-Vision SSL_WrapperPacket "
        "detections (needs --multicast, e.g. 224.5.23.2 --udp-port 10006; no key)",
    )
    vision.add_argument(
        "--team-color",
        choices=("yellow", "blue"),
        default="yellow",
        help="--format ssl_vision: the colour the robots are reported in (default yellow)",
    )
    vision.add_argument("--no-tcp", action="store_true", help="serve UDP only")
    vision.add_argument("--no-udp", action="store_true", help="serve TCP only")
    vision.add_argument(
        "--truth",
        type=_truth,
        default="circle",
        help="circle, line, static, or tcp://127.0.0.1:PORT (a truth publisher); default circle",
    )
    vision.add_argument(
        "--robots",
        type=_robot_ids,
        default=None,
        help="robot ids reported, e.g. 0,1,2 (scripted default 0,1,2; feed default all)",
    )
    vision.add_argument(
        "--noise-mm",
        type=_number(0.0, 1000.0, " mm"),
        default=3.0,
        help="position noise std (default 3)",
    )
    vision.add_argument(
        "--heading-noise-deg",
        type=_number(0.0, 180.0, " deg"),
        default=1.5,
        help="heading noise std (default 1.5)",
    )
    vision.add_argument(
        "--latency-ms",
        type=_number(0.0, 2000.0, " ms"),
        default=80.0,
        help="exposure to send (default 80)",
    )
    vision.add_argument(
        "--jitter-ms",
        type=_number(0.0, 2000.0, " ms"),
        default=0.0,
        help="plus uniform [0, jitter] per frame (default 0)",
    )
    vision.add_argument(
        "--rate-hz", type=_number(1.0, 1000.0, " Hz"), default=60.0, help="frame rate (default 60)"
    )
    vision.add_argument(
        "--drop",
        type=_number(0.0, 1.0),
        default=0.0,
        help="probability a robot is missed in a frame (default 0)",
    )
    vision.add_argument(
        "--blackout",
        type=_blackout,
        action="append",
        default=[],
        metavar="START:END",
        help="no frames in [START, END) seconds of service time (repeatable)",
    )
    vision.add_argument(
        "--outlier",
        type=_number(0.0, 1.0),
        default=0.0,
        help="probability a detection jumps (default 0)",
    )
    vision.add_argument(
        "--outlier-m",
        type=_number(0.0, 10.0, " m"),
        default=0.5,
        help="size of an outlier's jump (default 0.5)",
    )
    vision.add_argument(
        "--clock-offset-s",
        type=_number(-1e6, 1e6, " s"),
        default=0.0,
        help="vision host clock minus monotonic clock (default 0)",
    )
    vision.add_argument("--seed", type=int, default=1, help="noise seed (default 1)")
    vision.add_argument(
        "--duration",
        type=_positive_seconds,
        default=None,
        help="stop after S seconds (default: until Ctrl-C)",
    )
    vision.add_argument(
        "--json", action="store_true", help="stdout: JSON lines (listening, summary)"
    )
    vision.set_defaults(handler=_vision)

    brain = _one_line_errors(
        commands.add_parser(
            "brain",
            help="fake brain service: plays a scenario of timed commands to a daemon",
            description="TCP server the daemon connects to; plays a scenario file (TOML, see "
            "SIMULATOR.md; default: the built-in demo) from the daemon's Hello on, logs every "
            "reply, Status and Telemetry, prints a summary.",
        )
    )
    brain.add_argument(
        "--host",
        type=_bind_host,
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 or an interface's address to "
        "serve robots on the network)",
    )
    brain.add_argument(
        "--port",
        type=_port,
        default=DEFAULT_BRAIN_PORT,
        help=f"default {DEFAULT_BRAIN_PORT}; 0: any free port",
    )
    brain.add_argument(
        "--scenario",
        default=None,
        metavar="FILE",
        help="scenario file (default: the built-in demo)",
    )
    brain.add_argument(
        "--stdin",
        action="store_true",
        help='operator commands from stdin, one per line, e.g. type = "Halt"',
    )
    brain.add_argument(
        "--expect-robot-id",
        type=_robot_id,
        default=None,
        metavar="N",
        help="refuse a daemon with another robot_id",
    )
    brain.add_argument(
        "--key-file",
        default=None,
        metavar="FILE",
        help="pre-shared key (hex, mode 0600): authenticate the daemon's connections, as "
        "racbotd's [auth] brain = true (PROTOCOL.md section 9)",
    )
    brain.add_argument(
        "--reply-timeout",
        type=_number(0.01, 60.0, " s"),
        default=2.0,
        help="seconds before a command counts as unanswered (default 2)",
    )
    brain.add_argument(
        "--duration",
        type=_positive_seconds,
        default=None,
        help="stop after S seconds (default: until Ctrl-C)",
    )
    brain.add_argument(
        "--json", action="store_true", help="stdout: JSON lines (listening, summary)"
    )
    brain.set_defaults(handler=_brain)


def _seed_count(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 20:
        raise argparse.ArgumentTypeError(f"seed count must be an integer in 1..20, got {text!r}")
    return int(text)


def _add_scenario_parsers(commands: argparse._SubParsersAction) -> None:
    from sim.scenarios_lib import SCENARIO_NAMES

    scenario = _one_line_errors(
        commands.add_parser(
            "scenario",
            help="run one of the paper's experiments in lock-step simulation",
            description="Runs one paper-reproduction scenario with the daemon's "
            "planner, control step, EKF and HOSTMOT-4 driver on the simulated robot; prints "
            "its metrics, writes its figures (PNG) under --out. Scenarios: "
            + ", ".join(SCENARIO_NAMES),
        )
    )
    scenario.add_argument(
        "name", choices=SCENARIO_NAMES, metavar="NAME", help=", ".join(SCENARIO_NAMES)
    )
    scenario.add_argument("--seed", type=int, default=1, help="noise seed (default 1)")
    scenario.add_argument("--out", default=None, metavar="DIR", help="write figures here")
    scenario.add_argument(
        "--json", action="store_true", help="one JSON object on stdout (metrics, name, seed)"
    )
    scenario.set_defaults(handler=_scenario)
    report = _one_line_errors(
        commands.add_parser(
            "report",
            help="run every scenario and write a markdown report with figures",
            description="Runs every scenario for seeds 1..N and writes REPORT.md (tables "
            "next to the paper's figures, links to the PNGs) under --out.",
        )
    )
    report.add_argument(
        "--out", default="out/report", metavar="DIR", help="output directory (default out/report)"
    )
    report.add_argument(
        "--seeds",
        type=_seed_count,
        default=3,
        help="seeds 1..N per scenario (default 3)",
    )
    report.set_defaults(handler=_report)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of racbot-sim (exposed for tests and docs)."""
    parser, commands = make_parser("racbot-sim", "Simulator, fake services, demo and benchmarks.")
    demo = commands.add_parser(
        "demo",
        help="the end-to-end demo: simulated card, fake vision, racbotd and fake brain",
        description="Start the simulated card, the fake vision, racbotd on the sim backend "
        "and the fake brain (built-in scenario: setVelocity, setTrajectory, Kick, Halt, "
        "setPoint) as separate processes on loopback, show progress, stop everything and "
        "print a summary; exit status 1 if a command was refused (a Kick during a fault "
        "excepted) or unanswered, the Halt did not stop the robot, the robot ended more than "
        "2 cm from the final setPoint, a fault was still held, or a process did not stop "
        "cleanly. --repeat N: N runs and a summary of all. --lockstep: the deterministic "
        "single-process "
        "version in simulated time instead.",
    )
    demo.add_argument(
        "--duration",
        type=_positive_seconds,
        default=None,
        help="seconds to run after the brain starts (default: the scenario + 7 s; "
        "--lockstep: 16 simulated seconds)",
    )
    demo.add_argument("--json", action="store_true", help="one JSON object on stdout")
    demo.add_argument(
        "--keep-logs",
        metavar="DIR",
        help="copy the three processes' logs and the daemon's flight recording (DIR/recordings: "
        "racbotctl replay / viz --png) here",
    )
    demo.add_argument("--lockstep", action="store_true", help="one process, simulated time")
    demo.add_argument(
        "--repeat",
        type=_positive_int,
        default=1,
        metavar="N",
        help="run the live demo N times and summarise them (exit 1 unless all pass)",
    )
    demo.add_argument("--seed", type=int, default=1, help="--lockstep camera seed (default 1)")
    from sim.impair import PROFILES as NETWORK_PROFILES

    demo.add_argument(
        "--network",
        choices=tuple(NETWORK_PROFILES),
        default="none",
        help="radio conditions on the links (default none: direct TCP); e.g. wifi: vision over "
        "UDP with 5 %% loss and 20 +- 10 ms, brain over TCP with 20 +- 10 ms (SIMULATOR.md)",
    )
    demo.set_defaults(handler=_demo)
    robot = commands.add_parser(
        "robot",
        help="the simulated robot: the simulated card and racbotd on it",
        description="Start the simulated card (`racbot-sim card`: the plant and its "
        "HOSTMOT-4 card in a process of their own, publishing the ground truth for "
        "`racbot-sim vision --truth`), then run racbotd on it with fpga.backend forced to "
        "'sim'. Stop with Ctrl-C (the daemon stops, then the card).",
    )
    robot.add_argument("--config", metavar="PATH", default=None, help="racbotd TOML file")
    robot.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    robot.set_defaults(handler=_robot)
    from sim.card import add_parser as add_card_parser  # the handler lives in sim/card.py

    add_card_parser(commands)
    add_card_parser(commands, "field")  # racbot-sim field: N cards in one field
    from sim.team import add_parser as add_team_parser  # handler in sim/team.py

    add_team_parser(commands)
    from sim.impair import add_parser as add_impair_parser  # handler in sim/impair.py

    add_impair_parser(commands)
    bench = commands.add_parser("bench", help="measure speed figures next to their floors")
    bench.add_argument("--quick", action="store_true", help="fewer repetitions (~100 s)")
    bench.add_argument(
        "--smoke",
        action="store_true",
        help="the fewest repetitions (~30 s): checks that the bench runs, figures not for reports",
    )
    bench.add_argument(
        "--team",
        action="store_true",
        help="only the team's cost by team size (racbot-sim team runs, ~5 min); with "
        "--markdown it rewrites only the team section of FILE",
    )
    bench.add_argument("--json", action="store_true", help="one JSON object on stdout")
    bench.add_argument(
        "--markdown", metavar="FILE", help="also write the figures as Markdown (BENCHMARKS.md)"
    )
    bench.set_defaults(handler=_bench)
    soak = commands.add_parser(
        "soak",
        help="the live stack under a random command stream and injected faults, then checks",
        description="The card, vision and racbotd (sim backend) as processes on loopback and "
        "the fake brain in this one, driven by a seeded random command stream (brain and "
        "control socket) with faults injected at random times; then checks: no crash, daemon "
        "RSS drift < 5 MiB after warm-up, loop statistics against a timer floor, every "
        "command answered, recovered (sim/soak/). Exit status 1 if a check fails.",
    )
    soak.add_argument(
        "--minutes", type=_number(0.05, 1440.0, " min"), default=10.0, help="default 10"
    )
    soak.add_argument("--seed", type=int, default=1, help="command and fault seed (default 1)")
    soak.add_argument(
        "--fault-every",
        type=_number(0.0, 3600.0, " s"),
        default=10.0,
        metavar="S",
        help="mean seconds between faults (default 10; 0: none)",
    )
    soak.add_argument("--json", action="store_true", help="one JSON object on stdout")
    soak.add_argument(
        "--keep-logs",
        metavar="DIR",
        help="copy the processes' logs and the daemon's flight recording (DIR/recordings) here",
    )
    soak.set_defaults(handler=_soak)
    _add_service_parsers(commands)
    _add_scenario_parsers(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``racbot-sim``; returns the process exit status."""
    return dispatch(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
