"""Drive a calibration's moves one after another: the next once the robot rests at the target.

A calibration (:mod:`racbotd.calibration.odometry`, :mod:`racbotd.calibration.dynamics`) is
a list of ``SetPoint`` moves and a computation on what the robot recorded while doing them.
Both need the robot to stand still between moves (the odometry fit compares camera poses
averaged over those rests; the dynamics fit leaves them out), so a move is sent only when
the previous target is reached and the robot has stood still there for ``hold_s``.

:class:`ProgramRunner` is that sequencing, sans-IO: it is fed what the robot does (pose and
twist with their time: the daemon's Telemetry for ``racbotctl calibrate``, every tick's
output in the lock-step scenario ``racbot-sim scenario calibration``) and answers with the
next move to send, if one is due. The same runner drives both, so the scenario measures
what the operator's command does.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import protocol
from racbotd.control.conventions import wrap_angle
from racbotd.flight.format import Recording

__all__ = ["ProgramRunner", "RestCriteria", "recording_window"]


@dataclass(frozen=True)
class RestCriteria:
    """When the robot counts as resting at its target, and for how long it must.

    The tolerances are those of a finished setPoint (its hold reaches about a millimetre;
    1 cm and 0.03 rad leave room for a loaded robot); "still" admits the hold's own dither
    (a few mm/s, a few hundredths of a rad/s, for seconds on a robot that is not calibrated
    yet): the computations find the rests in the ticks themselves and follow that creep.
    """

    position_tolerance_m: float = 0.01
    heading_tolerance_rad: float = 0.03
    still_speed_mps: float = 0.006
    still_rate_radps: float = 0.03
    hold_s: float = 0.8
    """Time at rest before the next move [s]: enough camera frames (about 48 at 60 Hz) to
    average the rest pose to a fraction of a millimetre, after their latency."""
    timeout_s: float = 30.0
    """A move not at rest within this long after it was sent fails the run [s]."""


class ProgramRunner:
    """Sends ``moves`` in order, each once the robot rests at the previous one's target.

    Call :meth:`observe` with each new observation (monotonic on one clock); it returns the
    move to send now, or None. :attr:`done` once the last move has been held; :attr:`failed`
    holds the reason when a move timed out (nothing more is sent then).
    """

    def __init__(self, moves: Sequence[protocol.SetPoint], criteria: RestCriteria | None = None):
        if not moves:
            raise ValueError("a calibration program needs at least one move")
        self.moves = list(moves)
        """The moves as sent (a turn in place takes the position the robot had then)."""
        self._nominal = list(moves)
        self.criteria = criteria if criteria is not None else RestCriteria()
        self.index = -1  # the move in force (-1: none sent yet)
        self.sent_s = math.nan
        self.rest_since_s: float | None = None
        self.done = False
        self.failed: str | None = None
        self.rests: list[tuple[float, float]] = []
        """(start, end) of every completed rest [s]: the windows the computations may use."""

    @property
    def target(self) -> protocol.SetPoint | None:
        """The move in force."""
        return self.moves[self.index] if self.index >= 0 else None

    def at_rest(self, x_m: float, y_m: float, h_rad: float, v_mps: float, w_radps: float) -> bool:
        """Whether the robot stands still at the target in force."""
        target, c = self.target, self.criteria
        if target is None:
            return abs(v_mps) < c.still_speed_mps and abs(w_radps) < c.still_rate_radps
        if math.hypot(x_m - target.x_m, y_m - target.y_m) > c.position_tolerance_m:
            return False
        heading = target.heading_rad
        if heading is not None and abs(wrap_angle(h_rad - heading)) > c.heading_tolerance_rad:
            return False
        return abs(v_mps) < c.still_speed_mps and abs(w_radps) < c.still_rate_radps

    def observe(
        self, now_s: float, x_m: float, y_m: float, h_rad: float, v_mps: float, w_radps: float
    ) -> protocol.SetPoint | None:
        """The next move to send at ``now_s``, given the robot's pose and twist then."""
        if self.done or self.failed is not None:
            return None
        c = self.criteria
        if self.at_rest(x_m, y_m, h_rad, v_mps, w_radps):
            if self.rest_since_s is None:
                self.rest_since_s = now_s
            if now_s - self.rest_since_s < c.hold_s:
                return None
            if self.index >= 0:
                self.rests.append((self.rest_since_s, now_s))
            self.rest_since_s = None
            if self.index + 1 >= len(self.moves):
                self.done = True
                return None
            self.index += 1
            self.sent_s = now_s
            move = self._nominal[self.index]
            previous = self._nominal[self.index - 1] if self.index > 0 else None
            if previous is not None and (move.x_m, move.y_m) == (previous.x_m, previous.y_m):
                # A turn in place: at the point where the robot stands, not at the nominal
                # corner a millimetre away (a heading goal reached to the side is approached
                # again from behind: CONTROL.md, point stabilisation).
                move = move.model_copy(update={"x_m": x_m, "y_m": y_m})
                self.moves[self.index] = move
            return move
        self.rest_since_s = None
        if self.index >= 0 and now_s - self.sent_s > c.timeout_s:
            t = self.moves[self.index]
            heading = "" if t.heading_rad is None else f", {t.heading_rad:+.3f} rad"
            self.failed = (
                f"move {self.index + 1} of {len(self.moves)} (to {t.x_m:+.3f}, {t.y_m:+.3f} m"
                f"{heading}) not at rest within {c.timeout_s:g} s: the robot is at "
                f"{x_m:+.3f}, {y_m:+.3f} m, {h_rad:+.3f} rad, moving at {v_mps:+.3f} m/s, "
                f"{w_radps:+.3f} rad/s"
            )
        return None


def recording_window(recording: Recording, start_s: float, end_s: float) -> Recording:
    """The part of ``recording`` from ``start_s`` to ``end_s`` on the daemon's clock: its ticks,
    camera frames (by receive time), commands, true poses and faults of that time (a live
    calibration's moves within the daemon's whole recording)."""
    t = recording.ticks["time_s"]
    keep = (t >= start_s) & (t <= end_s)
    truth = recording.truth
    return dataclasses.replace(
        recording,
        ticks={name: column[keep] for name, column in recording.ticks.items()},
        commands=[c for c in recording.commands if start_s <= c.time_s <= end_s],
        vision=[v for v in recording.vision if start_s <= v.receive_s <= end_s],
        truth=truth[(truth[:, 0] >= start_s) & (truth[:, 0] <= end_s)],
        faults=[f for f in recording.faults if start_s <= f[0] <= end_s],
    )
