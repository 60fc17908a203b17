"""Binary interpreter, eq. (28): counter deltas -> wheel displacements and speeds.

Counters are unsigned ``counter_bits``-wide and wrap; the signed delta between two reads is
``((new - old + 2**(n-1)) mod 2**n) - 2**(n-1)``, exact as long as a wheel moves less than
half the counter range per tick.

Quantisation at 1 kHz: one count is 2 pi / (2048 * 3.71) rad of wheel = 24.8 um of rim at
r = 30 mm, so a single-tick difference resolves speed in steps of 24.8 mm/s; at 0.3 m/s a
wheel moves only ~12 counts per tick and the raw estimate jitters by +-8 %. The velocity loop
would amplify that jitter (k_v m / r ~ 1 N*m per m/s). Each wheel therefore runs a
fading-memory alpha-beta tracker on its (unwrapped) angle in counts::

    predict   p = theta + omega dt
    residual  r = counts - p
    update    theta = p + alpha r,   omega = omega + (beta / dt) r
    alpha = 1 - q^2, beta = (1 - q)^2, q = exp(-dt / tau)

This is the steady-state Kalman filter of a constant-velocity model (Kalata/Brookner):
zero steady-state error at constant speed and a velocity noise far below the one-tick
quantisation (tests/control/test_blocks.py measures it). A plain alpha-beta tracker lags
by about (alpha/beta) dt under acceleration (~20 ms here); the control step removes that
bias by feeding the acceleration its own model predicts for the last interval as a known
input (predict with omega + a dt), so the tracker only corrects the model's error.
Displacements for odometry use the exact integer deltas, never the filtered speed.

Plausibility: a delta implying a rim speed above ``encoder.max_wheel_speed_mps`` (plus
:data:`GLITCH_SLACK_COUNTS`) cannot be motion: noise on the encoder lines or a bad bus read.
It is rejected and counted (:attr:`WheelEncoders.glitches`); that wheel's travel over the
tick is the tracker's prediction instead, and the next delta is taken from the glitched
read (a counter that jumped stays jumped; a single bad read costs two rejections).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from racbotd.control.conventions import TWO_PI
from racbotd.control.state import Stateful

if TYPE_CHECKING:  # pydantic models at type-check time only: the control loop's
    # process never imports pydantic (it gets the validated values as plain attributes)
    from racbotd.config import DrivetrainConfig, EncoderConfig, RobotGeometryConfig

__all__ = ["GLITCH_SLACK_COUNTS", "AlphaBetaTracker", "WheelEncoders", "counter_delta"]

_exp = math.exp

GLITCH_SLACK_COUNTS = 4
"""Counts allowed above the speed bound of one read: quadrature edges a read can straddle."""


def counter_delta(new: int, old: int, bits: int = 32) -> int:
    """Signed difference of two wrapping ``bits``-wide counter reads."""
    half = 1 << (bits - 1)
    return ((new - old + half) % (1 << bits)) - half


class AlphaBetaTracker(Stateful):
    """Fading-memory alpha-beta tracker of one angle (any unit) and its rate."""

    __slots__ = ("_alpha", "_beta", "_dt", "_tau", "omega", "theta")
    _STATE = ("_dt", "_alpha", "_beta", "theta", "omega")

    def __init__(self, time_constant_s: float) -> None:
        self._tau = time_constant_s
        self._dt = -1.0
        self._alpha = 0.0
        self._beta = 0.0
        self.theta = 0.0
        self.omega = 0.0

    def reset(self, theta: float, omega: float = 0.0) -> None:
        """Restart at ``theta`` with rate ``omega``."""
        self.theta = theta
        self.omega = omega

    def update(self, measured: float, dt_s: float, accel: float = 0.0) -> float:
        """Fuse one measurement taken ``dt_s`` after the previous; return the rate.

        ``accel`` is the known input (expected angular acceleration over the interval);
        with it the prediction carries no lag bias while the plant follows the model.
        """
        if dt_s != self._dt:  # gains depend on dt only; recompute when it changes
            q = _exp(-dt_s / self._tau)
            self._alpha = 1.0 - q * q
            self._beta = (1.0 - q) * (1.0 - q)
            self._dt = dt_s
        p = self.theta + (self.omega + 0.5 * accel * dt_s) * dt_s
        r = measured - p
        self.theta = p + self._alpha * r
        self.omega += accel * dt_s + self._beta / dt_s * r
        return self.omega


class WheelEncoders(Stateful):
    """Both wheels' counters -> rim displacements [m] and rim speeds [m/s], left first."""

    __slots__ = (
        "_bits",
        "_half",
        "_left",
        "_m_per_count_l",
        "_m_per_count_r",
        "_max_counts_per_s",
        "_mod",
        "_old_l",
        "_old_r",
        "_right",
        "_total_l",
        "_total_r",
        "glitches",
    )
    _STATE = ("glitches", "_left", "_right", "_old_l", "_old_r", "_total_l", "_total_r")

    def __init__(
        self, encoder: EncoderConfig, drivetrain: DrivetrainConfig, geometry: RobotGeometryConfig
    ) -> None:
        self._bits = encoder.counter_bits
        self._half = 1 << (self._bits - 1)
        self._mod = 1 << self._bits
        counts_per_wheel_rev = encoder.counts_per_motor_rev * drivetrain.gear_ratio
        # Each wheel's counts with its own radius (calibrated radii differ by a few %).
        self._m_per_count_l = TWO_PI * geometry.radius_left_m / counts_per_wheel_rev
        self._m_per_count_r = TWO_PI * geometry.radius_right_m / counts_per_wheel_rev
        self._max_counts_per_s = encoder.max_wheel_speed_mps / min(
            self._m_per_count_l, self._m_per_count_r
        )
        self.glitches = 0
        """Counter reads rejected as implausible, both wheels, since construction."""
        self._left = AlphaBetaTracker(encoder.speed_filter_time_constant_s)
        self._right = AlphaBetaTracker(encoder.speed_filter_time_constant_s)
        self._old_l = 0
        self._old_r = 0
        self._total_l = 0
        self._total_r = 0

    @property
    def metres_per_count(self) -> tuple[float, float]:
        """Rim travel of one count (left, right) [m]."""
        return self._m_per_count_l, self._m_per_count_r

    def reset(self, counts_left: int, counts_right: int) -> None:
        """Latch the current counter values; speeds restart at zero."""
        self._old_l = counts_left
        self._old_r = counts_right
        self._total_l = 0
        self._total_r = 0
        self._left.reset(0.0)
        self._right.reset(0.0)

    def restart_speed(self, speed_left_mps: float = 0.0, speed_right_mps: float = 0.0) -> None:
        """Re-initialise the trackers at the present angle (after a timing fault)."""
        self._left.reset(float(self._total_l), speed_left_mps * (1.0 / self._m_per_count_l))
        self._right.reset(float(self._total_r), speed_right_mps * (1.0 / self._m_per_count_r))

    def update(
        self,
        counts_left: int,
        counts_right: int,
        dt_s: float | None,
        accel_left_mps2: float = 0.0,
        accel_right_mps2: float = 0.0,
        elapsed_s: float | None = None,
    ) -> tuple[float, float, float, float]:
        """Return (d_left, d_right, speed_left, speed_right); no speed update if dt is None.

        ``accel_*`` are the rim accelerations the controller expects over the interval
        (known input of the trackers, see module docstring); zero gives a plain tracker.
        ``elapsed_s``: time since the previous read for the plausibility bound (the step
        passes it even when ``dt_s`` is None after a timing fault); None: ``dt_s``; no
        check without either (or when not > 0).
        """
        half = self._half
        mod = self._mod
        dl = ((counts_left - self._old_l + half) % mod) - half
        dr = ((counts_right - self._old_r + half) % mod) - half
        self._old_l = counts_left
        self._old_r = counts_right
        elapsed = dt_s if elapsed_s is None else elapsed_s
        if elapsed is not None and elapsed > 0.0:
            bound = self._max_counts_per_s * elapsed + GLITCH_SLACK_COUNTS
            if not -bound <= dl <= bound:
                dl = self._glitch(self._left, elapsed, bound)
            if not -bound <= dr <= bound:
                dr = self._glitch(self._right, elapsed, bound)
        self._total_l += dl
        self._total_r += dr
        m_l, m_r = self._m_per_count_l, self._m_per_count_r
        if dt_s is None:
            return dl * m_l, dr * m_r, self._left.omega * m_l, self._right.omega * m_r
        sl = self._left.update(float(self._total_l), dt_s, accel_left_mps2 * (1.0 / m_l))
        sr = self._right.update(float(self._total_r), dt_s, accel_right_mps2 * (1.0 / m_r))
        return dl * m_l, dr * m_r, sl * m_l, sr * m_r

    def _glitch(self, tracker: AlphaBetaTracker, elapsed_s: float, bound: float) -> int:
        """Count a rejected read; the wheel's travel is its tracked speed over the interval."""
        self.glitches += 1
        predicted = tracker.omega * elapsed_s
        if not math.isfinite(predicted):
            return 0
        return round(max(-bound, min(bound, predicted)))
