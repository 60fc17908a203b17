"""How close the runaway and stall protection came to tripping, on the paper's scenarios,
the lock-step demo and the mis-wired robot (the figures in CONTROL.md, "Runaway and stall
protection")::

    python -m sim.runaway_margins [--seed 1] [--json]            scenarios and demo: margins
    python -m sim.runaway_margins --wiring [--seed 1] [--json]   wiring faults: trip, travel

Margins: every lock-step run a scenario (or the demo) makes is watched (the
:class:`~sim.lockstep.Lockstep` the scenario runner and the demo build is swapped for one
that keeps its cores), and after it the control loop's
:meth:`~racbotd.control.runaway.RunawayMonitor.peaks` are read: the longest stretch each
condition held, as a fraction of ``safety.runaway_time_s`` / ``safety.stall_time_s``.
A correctly wired robot must stay below 1 (no fault) with room to spare. Wiring faults: a
setVelocity 0.3 m/s (or a setPoint 0.5 m ahead) on a robot mis-wired by ``sim.wiring_faults``:
the fault's name, when it came, how far the robot got (its largest distance from the
start, to the end of the run: the coasting after the PWM is cleared included) and the PWM
at the card's outputs afterwards. Deterministic (lock-step): the same figures on any
machine. Not a test (the tests are tests/control/test_runaway.py and
tests/realtime/test_runaway_lockstep.py).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import protocol
from racbotd.config_file import parse_config
from sim import demo as _demo
from sim.lockstep import Lockstep
from sim.scenarios_lib import SCENARIO_NAMES
from sim.scenarios_lib import _runner as _scenario_runner

__all__ = [
    "PAPER_SCENARIOS",
    "WIRING_FAULTS",
    "RunMargin",
    "WiringTrip",
    "main",
    "scenario_margins",
    "watch_lockstep_runs",
    "wiring_trip",
]

PAPER_SCENARIOS = SCENARIO_NAMES
"""The lock-step scenarios watched (``racbot-sim scenario NAME``, calibration included),
then the demo."""

WIRING_FAULTS = (
    "pwm_inverted_left",
    "pwm_inverted_right",
    "counter_inverted_left",
    "counter_inverted_right",
    "encoder_dead_left",
    "encoder_dead_right",
    "counter_channels_swapped",
    "pwm_channels_swapped",
)
"""The wiring faults that drive a wheel wrongly (watchdog_does_not_cut drives nothing)."""


@dataclass
class RunMargin:
    """One watched lock-step run: its peaks (fractions of the trip times) and its faults."""

    peaks: dict[str, float]
    faults: list[str] = field(default_factory=list)

    @property
    def worst(self) -> float:
        """The largest peak fraction of the run."""
        return max(self.peaks.values())


@contextlib.contextmanager
def watch_lockstep_runs() -> Iterator[list[Lockstep]]:
    """While inside, every Lockstep the scenario runner and the demo build is kept in the
    yielded list (the class is swapped in their modules, and put back on leaving)."""
    runs: list[Lockstep] = []

    class _Watched(Lockstep):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            runs.append(self)

    saved = (_scenario_runner.Lockstep, _demo.Lockstep)
    _scenario_runner.Lockstep = _Watched  # type: ignore[misc]
    _demo.Lockstep = _Watched  # type: ignore[misc]
    try:
        yield runs
    finally:
        _scenario_runner.Lockstep, _demo.Lockstep = saved  # type: ignore[misc]


def _margin(sim: Lockstep) -> RunMargin:
    faults = [line for line in sim.soft.events if line.startswith("FAULT")]
    return RunMargin(sim.hard.runaway.peaks(), faults)


def scenario_margins(name: str, seed: int = 1) -> list[RunMargin]:
    """Run the scenario ``name`` (or ``"demo"``: the lock-step demo) and return each of its
    lock-step runs' margins."""
    from sim.scenarios_lib.registry import run_scenario

    with watch_lockstep_runs() as runs:
        if name == "demo":
            _demo.run_demo(seed=seed)
        else:
            run_scenario(name, seed)
    return [_margin(sim) for sim in runs]


@dataclass
class WiringTrip:
    """A mis-wired run: the fault (None: none came), when, and how far the robot got."""

    wiring_fault: str
    command: str
    fault: str | None
    fault_time_s: float | None  # after the command
    travel_at_fault_m: float | None  # distance from the start when the fault came
    turn_at_fault_rad: float | None  # |heading change| from the start when the fault came
    max_travel_m: float  # largest distance from the start, to the end of the run
    max_turn_rad: float  # largest |heading change| from the start
    pwm_after_fault: tuple[float, float] | None  # largest |duty| at the card's outputs after


def wiring_trip(
    wiring_fault: str, command: str = "velocity", duration_s: float = 3.0, seed: int = 1
) -> WiringTrip:
    """``command`` on a robot mis-wired by ``wiring_fault``, run ``duration_s``:
    ``velocity``: setVelocity 0.3 m/s ahead; ``turn``: setVelocity 0.3 m/s at 1 rad to the
    left (the wheels must differ: what a swap of the channels gets wrong); ``point``:
    setPoint 0.5 m ahead, heading 0."""
    config = parse_config(
        {
            "estimator": {"clock": {"mode": "fixed", "offset_s": 0.0}},
            "sim": {"wiring_faults": [wiring_fault]},
            "safety": {"command_timeout_s": 60.0},  # one command, as the paper's figures
        }
    )
    sim = Lockstep(config, seed=seed)
    x0, y0, h0 = sim.robot.plant.pose()
    if command in ("velocity", "turn"):
        message: protocol.Command = protocol.SetVelocity(
            seq=1, stamp_s=0.0, angle_rad=0.0 if command == "velocity" else 1.0, speed_mps=0.3
        )
    else:
        message = protocol.SetPoint(seq=1, stamp_s=0.0, x_m=x0 + 0.5, y_m=y0, heading_rad=0.0)
    sim.command(message)
    start_s = sim.time_s
    fault: str | None = None
    fault_s = travel_at = turn_at = None
    max_travel = max_turn = 0.0
    duty_after = [0.0, 0.0]
    card, wiring = sim.robot.card, sim.robot.wiring
    for _ in range(round(duration_s / sim.dt_s)):
        record = sim.tick()
        x, y, h = sim.robot.plant.pose()
        travel = math.hypot(x - x0, y - y0)
        max_travel = max(max_travel, travel)
        max_turn = max(max_turn, abs(h - h0))
        if fault is None and sim.soft.fault_reason is not None:
            fault = sim.soft.fault_reason
            fault_s = record.inputs.time_s - start_s
            travel_at = travel
            turn_at = abs(h - h0)
        elif fault is not None:
            for i, channel in enumerate((wiring.pwm_channel_left, wiring.pwm_channel_right)):
                duty_after[i] = max(duty_after[i], abs(card.pwm_output(channel)[0]))
    return WiringTrip(
        wiring_fault,
        command,
        fault,
        fault_s,
        travel_at,
        turn_at,
        max_travel,
        max_turn,
        None if fault is None else (duty_after[0], duty_after[1]),
    )


def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m sim.runaway_margins", description=__doc__)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--wiring", action="store_true", help="the wiring faults instead")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = parser.parse_args(argv)
    if args.wiring:
        trips = [
            asdict(wiring_trip(fault, command, seed=args.seed))
            for command in ("velocity", "turn", "point")
            for fault in WIRING_FAULTS
        ]
        if args.json:
            print(json.dumps(trips))
            return 0
        for t in trips:
            name = "none" if t["fault"] is None else t["fault"].split(":", 1)[0]
            when = "" if t["fault_time_s"] is None else f" at {t['fault_time_s']:.3f} s"
            at = (
                ""
                if t["travel_at_fault_m"] is None
                else f", {t['travel_at_fault_m']:.3f} m, {t['turn_at_fault_rad']:.2f} rad"
            )
            print(
                f"{t['wiring_fault']:26s} {t['command']:8s} {name:22s}{when}{at}; "
                f"max travel {t['max_travel_m']:.3f} m, turn {t['max_turn_rad']:.2f} rad, "
                f"PWM after {t['pwm_after_fault']}"
            )
        return 0
    report: dict[str, Any] = {}
    worst_all = 0.0
    for name in (*PAPER_SCENARIOS, "demo"):
        margins = scenario_margins(name, args.seed)
        peaks = {key: max(m.peaks[key] for m in margins) for key in margins[0].peaks}
        faults = [f for m in margins for f in m.faults]
        report[name] = {"runs": len(margins), "peaks": peaks, "faults": faults}
        worst_all = max(worst_all, *peaks.values())
        if not args.json:
            text = ", ".join(f"{k} {v:.3f}" for k, v in peaks.items())
            print(f"{name:22s} {len(margins):2d} runs  {text}  faults: {len(faults)}")
    if args.json:
        print(json.dumps(report))
    else:
        print(f"largest fraction of a trip time reached: {worst_all:.3f}")
    return 0 if all(not r["faults"] for r in report.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
