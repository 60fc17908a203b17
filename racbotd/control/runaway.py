"""Runaway and stall watch: each wheel's commanded torque against its measured motion.

A swapped motor lead or encoder channel turns a wheel's velocity feedback positive: the
controller drives that wheel away from its reference at full current and nothing else in
the loop notices. A blocked wheel or a dead (unplugged) encoder leaves a wheel driven hard
at zero measured speed. Fed every tick with what the control step knows, the monitor names
either once it has lasted long enough; the control loop then clears the PWM
(:class:`~racbotd.realtime.core.HardCore`).

Per wheel, over consecutive windows of :data:`WINDOW_S` (the conditions judged at each
window's end, from differences across it), with I the commanded current, tau the commanded
torque, s the measured rim speed (the encoder tracker's), s_d the desired rim speed
(v_d -+ b w_d / 2) and e = s_d - s:

- **driven hard**: |I| >= ``safety.driven_hard_current_fraction`` * ``control.motor.
  max_current_a`` at every tick of the window, tau of one sign;
- **runaway** (``wheel_runaway_<wheel>``): driven hard, the acceleration a (the window's
  speed difference over its length) against the torque by at least
  ``safety.runaway_accel_mps2``, and |e| grown across the window or the wheel moving
  against its torque; window after window for ``safety.runaway_time_s``. Braking does not
  match (the wheel then accelerates the torque's way), nor coasting (not driven hard); a
  push that overpowers the motors does, if it accelerates the wheel against them by more
  than the threshold for that long (CONTROL.md, "Runaway and stall protection");
- **stall** (``encoder_stalled_<wheel>``): driven hard, asked to move (|s_d| at least
  ``safety.stall_desired_speed_mps``), with the wheel's encoder speed (its exact count
  travels over the window: not the tracker, whose model input keeps a frozen counter
  reading 20-40 mm/s while it is driven) below ``safety.stall_speed_mps``, window after
  window for ``safety.stall_time_s``. A wheel held still on purpose (a setPoint held
  against a pull) is driven hard at zero speed too, but asked for a few cm/s at most.

Differences over 20 ms rather than per tick: a one-count step is 1.2 mm/s of encoder speed
there, the tracker's speed noise a few hundredths of a m/s^2 of acceleration, and a tick
costs a few additions and comparisons (both wheels share the window) except at a window's
end, where each wheel is judged. Functional core: no clock (the tick's interval is an
argument), no I/O; the state is plain values (:meth:`RunawayMonitor.state`) for the flight
recorder's snapshots.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from racbotd.control.state import Stateful

if TYPE_CHECKING:  # pydantic models at type-check time only (the control loop's process
    # gets the same values as plain attributes)
    from racbotd.config import ControlConfig, SafetyConfig
    from racbotd.control.interfaces import StepOutput

__all__ = [
    "OK",
    "RUNAWAY",
    "STALL",
    "WINDOW_S",
    "RunawayMonitor",
    "WheelWatch",
]

WINDOW_S = 0.02
"""Length of the windows the conditions are judged over [s]: 20 ticks at 1 kHz, twice the
encoder tracker's time constant (``control.encoder.speed_filter_time_constant_s``), so
the tracker's quantisation noise (about 0.1 mm/s of speed) is a few hundredths of a m/s^2
here, a one-count read a 1.2 mm/s encoder speed, and a runaway's acceleration (above
1 m/s^2 for seconds) is judged every twelfth of the 0.25 s it must last."""
_WINDOW_TOLERANCE_S = 5e-7
"""A window closes this close to its length (a sum of 1 ms intervals is not exact)."""

OK = 0
RUNAWAY = 1
STALL = 2


class WheelWatch(Stateful):
    """One wheel's part of the window and its timers: :meth:`open` at a window's start,
    :attr:`travel_m` and :attr:`steady` kept up by :meth:`RunawayMonitor.check` each tick,
    :meth:`judge` at the window's end (see the module docstring)."""

    __slots__ = (
        "_a_min",
        "_hard_a",
        "_moving",
        "_runaway_time_s",
        "_stall_speed",
        "_stall_time_s",
        "accel_mps2",
        "count_speed_mps",
        "error_mps",
        "error_start_mps",
        "forward",
        "peak_runaway_s",
        "peak_stall_s",
        "runaway_s",
        "speed_start_mps",
        "stall_s",
        "steady",
        "travel_m",
    )
    _STATE = (
        "travel_m",
        "speed_start_mps",
        "error_start_mps",
        "steady",
        "forward",
        "accel_mps2",
        "error_mps",
        "count_speed_mps",
        "runaway_s",
        "stall_s",
        "peak_runaway_s",
        "peak_stall_s",
    )

    def __init__(
        self,
        hard_current_a: float,
        runaway_accel_mps2: float,
        runaway_time_s: float,
        stall_speed_mps: float,
        stall_time_s: float,
        stall_desired_speed_mps: float,
    ) -> None:
        self._hard_a = hard_current_a
        self._a_min = runaway_accel_mps2
        self._runaway_time_s = runaway_time_s
        self._stall_speed = stall_speed_mps
        self._stall_time_s = stall_time_s
        self._moving = stall_desired_speed_mps
        self.peak_runaway_s = 0.0
        """Longest the runaway conditions held at a stretch since construction [s]."""
        self.peak_stall_s = 0.0
        """Longest the stall conditions held at a stretch since construction [s]."""
        self.reset()

    def reset(self) -> None:
        """Window and timers back to rest (the peaks are kept: they are the run's)."""
        self.travel_m = 0.0  # the encoder's, over the open window
        self.speed_start_mps = 0.0  # s where the window opened
        self.error_start_mps = 0.0  # |e| where the window opened
        self.steady = False  # driven hard at every tick of the window, tau of one sign
        self.forward = False  # tau > 0 where the window opened
        self.accel_mps2 = 0.0  # the last window's: its speed difference over its length
        self.error_mps = 0.0  # |e| at the last window's end
        self.count_speed_mps = 0.0  # the last window's encoder travel over its length
        self.runaway_s = 0.0
        self.stall_s = 0.0

    def open(self, current_a: float, torque_nm: float, speed_mps: float, error_mps: float) -> None:
        """A window starts at this tick (its values are the window's start)."""
        self.travel_m = 0.0
        self.speed_start_mps = speed_mps
        self.error_start_mps = error_mps
        self.steady = not -self._hard_a < current_a < self._hard_a
        self.forward = torque_nm > 0.0

    def judge(
        self,
        elapsed_s: float,
        current_a: float,
        torque_nm: float,
        speed_mps: float,
        desired_mps: float,
    ) -> int:
        """The window ends at this tick, ``elapsed_s`` after it opened: :data:`OK`,
        :data:`RUNAWAY` or :data:`STALL` (its timer reached its time); the next window
        opens here."""
        error = abs(desired_mps - speed_mps)
        check = current_a + torque_nm + error
        if check - check != 0.0:  # NaN or inf: nothing to judge (the step never sends it)
            self.reset()
            return OK
        self.error_mps = error
        accel = self.accel_mps2 = (speed_mps - self.speed_start_mps) / elapsed_s
        count_speed = self.count_speed_mps = self.travel_m / elapsed_s
        steady, forward = self.steady, self.forward
        grown = error > self.error_start_mps
        self.open(current_a, torque_nm, speed_mps, error)
        if not steady:
            self.runaway_s = self.stall_s = 0.0
            return OK
        if forward:  # tau's sign, one throughout the window
            against, backwards = -accel, speed_mps < 0.0
        else:
            against, backwards = accel, speed_mps > 0.0
        code = OK
        if against >= self._a_min and (grown or backwards):
            t = self.runaway_s = self.runaway_s + elapsed_s
            if t > self.peak_runaway_s:
                self.peak_runaway_s = t
            if t >= self._runaway_time_s:
                code = RUNAWAY
        else:
            self.runaway_s = 0.0
        moving = self._moving
        if -self._stall_speed < count_speed < self._stall_speed and not (
            -moving < desired_mps < moving
        ):
            t = self.stall_s = self.stall_s + elapsed_s
            if t > self.peak_stall_s:
                self.peak_stall_s = t
            if t >= self._stall_time_s and code == OK:
                code = STALL
        else:
            self.stall_s = 0.0
        return code


class RunawayMonitor:
    """Both wheels' :class:`WheelWatch` over one window; :meth:`check` once per tick with
    the step's output.

    Args:
        safety: ``runaway_time_s``, ``stall_time_s``, ``driven_hard_current_fraction``,
            ``runaway_accel_mps2``, ``stall_speed_mps``, ``stall_desired_speed_mps`` (a
            :class:`~racbotd.config.SafetyConfig` or the same plain values).
        control: ``motor.max_current_a`` and ``geometry.wheelbase_m``.
        window_s: the window's length (:data:`WINDOW_S`).

    Read once here; :meth:`check` looks nothing up.
    """

    __slots__ = (
        "_half_b",
        "_hard_a",
        "_max_a",
        "_runaway_time_s",
        "_stall_speed",
        "_stall_time_s",
        "_window_s",
        "elapsed_s",
        "left",
        "primed",
        "right",
    )

    def __init__(
        self,
        safety: SafetyConfig | Any,
        control: ControlConfig | Any,
        window_s: float = WINDOW_S,
    ) -> None:
        self._max_a = float(control.motor.max_current_a)
        self._hard_a = float(safety.driven_hard_current_fraction) * self._max_a
        self._half_b = 0.5 * float(control.geometry.wheelbase_m)
        self._runaway_time_s = float(safety.runaway_time_s)
        self._stall_time_s = float(safety.stall_time_s)
        self._stall_speed = float(safety.stall_speed_mps)
        self._window_s = window_s - _WINDOW_TOLERANCE_S
        args = (
            self._hard_a,
            float(safety.runaway_accel_mps2),
            self._runaway_time_s,
            self._stall_speed,
            self._stall_time_s,
            float(safety.stall_desired_speed_mps),
        )
        self.left = WheelWatch(*args)
        self.right = WheelWatch(*args)
        self.primed = False  # a window is open (else one opens at the next good tick)
        self.elapsed_s = 0.0  # since the open window's start

    def reset(self) -> None:
        """Back to rest (a cleared fault, a restarted step); the peaks are kept."""
        self.primed = False
        self.elapsed_s = 0.0
        self.left.reset()
        self.right.reset()

    def check(self, out: StepOutput, travel_left_m: float, travel_right_m: float) -> str | None:
        """One tick: the step's output and the wheels' exact travels over the tick [m]
        (counter deltas); None, or the reason to fault, starting with its name.

        A tick with non-finite speeds or a non-positive interval (the step's INIT and
        FAULT ticks) restarts the window and the timers."""
        dt = out.dt_s
        s_l = out.wheel_speed_left_mps
        s_r = out.wheel_speed_right_mps
        check = dt + s_l + s_r + travel_left_m + travel_right_m
        if not (dt > 0.0 and check - check == 0.0):  # NaN or inf in any: NaN here
            if self.primed:
                self.reset()
            return None
        left, right = self.left, self.right
        i_l = out.current_left_a
        i_r = out.current_right_a
        if not self.primed:
            self.primed = True
            self.elapsed_s = 0.0
            hb = self._half_b * out.w_d_radps
            v_d = out.v_d_mps
            left.open(i_l, out.torque_left_nm, s_l, abs(v_d - hb - s_l))
            right.open(i_r, out.torque_right_nm, s_r, abs(v_d + hb - s_r))
            return None
        left.travel_m += travel_left_m
        right.travel_m += travel_right_m
        hard_a = self._hard_a
        if left.steady and (-hard_a < i_l < hard_a or (out.torque_left_nm > 0.0) != left.forward):
            left.steady = False
        if right.steady and (
            -hard_a < i_r < hard_a or (out.torque_right_nm > 0.0) != right.forward
        ):
            right.steady = False
        elapsed = self.elapsed_s = self.elapsed_s + dt
        if elapsed < self._window_s:
            return None
        # The window's end: each wheel judged, the next window opens at this tick.
        self.elapsed_s = 0.0
        hb = self._half_b * out.w_d_radps
        v_d = out.v_d_mps
        code_l = left.judge(elapsed, i_l, out.torque_left_nm, s_l, v_d - hb)
        code_r = right.judge(elapsed, i_r, out.torque_right_nm, s_r, v_d + hb)
        if code_l != OK:
            return self._reason("left", code_l, left, i_l, out.torque_left_nm)
        if code_r != OK:
            return self._reason("right", code_r, right, i_r, out.torque_right_nm)
        return None

    def _reason(
        self, wheel: str, code: int, watch: WheelWatch, current_a: float, torque_nm: float
    ) -> str:
        share = abs(current_a) / self._max_a if self._max_a > 0.0 else math.inf
        if code == RUNAWAY:
            return (
                f"wheel_runaway_{wheel}: commanded torque {torque_nm:+.4f} N*m "
                f"({current_a:+.3f} A, {share:.0%} of max) but the wheel accelerated at "
                f"{watch.accel_mps2:+.2f} m/s^2 for {watch.runaway_s:.3f} s, "
                f"{watch.error_mps:.2f} m/s off its desired speed (a motor lead or the "
                "encoder reversed? racbotd hw-check)"
            )
        return (
            f"encoder_stalled_{wheel}: commanded {current_a:+.3f} A ({share:.0%} of max) "
            f"for {watch.stall_s:.3f} s but the encoder moved at "
            f"{1000.0 * watch.count_speed_mps:+.1f} mm/s (below "
            f"{1000.0 * self._stall_speed:g} mm/s: a blocked wheel, or a dead or unplugged "
            "encoder? racbotd hw-check)"
        )

    def peaks(self) -> dict[str, float]:
        """The longest stretch each condition held, as a fraction of its time (1 or more:
        it tripped, at the end of a window): ``runaway_left``, ``runaway_right``,
        ``stall_left``, ``stall_right`` (the margin of a run that must not trip)."""
        rt, st = self._runaway_time_s, self._stall_time_s
        return {
            "runaway_left": self.left.peak_runaway_s / rt,
            "runaway_right": self.right.peak_runaway_s / rt,
            "stall_left": self.left.peak_stall_s / st,
            "stall_right": self.right.peak_stall_s / st,
        }

    def state(self) -> list[Any]:
        """The window and both wheels' evolving values, plain (left, right)."""
        return [self.primed, self.elapsed_s, self.left.state(), self.right.state()]

    def restore(self, state: list[Any]) -> None:
        """Set the state from :meth:`state`."""
        self.primed, self.elapsed_s, left, right = state
        self.left.restore(left)
        self.right.restore(right)
