"""HardCore (the control loop's tick) on the in-process card model, in simulated time.

What a user of the robot relies on: the control loop stops the robot on its own when the
soft side goes quiet; a Halt drops what was offered before it; the explicit state (what a
flight recording starts each file with) restores a core that continues bit for bit; and the
control loop's process imports nothing heavy (no pydantic, numpy, filterpy, protocol,
asyncio or logging).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import msgpack

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control import Pose
from racbotd.realtime.core import HardCore
from sim.lockstep import Lockstep

DT = 0.001


def _velocity(speed: float = 0.3) -> protocol.SetVelocity:
    return protocol.SetVelocity(seq=1, stamp_s=0.0, angle_rad=0.0, speed_mps=speed)


def _true_speed(sim: Lockstep) -> float:
    return abs(sim.robot.state.v_mps)


def test_the_loop_stops_the_robot_itself_when_the_soft_side_goes_quiet() -> None:
    config = RacbotdConfig.model_validate({"safety": {"command_timeout_s": 30.0}})
    sim = Lockstep(config, start=Pose(0.0, 0.0, 0.0))
    sim.command(_velocity())
    sim.run(1.5)
    assert _true_speed(sim) > 0.25
    hard = sim.hard
    # The soft side stops talking: ticks go on (the shell ticks the core), nothing is heard.
    quiet = config.safety.soft_timeout_s
    t = sim.time_s
    for _ in range(round((quiet - 0.01) / DT)):
        t += DT
        sim.robot.advance(DT)
        hard.tick(t)
    assert hard.plan.mode == "velocity"  # not yet
    events = []
    for _ in range(round(1.5 / DT)):
        t += DT
        sim.robot.advance(DT)
        hard.tick(t)
        events += hard.events
        hard.events.clear()
    assert [e[0] for e in events] == ["soft_timeout"]
    assert events[0][3] > quiet
    assert hard.plan.mode == "halted"
    assert _true_speed(sim) < 0.02  # a controlled stop, under the loop's own control
    assert hard.fault_reason is None


def test_a_halt_drops_the_plan_and_kick_offered_before_it() -> None:
    sim = Lockstep(start=Pose(0.0, 0.0, 0.0))
    sim.run(0.05)
    hard = sim.hard
    sim.soft.command(_velocity(), "brain", sim.time_s)
    sim.soft.command(protocol.Kick(seq=2, stamp_s=0.0, power=1.0), "brain", sim.time_s)
    # Deliver the plan and the kick, but not yet the tick: then a Halt.
    for message in sim.soft.outbox:
        hard.handle(message, sim.time_s)
    sim.soft.outbox.clear()
    hard.halt(sim.time_s, 999)
    record = sim.tick()
    assert record.inputs.plan_id == 999 and hard.plan.mode == "halted"
    assert hard.kick is None and not sim.robot.kicker_on
    sim.run(0.1)
    assert sim.robot.kicker_pulses == [] and _true_speed(sim) < 0.01


def test_the_explicit_state_restores_a_core_that_continues_bit_for_bit() -> None:
    """Two identical runs; the second core is rebuilt halfway from the first's msgpack'd
    state on a fresh driver over the same card model: the outputs go on identically."""

    def run(rebuild: bool) -> list[str]:
        sim = Lockstep(start=Pose(0.0, 0.0, 0.0), seed=3)
        sim.command(_velocity(0.4))
        sim.run(0.7)
        sim.command(protocol.SetPoint(seq=3, stamp_s=0.0, x_m=0.6, y_m=0.3, heading_rad=1.0))
        sim.run(0.3)
        if rebuild:
            state = msgpack.unpackb(msgpack.packb(sim.hard.state()), strict_map_key=False)
            fresh = HardCore(sim.config, sim.driver)
            fresh.restore(state)
            sim.hard = fresh
        return [repr(o) for o in sim.run(1.5).outputs]

    assert run(rebuild=True) == run(rebuild=False)


def test_the_control_loops_process_imports_nothing_heavy() -> None:
    # What `python -m racbotd.realtime` imports (its __main__ only adds sys and main()).
    code = (
        "import json, sys\n"
        "import racbotd.realtime.process\n"
        "heavy = ('pydantic', 'numpy', 'filterpy', 'scipy', 'protocol', 'asyncio', 'logging')\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules} & set(heavy))))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert json.loads(out.stdout) == []


def test_a_deadman_stop_is_the_loops_own_and_counted_once() -> None:
    config = RacbotdConfig.model_validate({"safety": {"command_timeout_s": 0.3}})
    sim = Lockstep(config, start=Pose(0.0, 0.0, 0.0))
    sim.command(_velocity())
    sim.run(0.25)
    assert sim.hard.plan.mode == "velocity"
    sim.run(0.1)
    assert sim.hard.plan.mode == "halted" and sim.soft.mode == "halted"
    assert sim.soft.counters.deadman_stops == 1
    sim.run(1.5)
    assert sim.soft.counters.deadman_stops == 1 and math.isclose(
        _true_speed(sim), 0.0, abs_tol=0.02
    )


def test_cpu_affinity_counts_negative_cpus_from_the_last_allowed_and_skips_one_cpu() -> None:
    from racbotd.realtime.process import affinity_cpus

    default = RacbotdConfig().scheduler.cpu_affinity
    assert affinity_cpus(default, {0, 1}) == {1}  # the default: the last CPU
    assert affinity_cpus(default, {2, 5, 7}) == {7}  # of those the process may use
    assert affinity_cpus([-1, -2], {0, 1, 2, 3}) == {2, 3}
    assert affinity_cpus([0, -1], {0, 1, 2}) == {0, 2}
    assert affinity_cpus([-3], {0, 1}) == set()  # beyond the allowed ones: left out
    assert affinity_cpus(default, {0}) == set()  # one CPU: no pin
    assert affinity_cpus([], {0, 1}) == set()
