"""History records of the latency-compensating EKF: odometry intervals and their states.

A :class:`Record` is one prediction interval (t0, t1]: the raw per-tick wheel travels of
that interval (kept so that a late frame can split it at its capture time), their exact
SE(2) composition (midpoint rule per tick, eqs. (32)-(34)), the sums the process noise and
the calibrating model need, the vision frames fused at t1 and the posterior (x, P) at t1.
The filter state at t0 is the previous record's posterior (or the history's base state).

Why per-tick travels and composed increments: composing the per-tick midpoint steps is exact
for the mean (each step is a rigid transform of the body frame), so one EKF predict per
interval gives the same mean as one per tick, and a replay costs one predict per interval
instead of one per tick.
"""

from __future__ import annotations

import math

__all__ = ["Record", "Tick", "compose", "split_ticks"]

Tick = tuple[float, float, float]
"""(tick end time [s], left wheel travel [m], right wheel travel [m]) over (t_prev, t]."""

_cos = math.cos
_sin = math.sin


class Record:
    """One prediction interval of the history (see module docstring)."""

    __slots__ = (
        "abs_d_m",
        "abs_h_rad",
        "bh_rad",
        "bx_m",
        "by_m",
        "frames",
        "p",
        "sum_left_m",
        "sum_right_m",
        "t0_s",
        "t1_s",
        "ticks",
        "x",
    )

    def __init__(self, t0_s: float, t1_s: float, ticks: list[Tick], inv_b: float) -> None:
        self.t0_s = t0_s
        self.t1_s = t1_s
        self.ticks = ticks
        (
            self.bx_m,
            self.by_m,
            self.bh_rad,
            self.sum_left_m,
            self.sum_right_m,
            self.abs_d_m,
            self.abs_h_rad,
        ) = compose(ticks, inv_b)
        self.frames: list[object] = []  # measurement vectors fused at t1, in fusion order
        self.x: object = None  # posterior state at t1 (numpy column), set by the filter
        self.p: object = None  # posterior covariance at t1


def compose(
    ticks: list[Tick], inv_b: float, k_left: float = 1.0, k_right: float = 1.0
) -> tuple[float, float, float, float, float, float, float]:
    """Exact SE(2) composition of the ticks' midpoint steps, in the body frame at the start.

    Returns (bx, by, bh, sum_left, sum_right, sum |dd|, sum |dh|); travels are multiplied by
    the wheel scales ``k_*`` for the increment, the sums are raw.
    """
    bx = by = bh = sl = sr = ad = ah = 0.0
    for _, dl, dr in ticks:
        sl += dl
        sr += dr
        dl *= k_left
        dr *= k_right
        dd = 0.5 * (dl + dr)
        dh = (dr - dl) * inv_b
        hm = bh + 0.5 * dh
        bx += dd * _cos(hm)
        by += dd * _sin(hm)
        bh += dh
        ad += abs(dd)
        ah += abs(dh)
    return bx, by, bh, sl, sr, ad, ah


def split_ticks(ticks: list[Tick], t0_s: float, t_s: float) -> tuple[list[Tick], list[Tick]]:
    """Split ticks of (t0, ...] at ``t_s``; the tick straddling ``t_s`` is shared linearly.

    Linear sharing keeps the split exact to first order in the straddling tick's motion
    (sub-millisecond) instead of rounding the capture time to a tick.
    """
    before: list[Tick] = []
    after: list[Tick] = []
    t_prev = t0_s
    for tick in ticks:
        t, dl, dr = tick
        if t <= t_s:
            before.append(tick)
        elif t_prev >= t_s:
            after.append(tick)
        else:
            f = (t_s - t_prev) / (t - t_prev)
            before.append((t_s, f * dl, f * dr))
            after.append((t, (1.0 - f) * dl, (1.0 - f) * dr))
        t_prev = t
    return before, after
