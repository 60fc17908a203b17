"""racbot-sim: simulator, fake services, demo, scenarios and benchmarks."""

from __future__ import annotations

import argparse
import json
import platform
import sys

from racbotd._cli_common import dispatch, make_parser


def _bench(args: argparse.Namespace) -> int:
    from racbotd.control._timing import measure_step_us
    from racbotd.estimation._timing import measure_estimator_us
    from sim import bench
    from sim.lockstep import measure_sim_speed_x

    frames, batches = (5_000, 5) if args.quick else (20_000, 9)
    step = measure_step_us(20_000 if args.quick else 100_000)
    ekf = measure_estimator_us(1_000 if args.quick else 5_000)

    def percentiles(figures: dict[str, float]) -> dict[str, float]:
        return {"p50": figures["median_us"], "p99": figures["p99_us"]}

    results: dict[str, object] = {
        "machine": {"python": platform.python_version(), "cpu": platform.machine()},
        **bench.decode_rate(frames_per_batch=frames, batches=batches),
        "step_no_ekf_us": percentiles(step),
        "ekf_predict_us": percentiles(ekf["predict"]),
        "ekf_update_us": percentiles(ekf["update"]),
        "ekf_floor_us": percentiles(ekf["filterpy_floor"]),
        "ekf_late_frame_us": percentiles(ekf["frame_latent"]),
        "sim_speed_x": measure_sim_speed_x(3.0 if args.quick else 10.0),
    }
    if args.json:
        print(json.dumps(results))
    else:
        for key, value in results.items():
            if isinstance(value, dict) and "p50" in value:
                shown = f"p50 {value['p50']:.1f}  p99 {value['p99']:.1f}"
            else:
                shown = f"{value:,.0f}" if isinstance(value, float) else value
            print(f"{key:28s} {shown}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from sim.demo import run_demo

    if args.json:
        summary = run_demo(duration_s=args.duration, seed=args.seed)
        print(json.dumps({k: v for k, v in asdict(summary).items() if k != "progress"}))
        return 0
    print(
        "racbot-sim demo: lock-step run of the daemon's control step, EKF and HOSTMOT-4 "
        f"driver on the simulated robot ({args.duration:g} s of simulated time)"
    )
    summary = run_demo(duration_s=args.duration, seed=args.seed, on_progress=print)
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


def _positive_seconds(text: str) -> float:
    value = float(text)
    if not 0.0 < value <= 3600.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 3600] seconds, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of racbot-sim (exposed for tests and docs)."""
    parser, commands = make_parser("racbot-sim", "Simulator, fake services, demo and benchmarks.")
    demo = commands.add_parser(
        "demo",
        help="scripted brain drives the control step on a simulated robot",
        description="Lock-step demo: setVelocity, setVelocity at 1.3 rad, Halt, setPoint to "
        "(0, 0), through the codec, the control step with the EKF on an 80 ms late camera, "
        "the HOSTMOT-4 driver and the simulated card and motors; prints progress and a "
        "summary.",
    )
    demo.add_argument(
        "--duration",
        type=_positive_seconds,
        default=14.0,
        help="simulated seconds to run (default 14)",
    )
    demo.add_argument("--seed", type=int, default=1, help="camera noise seed (default 1)")
    demo.add_argument("--json", action="store_true", help="one JSON object on stdout")
    demo.set_defaults(handler=_demo)
    bench = commands.add_parser("bench", help="measure speed figures next to their floors")
    bench.add_argument("--quick", action="store_true", help="fewer repetitions")
    bench.add_argument("--json", action="store_true", help="one JSON object on stdout")
    bench.set_defaults(handler=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``racbot-sim``; returns the process exit status."""
    return dispatch(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
