"""The card's register window failing under the control loop, in lock-step (both cores).

What a user relies on when the card or its bus misbehaves: reads failing fault at once with
the PWM cleared, without a line per tick, and a command clears the fault once the card
answers; writes failing mean the loop stops touching the card and leaves it to its own
watchdog; a Halt whose PWM clear fails still stops the robot. The register model fails the
accesses (``inject_fault``); the true robot is the plant behind it.
"""

from __future__ import annotations

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control import Pose
from racbotd.daemon.core import Accepted, Refused
from racbotd.fpga import hostmot4 as hm
from sim.lockstep import Lockstep

REST_SPEED_MPS = 0.01


def _sim() -> Lockstep:
    config = RacbotdConfig.model_validate({"safety": {"command_timeout_s": 30.0}})
    return Lockstep(config, start=Pose(0.0, 0.0, 0.0))


def _velocity(seq: int, speed: float = 0.3) -> protocol.SetVelocity:
    return protocol.SetVelocity(seq=seq, stamp_s=0.0, angle_rad=0.0, speed_mps=speed)


def _drive_cut(sim: Lockstep) -> bool:
    """No drive at the H-bridges: both duties zero or their bridges disabled."""
    card, fpga = sim.robot.card, sim.config.fpga
    outputs = [card.pwm_output(c) for c in (fpga.pwm_channel_left, fpga.pwm_channel_right)]
    return all(duty == 0.0 or not enabled for duty, enabled in outputs)


def _speed(sim: Lockstep) -> float:
    return abs(sim.truth.v_mps)


def _comes_to_rest(sim: Lockstep, within_s: float = 8.0) -> bool:
    """The robot, undriven all along, comes to rest within ``within_s`` (no drive, no brake:
    it coasts on its friction)."""
    for _ in range(round(within_s / 0.1)):
        sim.run(0.1, record=False)
        if not _drive_cut(sim):
            return False
        if _speed(sim) < REST_SPEED_MPS:
            return True
    return False


def _fault_lines(sim: Lockstep) -> list[str]:
    return [line for line in sim.soft.events if line.startswith("FAULT")]


def test_reads_failing_fault_at_once_pwm_cleared_and_a_command_clears_it_later() -> None:
    sim = _sim()
    assert isinstance(sim.command(_velocity(1)), Accepted)
    sim.run(1.0)
    assert _speed(sim) > 0.25 and not _drive_cut(sim)
    exceptions_before = sim.soft.counters.tick_exceptions
    sim.robot.card.inject_fault("read", None, count=0)  # every read, until cleared
    sim.tick()
    assert sim.soft.mode == "fault" and _drive_cut(sim)  # the same tick
    assert "latch_and_read_counts" in sim.soft.fault_reason
    assert _comes_to_rest(sim)
    # One line for the reason, not one per tick; every raising tick is counted (what keeps
    # WATCHDOG=1 from systemd).
    assert len(_fault_lines(sim)) == 1, _fault_lines(sim)
    assert sim.soft.counters.tick_exceptions - exceptions_before >= 1000
    assert sim.soft.counters.faults == 1
    # While the card does not answer, a command cannot clear the fault: the robot stays.
    sim.command(_velocity(2))
    sim.run(0.3)
    assert sim.soft.mode == "fault" and _speed(sim) < REST_SPEED_MPS
    assert any("could not be cleared" in line for line in sim.soft.events)
    # The card answers again: the next motion command clears the fault and drives.
    sim.robot.card.clear_faults()
    assert isinstance(sim.command(_velocity(3)), Accepted)
    sim.run(1.0)
    assert sim.soft.mode == "velocity" and sim.soft.fault_reason is None
    assert _speed(sim) > 0.25 and not _drive_cut(sim)


def test_writes_failing_leave_the_card_to_its_watchdog_and_the_robot_coasts() -> None:
    sim = _sim()
    sim.command(_velocity(1))
    sim.run(1.0)
    card = sim.robot.card
    card.inject_fault("write", None, count=0)
    sim.tick()
    assert sim.soft.card_dead and sim.hard.card_dead
    assert "clearing the PWM failed" in sim.soft.fault_reason
    accesses = card.access_count
    timeout_s = sim.config.fpga.watchdog_timeout_us * 1e-6
    sim.run(timeout_s + 0.002)
    assert card.watchdog_tripped and _drive_cut(sim)  # the card's own watchdog
    assert card.peek("gmode") & hm.GMODE_PWM_ENABLE == 0
    # Commands are still answered: a Halt Ack, motion refused, and the card left alone.
    refused = sim.command(_velocity(2))
    assert isinstance(refused, Refused) and refused.code == "fault_active"
    assert isinstance(sim.command(protocol.Halt(seq=3, stamp_s=0.0)), Accepted)
    assert _comes_to_rest(sim)
    assert card.access_count == accesses


def test_a_halt_whose_pwm_clear_fails_still_stops_the_robot() -> None:
    sim = _sim()
    sim.command(_velocity(1))
    sim.run(1.0)
    sim.robot.card.inject_fault("write", hm.REG_GCONTREG, count=1)  # the Halt's clear-all
    halt = sim.command(protocol.Halt(seq=2, stamp_s=0.0))
    assert isinstance(halt, Accepted)
    assert sim.soft.mode == "fault" and "Halt" in sim.soft.fault_reason
    assert _drive_cut(sim)  # the fault path's own clear went through
    assert _comes_to_rest(sim)
