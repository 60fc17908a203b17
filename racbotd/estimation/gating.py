"""Outlier gate threshold and the relocation detector.

Gate: a frame whose squared Mahalanobis distance d^2 = y^T S^-1 y (y the wrapped innovation,
S = H P H^T + R) exceeds the chi-square quantile of 3 degrees of freedom is rejected. The
quantile is solved once, at construction, from the distribution's closed form (below).

Relocation: a robot lifted and put down makes every frame inconsistent with the estimate.
``relocation_frames`` consecutive rejected frames that agree with each other (all within a
radius and a heading of the newest) are a real jump, not an outlier; the filter re-starts at
the newest of them. A single accepted frame ends the run.
"""

from __future__ import annotations

import math

from racbotd.config import GatingConfig
from racbotd.control.conventions import angle_diff

__all__ = ["RelocationDetector", "chi_square_survival", "chi_square_threshold"]


def chi_square_survival(x: float, dof: int) -> float:
    """P(X > ``x``) for X chi-square with ``dof`` (integer >= 1) degrees of freedom.

    The closed form of the regularised upper gamma function Q(dof/2, x/2): for even ``dof``
    a finite Poisson sum, for odd ``dof`` erfc plus a finite sum. Every term is positive, so
    the tail keeps its relative precision.
    """
    if x <= 0.0:
        return 1.0
    half = 0.5 * x
    log_half = math.log(half)
    if dof % 2 == 0:
        return sum(math.exp(j * log_half - half - math.lgamma(j + 1.0)) for j in range(dof // 2))
    terms = (
        math.exp((j - 0.5) * log_half - half - math.lgamma(j + 0.5)) for j in range(1, dof // 2 + 1)
    )
    return math.erfc(math.sqrt(half)) + sum(terms)


def chi_square_threshold(probability: float, dof: int = 3) -> float:
    """The chi-square quantile: P(d^2 <= threshold) = ``probability`` for a consistent frame.

    Solved by bisection on :func:`chi_square_survival` to machine precision (a test checks it
    against SciPy's ``chdtri``). Not SciPy's own: importing ``scipy.special`` took 0.3 s of
    the daemon's start-up, for one number.
    """
    if not 0.0 < probability < 1.0 or dof < 1:
        raise ValueError(f"need 0 < probability < 1 and dof >= 1, got {probability}, {dof}")
    tail = 1.0 - probability
    low, high = 0.0, float(dof)
    while chi_square_survival(high, dof) > tail:
        low, high = high, 2.0 * high
    for _ in range(200):
        middle = 0.5 * (low + high)
        if middle in (low, high):
            break
        if chi_square_survival(middle, dof) > tail:
            low = middle
        else:
            high = middle
    return 0.5 * (low + high)


class RelocationDetector:
    """Counts consecutive rejected frames and says when they form a consistent relocation."""

    __slots__ = ("_h", "_n", "_r", "_run")

    def __init__(self, config: GatingConfig) -> None:
        self._n = config.relocation_frames
        self._r = config.relocation_radius_m
        self._h = config.relocation_heading_rad
        self._run: list[tuple[float, float, float]] = []

    @property
    def consecutive_rejections(self) -> int:
        """Rejected frames since the last accepted one (bounded by relocation_frames)."""
        return len(self._run)

    def accepted(self) -> None:
        """A frame passed the gate: the run ends."""
        self._run.clear()

    def rejected(self, x_m: float, y_m: float, h_rad: float) -> bool:
        """Record a rejected frame; True when the last ``relocation_frames`` agree."""
        run = self._run
        run.append((x_m, y_m, h_rad))
        if len(run) > self._n:
            del run[0]
        if len(run) < self._n:
            return False
        for x, y, h in run:
            if math.hypot(x - x_m, y - y_m) > self._r or abs(angle_diff(h, h_rad)) > self._h:
                return False
        run.clear()
        return True

    # --- explicit state (flight-recorder snapshots) -------------------------------------------
    def state(self) -> list[list[float]]:
        """The run of rejected frames, as plain lists (msgpack-able)."""
        return [list(frame) for frame in self._run]

    def restore(self, state: list[list[float]]) -> None:
        """Set the run from :meth:`state`."""
        self._run = [(float(x), float(y), float(h)) for x, y, h in state]
