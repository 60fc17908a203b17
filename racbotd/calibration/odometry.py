"""Odometry calibration under vision: the two wheel radii and the effective wheelbase.

The robot drives UMBmark squares (Borenstein and Feng 1996) of side L, N clockwise then N
counter-clockwise, with point turns at the corners (:func:`square_program`), and stands
still at every corner before and after each turn. It is driven in closed loop on the EKF
with vision, so it follows the squares whatever its geometry error; this module compares
the encoders' raw travel with the camera poses. Functional core: no I/O, no clock.

**Rests and segments** (:func:`segment_run`). A tick is at rest when, over a sliding window
of ``window_s`` containing it, each wheel's cumulative travel stays within ``travel_m``
(its range, so a closed-loop hold's back-and-forth of a fraction of a millimetre and the
counters' one-count dither stay at rest; any real move leaves it within a few ms). A rest's
camera frames are those received in ``[start + latency_margin_s, end]`` (captured inside the
rest, ~80 ms before they arrive). Each is moved to the rest's reference tick (the frames'
mean capture tick, receive time minus ``vision_latency_s``) by the configured odometry's
motion between its capture and that tick, which takes out the hold's small corrections;
the rest's pose is the mean of the moved frames, heading averaged on the circle, after
rejecting those farther than ``outlier_sigmas`` robust sigmas from the median. Each motion
between two consecutive rests that have a pose is a segment: its ticks' travels
``d_left_m``, ``d_right_m`` (the configured radii's, as
:meth:`racbotd.realtime.odometry.CorrectedOdometry.propagate` gets them) from one reference
tick to the next, and the two rest poses. A rest without frames joins its two segments.

**Least squares** (:func:`fit_odometry`). The parameters are the scales
``k_l = r_l_true / r_l_configured``, ``k_r`` and the wheelbase ``b``. A segment's end pose
is predicted by dead-reckoning its ticks from its start camera pose with the daemon's
midpoint rule (:func:`dead_reckon`)::

    dd_i = (k_l d_l,i + k_r d_r,i) / 2        dh_i = (k_r d_r,i - k_l d_l,i) / b
    h_mid,i = h_{i-1} + dh_i / 2    x_i = x_{i-1} + dd_i cos h_mid,i    y_i likewise

and its residual is ``(x, y, wrap(h))_predicted - (x, y, h)_camera_end``. The residuals are
weighted by their covariance, from the camera's scatter at rest (``sxy``, ``sh`` per frame,
pooled over all rests; a rest mean's covariance ``S = diag(sxy^2, sxy^2, sh^2) / frames``):
a segment's own block is ``A S_start A^T + S_end``, ``A`` how the start pose moves the
predicted end (a start heading error swings the end by the segment's displacement:
``dx/dh0 = -Dy``, ``dy/dh0 = Dx``), plus the odometry's own random error
(:data:`ODOMETRY_NOISE_REL`); consecutive segments share a rest (the end of one is the
start of the next), hence the block ``-S_rest A_next^T`` between them. With that correlation
the fit weighs chains of segments as the camera allows: the wheelbase comes out some ten
times more precise than from each turn on its own. ``scipy.optimize.least_squares``
(Levenberg-Marquardt, analytic Jacobian, residuals whitened by the Cholesky factor) from
``k = 1``, ``b`` configured. Uncertainty: ``cov = s^2 (J^T J)^-1``, ``J`` the whitened
Jacobian at the solution, ``s^2 = sum r_w^2 / (3 n_segments - 3)``; 1-sigma per parameter
in metres and relative. Straight legs fix the mean scale (their length) and
``(k_r - k_l) / b`` (their curvature); the turns fix ``(k_l + k_r) / b``: the three are
determined only by legs and turns together, which the fit checks (the conditioning of J).

**UMBmark** (:func:`umbmark`), the classic figures from the same data as a cross-check.
The squares are found from the segments' camera motion (leg, turn, leg, turn, ... with the
turns of one sign). For each square, the return error is the camera's end position minus
the configured geometry's dead reckoning from the start camera pose, in the start pose's
frame (x along the start heading, y to its left): ``eps = R(-h_0) (p_camera - p_odometry)``.
Their centres of gravity ``(x_cw, y_cw)``, ``(x_ccw, y_ccw)`` over the CW and the CCW squares
give, to first order (the paper's eqs., from x and from y; here their mean)::

    alpha = (x_cw + x_ccw) / (-4 L) = (y_cw - y_ccw) / (-4 L)     [rad]
    beta  = (x_cw - x_ccw) / (-4 L) = (y_cw + y_ccw) / (-4 L)     [rad]

``beta`` is the configured odometry's clockwise heading drift per straight leg
(``L (1/k_l - 1/k_r) / b``), ``alpha`` what it turns too much per 90-degree turn. Then, as
in the paper, ``R = (L/2) / sin(beta/2)``, ``E_d = D_R / D_L = (R + b/2) / (R - b/2)``
(exact for an arc), and ``E_b = b_actual / b_nominal = (pi/2 + alpha) / (pi/2)`` (the
paper's ``90 / (90 - alpha)`` is for a robot driven by its odometry, the same to first
order; this is its dual: the true turn is 90 degrees, the odometry's ``90 + alpha``). The
corrected geometry keeps the mean radius (the paper's ``c_L = 2 / (E_d + 1)``,
``c_R = 2 / (1/E_d + 1)``).

*Accuracy of the first-order figures*: expanding the square's return error to second order
gives ``alpha_mean = alpha - (beta^2 + alpha^2) / 2`` and ``beta_mean = beta (1 - alpha)``;
the third-order terms are of the same size: both are off by up to ``phi^2``, ``phi =
|alpha| + |beta|`` the heading error per corner (tested). With 3 % between the radii, 1 m
sides and a 0.15 m wheelbase, ``beta`` is 0.2 rad: the single-pass ``alpha`` comes out
0.026 rad low (``E_b`` 1.6 % low), ``E_d - 1`` 13 % low; with a tenth of those errors (a
second calibration) the single pass is right to ~1e-4 on ``E_b`` and ~1e-5 on ``E_d``. So
the figures are also **iterated** on the same encoder data, as the paper's run-correct-run
loop would on the robot: dead-reckon again with the corrected geometry, recompute,
compose, until the correction is below 1e-9. That converges to the geometry that closes
the squares (with a noise-free camera: ``E_d`` to 1e-7, ``E_b`` to 3e-5). Like the paper,
UMBmark cannot see the mean wheel radius (a scaled square still closes): its ``E_b`` is
``b_true / b_configured`` divided by the mean wheel scale ``(k_l + k_r) / 2``, and its radii
keep the configured mean. The least-squares fit sees the mean scale in the legs' length
against the camera's.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.linalg import solve_triangular
from scipy.ndimage import maximum_filter1d, minimum_filter1d
from scipy.optimize import least_squares

import protocol
from racbotd.calibration.errors import CalibrationError
from racbotd.calibration.report import json_ready, toml_fragment
from racbotd.calibration.runner import RestCriteria
from racbotd.config import RobotGeometryConfig
from racbotd.control.conventions import wrap_angle
from racbotd.flight.format import Recording, VisionRecord

__all__ = [
    "ODOMETRY_NOISE_REL",
    "REST_HOLD_S",
    "SANE_SCALE",
    "OdometryCalibration",
    "OdometryFit",
    "Rest",
    "RestOptions",
    "Segment",
    "SegmentedRun",
    "UmbmarkFigures",
    "calibrate_odometry",
    "dead_reckon",
    "find_rests",
    "fit_odometry",
    "segment_run",
    "square_program",
    "umbmark",
]

REST_HOLD_S = RestCriteria.hold_s
"""Time the robot stands still at every corner, before and after each turn [s] (the
runner's hold, :class:`~racbotd.calibration.runner.RestCriteria`)."""
SANE_SCALE = (0.8, 1.25)
"""Plausible range of k_l, k_r and b / b_configured [-]: outside, the encoders' resolution,
the configured geometry or the camera's scale is wrong, not the tyres."""

ODOMETRY_NOISE_REL = 1e-4
"""The odometry's random error the fit assumes per segment, relative to the segment's path
and turned angle [-]: a floor (0.1 mm per metre), so that the camera-limited weighting never
takes a long chain of segments for exact; a robot whose wheels slip more shows it in the
residual scale s, which scales the reported sigma."""

_HALF_PI = 0.5 * math.pi
_TWO_PI = 2.0 * math.pi
_MIN_SIGMA_XY_M = 1e-4  # floors of the camera's scatter: a noise-free camera keeps weights
_MIN_SIGMA_H_RAD = 1e-4
_MAX_PRIOR_SIGMA_REL = 0.01  # a parameter the camera's noise leaves 1 % uncertain is undetermined


# --- the program ------------------------------------------------------------------------------
def square_program(
    side_m: float = 1.0,
    squares_per_direction: int = 2,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    first_seq: int = 0,
) -> list[protocol.SetPoint]:
    """The targets of the UMBmark run: ``squares_per_direction`` clockwise squares, then as
    many counter-clockwise, from ``start`` (x, y, heading) along its heading.

    Per corner two targets: the corner with the leg's heading (drive there), then the same
    point with the heading turned by -pi/2 (CW) or +pi/2 (CCW) (turn in place). Every square
    ends at ``start`` exactly. The shell sends one, waits for rest, holds :data:`REST_HOLD_S`,
    sends the next.
    """
    if not (math.isfinite(side_m) and side_m > 0.0):
        raise ValueError(f"square_program: side_m must be a positive length, got {side_m!r}")
    if squares_per_direction < 1:
        raise ValueError(
            f"square_program: squares_per_direction must be >= 1, got {squares_per_direction}"
        )
    x0, y0, h0 = (float(v) for v in start)
    h0 = wrap_angle(h0)
    targets: list[tuple[float, float, float]] = []
    for turn in (-_HALF_PI, _HALF_PI):  # clockwise first
        for _ in range(squares_per_direction):
            x, y = x0, y0
            for corner in range(4):
                h = wrap_angle(h0 + corner * turn)
                if corner == 3:
                    x, y = x0, y0  # back at the start exactly, no rounding drift
                else:
                    x, y = x + side_m * math.cos(h), y + side_m * math.sin(h)
                targets.append((x, y, h))
                targets.append((x, y, wrap_angle(h + turn)))
    return [
        protocol.SetPoint(seq=first_seq + i, stamp_s=0.0, x_m=x, y_m=y, heading_rad=h)
        for i, (x, y, h) in enumerate(targets)
    ]


# --- rests and segments -----------------------------------------------------------------------
@dataclass(frozen=True)
class RestOptions:
    """How rests are found and their camera poses taken (defaults: the 1 kHz daemon with a
    60 Hz camera of ~80 ms latency; a closed-loop hold that creeps a millimetre or two)."""

    window_s: float = 0.2
    """Sliding window over which a wheel's travel must stay within ``travel_m`` [s]."""
    travel_m: float = 1e-3
    """Range of each wheel's cumulative travel within the window that still counts as at rest
    [m]: 1 mm over 0.2 s is 5 mm/s, far below any move, far above a hold's corrections."""
    min_rest_s: float = 0.3
    """Shorter still periods are not rests (a move's slow instant) [s]."""
    latency_margin_s: float = 0.15
    """Frames received this soon after a rest starts are left out (captured while moving)
    [s]: the camera's latency and its jitter."""
    vision_latency_s: float = 0.08
    """Nominal camera latency [s]: only places a rest's pose at a tick (its frames' mean
    capture time); the robot is still then, so an error here costs nothing measurable."""
    min_frames: int = 5
    """A rest with fewer camera poses has none (its two segments join)."""
    outlier_sigmas: float = 5.0
    """Frames farther from a rest's median than this many robust sigmas are rejected."""


@dataclass(frozen=True)
class Rest:
    """One period at rest: ticks ``[start_index, stop_index)``, its mean camera pose (None:
    fewer than ``min_frames`` frames) and the tick that pose is taken at."""

    start_index: int
    stop_index: int
    start_s: float
    stop_s: float
    reference_index: int
    pose: tuple[float, float, float] | None
    frames: int
    rejected_frames: int


@dataclass(frozen=True)
class Segment:
    """The motion between two rests with a pose: the travels of ticks
    ``(start_index, stop_index]`` and the rests' camera poses and frame counts."""

    start_index: int
    stop_index: int
    d_left_m: np.ndarray
    d_right_m: np.ndarray
    start_pose: tuple[float, float, float]
    end_pose: tuple[float, float, float]
    start_frames: int
    end_frames: int


@dataclass(frozen=True)
class SegmentedRun:
    """A run cut at its rests: what the fit and UMBmark use."""

    time_s: np.ndarray
    d_left_m: np.ndarray
    d_right_m: np.ndarray
    rests: list[Rest]
    segments: list[Segment]
    vision_sigma_xy_m: float
    """The camera's position scatter per axis at rest, pooled over the rests [m]."""
    vision_sigma_heading_rad: float
    frames: int
    """Camera frames averaged into the segments' rest poses."""


def find_rests(
    time_s: np.ndarray,
    d_left_m: np.ndarray,
    d_right_m: np.ndarray,
    options: RestOptions | None = None,
) -> list[tuple[int, int]]:
    """The rests of a run as tick index ranges ``[start, stop)`` (see the module docstring).

    A tick is at rest when some window of ``window_s`` holding it has each wheel's
    cumulative travel within ``travel_m``; runs of such ticks of ``min_rest_s`` are rests.
    """
    o = options if options is not None else RestOptions()
    n = len(time_s)
    if n < 2:
        return []
    dt = float(np.median(np.diff(time_s)))
    if not (math.isfinite(dt) and dt > 0.0):
        raise CalibrationError(
            f"ticks: time_s does not increase (median step {dt!r} s): not a tick series"
        )
    w = max(2, round(o.window_s / dt))
    if n < w:
        return []
    ok = np.ones(n - w + 1, dtype=bool)  # the window of ticks [i, i + w) is still
    for d in (d_left_m, d_right_m):
        pos = np.cumsum(d)
        # The travel of ticks i .. i+w-1 moves the wheel between pos[i-1] and pos[i+w-1].
        pos = np.concatenate(([0.0], pos))
        # Centred filters of w + 1 points: the window starting at i is centred at i + c.
        c = (w + 1) // 2
        hi = maximum_filter1d(pos, w + 1, mode="nearest")[c : c + n - w + 1]
        lo = minimum_filter1d(pos, w + 1, mode="nearest")[c : c + n - w + 1]
        ok &= hi - lo <= o.travel_m
    # Tick j is at rest when a still window [i, i + w) holds it: i in (j - w, j].
    starts = np.concatenate(([0], np.cumsum(ok)))  # still windows starting before index
    j = np.arange(n)
    covered = starts[np.minimum(j + 1, n - w + 1)] - starts[np.clip(j - w + 1, 0, n - w + 1)]
    mask = covered > 0
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    wheels = np.cumsum(d_left_m), np.cumsum(d_right_m)
    rests = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        # A still window may hold a move's first or last millimetre: trim the ends that are
        # more than half the tolerance from the rest's median position.
        near = np.ones(b - a, dtype=bool)
        for pos in wheels:
            near &= np.abs(pos[a:b] - np.median(pos[a:b])) <= 0.5 * o.travel_m
        inside = np.flatnonzero(near)
        if len(inside):
            a, b = a + int(inside[0]), a + int(inside[-1]) + 1
        if time_s[b - 1] - time_s[a] >= o.min_rest_s:
            rests.append((int(a), int(b)))
    return rests


def _vision_arrays(vision: Sequence[VisionRecord]) -> tuple[np.ndarray, np.ndarray]:
    """(receive times, poses (n, 3)) of the frames with a finite pose, by receive time."""
    rows = [
        (v.receive_s, *v.pose)
        for v in vision
        if v.pose is not None and all(math.isfinite(c) for c in (v.receive_s, *v.pose))
    ]
    if not rows:
        return np.zeros(0), np.zeros((0, 3))
    a = np.array(rows, dtype=float)
    a = a[np.argsort(a[:, 0], kind="stable")]
    return a[:, 0], a[:, 1:]


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return np.remainder(a + math.pi, _TWO_PI) - math.pi


def _circular_mean(h: np.ndarray) -> float:
    return math.atan2(float(np.mean(np.sin(h))), float(np.mean(np.cos(h))))


def _robust_mean_pose(poses: np.ndarray, sigmas: float) -> tuple[np.ndarray, np.ndarray]:
    """(mean pose, kept mask) of a rest's frames: outliers from the median rejected first."""
    xy = poses[:, :2]
    med_xy = np.median(xy, axis=0)
    hc = _circular_mean(poses[:, 2])
    med_h = hc + float(np.median(_wrap(poses[:, 2] - hc)))
    dist = np.hypot(*(xy - med_xy).T)
    dev_h = np.abs(_wrap(poses[:, 2] - med_h))
    # Median of a 2-D Gaussian's radius is 1.177 sigma; of |N(0, s)| 0.674 sigma.
    keep_xy = max(sigmas * float(np.median(dist)) / 1.1774, 1e-3)
    keep_h = max(sigmas * float(np.median(dev_h)) / 0.6745, 1e-3)
    kept = (dist <= keep_xy) & (dev_h <= keep_h)
    mean = np.array([*np.mean(xy[kept], axis=0), _circular_mean(poses[kept, 2])])
    return mean, kept


def _moved_to(
    poses: np.ndarray,
    at: np.ndarray,
    reference: int,
    ox: np.ndarray,
    oy: np.ndarray,
    oh: np.ndarray,
) -> np.ndarray:
    """Camera poses taken at ticks ``at``, each composed with the odometry's motion from its
    tick to ``reference`` (in the robot's frame at its tick)."""
    c, s = np.cos(oh[at]), np.sin(oh[at])
    dx, dy = ox[reference] - ox[at], oy[reference] - oy[at]
    fx, fy = c * dx + s * dy, -s * dx + c * dy  # the motion in the robot's frame
    cv, sv = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.column_stack(
        (
            poses[:, 0] + cv * fx - sv * fy,
            poses[:, 1] + sv * fx + cv * fy,
            poses[:, 2] + (oh[reference] - oh[at]),
        )
    )


def _tick_column(ticks: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    if name not in ticks:
        raise CalibrationError(
            f"recording: no tick column {name!r} (columns: {', '.join(sorted(ticks)) or 'none'})"
            ": not a racbotd flight recording's ticks"
        )
    return np.asarray(ticks[name], dtype=float)


def _odometry_poses(
    d_l: np.ndarray, d_r: np.ndarray, wheelbase_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The odometry's pose after every tick, from the origin (midpoint rule)."""
    dd = 0.5 * (d_l + d_r)
    dh = (d_r - d_l) / wheelbase_m
    h = np.cumsum(dh)
    hm = h - 0.5 * dh
    return np.cumsum(dd * np.cos(hm)), np.cumsum(dd * np.sin(hm)), h


def segment_run(
    recording: Recording,
    geometry: RobotGeometryConfig,
    options: RestOptions | None = None,
) -> SegmentedRun:
    """Cut a run at its rests and take the rests' camera poses (module docstring).

    Each frame of a rest is moved to the rest's reference tick by the odometry's motion
    between its capture and that tick (a closed-loop hold's creep: a millimetre or two of
    wheel travel, up to a degree of heading); the rest's pose is the robust mean of the
    moved frames. The configured ``geometry`` does that move: a few percent of a small
    creep (moving them with the fitted geometry instead changes the lock-step scenario's fit
    by 0.01 sigma).
    """
    o = options if options is not None else RestOptions()
    t = _tick_column(recording.ticks, "time_s")
    d_l = _tick_column(recording.ticks, "d_left_m")
    d_r = _tick_column(recording.ticks, "d_right_m")
    if len(t) < 2:
        raise CalibrationError(f"recording: {len(t)} tick(s): nothing to calibrate on")
    bad = ~(np.isfinite(d_l) & np.isfinite(d_r))
    if bad.any():  # the odometry counts a non-finite travel as none; so does the fit
        d_l, d_r = np.where(bad, 0.0, d_l), np.where(bad, 0.0, d_r)
    travel = max(float(np.sum(np.abs(d_l))), float(np.sum(np.abs(d_r))))
    if travel < 10.0 * o.travel_m:
        raise CalibrationError(
            f"ticks {t[0]:.3f}-{t[-1]:.3f} s: the robot never moved (at most {travel * 1e3:.2f}"
            " mm of wheel travel): the program was not driven, or the encoders read nothing"
        )
    spans = find_rests(t, d_l, d_r, o)
    if len(spans) < 2:
        raise CalibrationError(
            f"ticks {t[0]:.3f}-{t[-1]:.3f} s: {len(spans)} rest(s) found, the fit needs one "
            f"before and after each move (both wheels within {o.travel_m * 1e3:g} mm over "
            f"{o.window_s:g} s, for at least {o.min_rest_s:g} s): did the robot stop at the "
            "corners?"
        )
    receive_s, poses = _vision_arrays(recording.vision)
    if len(receive_s) == 0:
        raise CalibrationError(
            f"recording: {len(recording.vision)} camera frame(s), none with this robot's pose:"
            " the fit compares the odometry with the camera"
        )
    ox, oy, oh = _odometry_poses(d_l, d_r, geometry.wheelbase_m)
    rests: list[Rest] = []
    deviations_xy: list[np.ndarray] = []
    deviations_h: list[np.ndarray] = []
    for a, b in spans:
        lo = np.searchsorted(receive_s, t[a] + o.latency_margin_s, side="left")
        hi = np.searchsorted(receive_s, t[b - 1], side="right")
        pose: tuple[float, float, float] | None = None
        frames = rejected = 0
        reference = (a + b - 1) // 2
        if hi - lo >= o.min_frames:
            at = np.clip(np.searchsorted(t, receive_s[lo:hi] - o.vision_latency_s), a, b - 1)
            reference = round(float(np.mean(at)))
            moved = _moved_to(poses[lo:hi], at, reference, ox, oy, oh)
            mean, kept = _robust_mean_pose(moved, o.outlier_sigmas)
            frames, rejected = int(kept.sum()), int((~kept).sum())
            if frames >= o.min_frames:
                pose = (float(mean[0]), float(mean[1]), float(mean[2]))
                inside = moved[kept]
                deviations_xy.append((inside[:, :2] - mean[:2]).ravel())
                deviations_h.append(_wrap(inside[:, 2] - mean[2]))
        rests.append(Rest(a, b, float(t[a]), float(t[b - 1]), reference, pose, frames, rejected))
    anchors = [r for r in rests if r.pose is not None]
    if not anchors:
        raise CalibrationError(
            f"rests: none of the {len(rests)} rests ({rests[0].start_s:.3f}-"
            f"{rests[-1].stop_s:.3f} s) holds {o.min_frames} camera frames received "
            f"{o.latency_margin_s:g} s after it began (frames at {receive_s[0]:.3f}-"
            f"{receive_s[-1]:.3f} s): the camera did not see the robot at rest, or its "
            "clock is not the ticks'"
        )
    if len(anchors) < 3:
        raise CalibrationError(
            f"rests: {len(anchors)} of {len(rests)} rests have a camera pose, so "
            f"{len(anchors) - 1} segment(s): the fit of three parameters needs at least two "
            "(a straight leg and a turn)"
        )
    n_dev = sum(len(d) for d in deviations_h) - len(deviations_h)
    if n_dev > 0:
        all_xy = np.concatenate(deviations_xy)
        sigma_xy = math.sqrt(float(np.sum(all_xy**2)) / (2 * n_dev))
        sigma_h = math.sqrt(float(np.sum(np.concatenate(deviations_h) ** 2)) / n_dev)
    else:
        sigma_xy = sigma_h = 0.0
    segments = []
    for first, second in itertools.pairwise(anchors):
        i0, i1 = first.reference_index, second.reference_index
        assert first.pose is not None and second.pose is not None
        segments.append(
            Segment(
                i0,
                i1,
                d_l[i0 + 1 : i1 + 1],
                d_r[i0 + 1 : i1 + 1],
                first.pose,
                second.pose,
                first.frames,
                second.frames,
            )
        )
    return SegmentedRun(
        t,
        d_l,
        d_r,
        rests,
        segments,
        max(sigma_xy, _MIN_SIGMA_XY_M),
        max(sigma_h, _MIN_SIGMA_H_RAD),
        sum(r.frames for r in anchors),
    )


# --- dead reckoning ---------------------------------------------------------------------------
def _exclusive_cumsum(a: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Within each block (``starts``, ``lengths``), the sum of the elements before each one."""
    before = np.cumsum(a) - a
    return before - np.repeat(before[starts], lengths)


def _reckon(
    d_l: np.ndarray,
    d_r: np.ndarray,
    starts: np.ndarray,
    lengths: np.ndarray,
    start_poses: np.ndarray,
    params: tuple[float, float, float],
    jacobian: bool,
) -> tuple[np.ndarray, np.ndarray | None]:
    """End poses (S, 3) of S blocks of ticks dead-reckoned from ``start_poses`` with
    ``params`` = (k_l, k_r, b), and their Jacobian (S, 3, 3) wrt the params (unwrapped h)."""
    k_l, k_r, b = params
    dl, dr = k_l * d_l, k_r * d_r
    dd = 0.5 * (dl + dr)
    dh = (dr - dl) / b
    h0 = np.repeat(start_poses[:, 2], lengths)
    hm = h0 + _exclusive_cumsum(dh, starts, lengths) + 0.5 * dh
    c, s = np.cos(hm), np.sin(hm)
    end = np.empty_like(start_poses)
    end[:, 0] = start_poses[:, 0] + np.add.reduceat(dd * c, starts)
    end[:, 1] = start_poses[:, 1] + np.add.reduceat(dd * s, starts)
    end[:, 2] = start_poses[:, 2] + np.add.reduceat(dh, starts)
    if not jacobian:
        return end, None
    jac = np.empty((len(starts), 3, 3))
    ddc, dds = dd * c, dd * s
    for j, (g_dh, g_dd) in enumerate(
        ((-d_l / b, 0.5 * d_l), (d_r / b, 0.5 * d_r), (-dh / b, None))
    ):
        g_hm = _exclusive_cumsum(g_dh, starts, lengths) + 0.5 * g_dh
        jx = -dds * g_hm
        jy = ddc * g_hm
        if g_dd is not None:
            jx = jx + g_dd * c
            jy = jy + g_dd * s
        jac[:, 0, j] = np.add.reduceat(jx, starts)
        jac[:, 1, j] = np.add.reduceat(jy, starts)
        jac[:, 2, j] = np.add.reduceat(g_dh, starts)
    return end, jac


def dead_reckon(
    d_left_m: np.ndarray,
    d_right_m: np.ndarray,
    start_pose: tuple[float, float, float],
    *,
    scale_left: float = 1.0,
    scale_right: float = 1.0,
    wheelbase_m: float,
) -> tuple[float, float, float]:
    """The pose after the ticks' travels from ``start_pose``, by the daemon's midpoint rule
    with the travels scaled by ``scale_left``/``scale_right``; heading wrapped."""
    d_l = np.asarray(d_left_m, dtype=float)
    d_r = np.asarray(d_right_m, dtype=float)
    if len(d_l) == 0:
        return tuple(float(v) for v in start_pose)  # type: ignore[return-value]
    end, _ = _reckon(
        d_l,
        d_r,
        np.array([0]),
        np.array([len(d_l)]),
        np.array([start_pose], dtype=float),
        (scale_left, scale_right, wheelbase_m),
        False,
    )
    return float(end[0, 0]), float(end[0, 1]), wrap_angle(float(end[0, 2]))


def _stack(
    blocks: Sequence[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    lengths = np.array([len(b[0]) for b in blocks])
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    return (
        np.concatenate([b[0] for b in blocks]),
        np.concatenate([b[1] for b in blocks]),
        starts,
        lengths,
    )


# --- least squares ----------------------------------------------------------------------------
@dataclass(frozen=True)
class OdometryFit:
    """The least-squares solution in scale terms (k_l, k_r, b) and its diagnostics."""

    params: tuple[float, float, float]
    covariance: np.ndarray
    """3x3 covariance of (k_l, k_r, b) [-, -, m]."""
    residuals: np.ndarray
    """(S, 3) raw residuals (x, y [m], h [rad]) at the solution."""
    residual_scale: float
    """s: root of the whitened residuals' sum of squares per degree of freedom [-] (~1 when
    the camera's scatter explains the misfit)."""
    evaluations: int


def fit_odometry(
    run: SegmentedRun,
    geometry: RobotGeometryConfig,
    *,
    max_evaluations: int = 200,
    shared_rests: bool = True,
    odometry_noise_rel: float = ODOMETRY_NOISE_REL,
) -> OdometryFit:
    """Nonlinear least squares of (k_l, k_r, b) over the run's segments (module docstring).

    ``shared_rests``: weigh the residuals with the correlation of consecutive segments
    through their common rest (False: each segment on its own, a less precise estimate).
    ``odometry_noise_rel``: the odometry's own random error per segment, relative to its
    path [m/m] and its turned angle [rad/rad].
    """
    segments = run.segments
    if len(segments) < 2:
        raise CalibrationError(
            f"segments: {len(segments)}: the fit of three parameters needs at least two "
            "(a straight leg and a turn)"
        )
    d_l, d_r, starts, lengths = _stack([(s.d_left_m, s.d_right_m) for s in segments])
    if (lengths == 0).any():
        i = int(np.flatnonzero(lengths == 0)[0])
        raise CalibrationError(
            f"segment {i}: no ticks between two rests' poses (the rests overlap): the "
            "recording's ticks are not in time order"
        )
    p0 = np.array([s.start_pose for s in segments])
    p1 = np.array([s.end_pose for s in segments])
    n0 = np.array([s.start_frames for s in segments], dtype=float)
    n1 = np.array([s.end_frames for s in segments], dtype=float)
    rest_var = np.array([run.vision_sigma_xy_m**2, run.vision_sigma_xy_m**2])
    rest_var = np.append(rest_var, run.vision_sigma_heading_rad**2)
    a = np.zeros((len(segments), 3, 3))
    a[:, 0, 0] = a[:, 1, 1] = a[:, 2, 2] = 1.0
    a[:, 0, 2] = -(p1[:, 1] - p0[:, 1])
    a[:, 1, 2] = p1[:, 0] - p0[:, 0]
    cov0 = rest_var[None, :, None] * np.eye(3)[None] / n0[:, None, None]
    cov1 = rest_var[None, :, None] * np.eye(3)[None] / n1[:, None, None]
    # The residuals' covariance: each segment's own blocks, and between consecutive segments
    # (which share a rest: the end of one is the start of the next) -S_rest A_next^T.
    n_seg = len(segments)
    full = np.zeros((3 * n_seg, 3 * n_seg))
    blocks = a @ cov0 @ a.transpose(0, 2, 1) + cov1
    if odometry_noise_rel > 0.0:  # the odometry's own random error, independent per segment
        path = np.add.reduceat(0.5 * np.abs(d_l + d_r), starts)
        turned = np.add.reduceat(np.abs(d_r - d_l), starts) / geometry.wheelbase_m
        blocks[:, 0, 0] += (odometry_noise_rel * path) ** 2
        blocks[:, 1, 1] += (odometry_noise_rel * path) ** 2
        blocks[:, 2, 2] += (odometry_noise_rel * turned) ** 2
    for i in range(n_seg):
        full[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = blocks[i]
        shared = i + 1 < n_seg and segments[i].stop_index == segments[i + 1].start_index
        if shared_rests and shared:
            cross = -cov1[i] @ a[i + 1].T
            full[3 * i : 3 * i + 3, 3 * i + 3 : 3 * i + 6] = cross
            full[3 * i + 3 : 3 * i + 6, 3 * i : 3 * i + 3] = cross.T
    lower = np.linalg.cholesky(full)

    def residuals_of(x: np.ndarray) -> np.ndarray:
        end, _ = _reckon(d_l, d_r, starts, lengths, p0, (x[0], x[1], x[2]), False)
        r = end - p1
        r[:, 2] = _wrap(r[:, 2])
        return solve_triangular(lower, r.ravel(), lower=True)

    def jacobian_of(x: np.ndarray) -> np.ndarray:
        _, jac = _reckon(d_l, d_r, starts, lengths, p0, (x[0], x[1], x[2]), True)
        assert jac is not None
        return solve_triangular(lower, jac.reshape(-1, 3), lower=True)

    b_c = geometry.wheelbase_m
    x0 = np.array([1.0, 1.0, b_c])
    # Observability first: what the camera's noise alone would leave of each parameter.
    prior = _relative_sigmas(jacobian_of(x0), x0, 1.0)
    if prior is None or max(prior) > _MAX_PRIOR_SIGMA_REL:
        shown = "singular" if prior is None else ", ".join(f"{v:.2%}" for v in prior)
        raise CalibrationError(
            f"least squares over {len(segments)} segments: the three parameters are not "
            f"determined (1-sigma of k_l, k_r, b from the camera's noise: {shown}): the "
            "segments need both straight legs and turns"
        )
    try:
        sol = least_squares(
            residuals_of,
            x0,
            jac=jacobian_of,
            method="lm",
            x_scale=np.array([1.0, 1.0, b_c]),
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
            max_nfev=max_evaluations,
        )
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise CalibrationError(f"least squares over {len(segments)} segments: {exc}") from None
    if sol.status <= 0 or not np.all(np.isfinite(sol.x)):
        raise CalibrationError(
            f"least squares over {len(segments)} segments did not converge after "
            f"{sol.nfev} evaluations ({sol.message}); last k_l {sol.x[0]:.4f}, k_r "
            f"{sol.x[1]:.4f}, b {sol.x[2]:.4f} m"
        )
    k_l, k_r, b = (float(v) for v in sol.x)
    lo, hi = SANE_SCALE
    for name, value in (("k_l", k_l), ("k_r", k_r), ("b / b_configured", b / b_c)):
        if not lo <= value <= hi:
            raise CalibrationError(
                f"least squares over {len(segments)} segments: {name} = {value:.4f}, outside "
                f"the sane {lo:g}-{hi:g} (k_l {k_l:.4f}, k_r {k_r:.4f}, b {b:.4f} m against "
                f"{b_c:.4f} m configured): the encoders' resolution, the configured geometry "
                "or the camera's scale is wrong, not the tyres"
            )
    r_w, jac = residuals_of(sol.x), jacobian_of(sol.x)
    dof = max(1, r_w.size - 3)
    s2 = float(r_w @ r_w) / dof
    covariance = s2 * np.linalg.inv(jac.T @ jac)
    end, _ = _reckon(d_l, d_r, starts, lengths, p0, (k_l, k_r, b), False)
    residuals = end - p1
    residuals[:, 2] = _wrap(residuals[:, 2])
    return OdometryFit((k_l, k_r, b), covariance, residuals, math.sqrt(s2), int(sol.nfev))


def _relative_sigmas(jac: np.ndarray, x: np.ndarray, s2: float) -> list[float] | None:
    """1-sigma of each parameter over its value from the whitened Jacobian; None if singular."""
    try:
        cov = s2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return None
    diag = np.diag(cov)
    if not np.all(np.isfinite(diag)) or (diag < 0).any():
        return None
    return [float(v) for v in np.sqrt(diag) / np.abs(x)]


# --- UMBmark ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class UmbmarkFigures:
    """The classic UMBmark figures of the run (module docstring for the formulas and their
    accuracy). Return errors are camera minus odometry, in each square's start frame [m]."""

    side_m: float
    """L: the mean length of the squares' legs as the camera saw them [m]."""
    squares_cw: int
    squares_ccw: int
    return_errors_cw_m: tuple[tuple[float, float], ...]
    return_errors_ccw_m: tuple[tuple[float, float], ...]
    cg_cw_m: tuple[float, float]
    cg_ccw_m: tuple[float, float]
    alpha_from_x_rad: float
    alpha_from_y_rad: float
    beta_from_x_rad: float
    beta_from_y_rad: float
    alpha_rad: float
    beta_rad: float
    e_d_single_pass: float
    """E_d = D_R / D_L from the configured geometry's return errors (first order)."""
    e_b_single_pass: float
    e_d: float
    """E_d after iterating the correction on the same data to convergence."""
    e_b: float
    iterations: int
    wheel_radius_left_m: float
    """The radii and wheelbase E_d and E_b imply (the configured mean radius kept) [m]."""
    wheel_radius_right_m: float
    wheelbase_m: float


def _find_squares(segments: Sequence[Segment], min_leg_m: float) -> list[tuple[int, int, int]]:
    """(first segment, last segment, turn sign) of each UMBmark square the camera saw."""
    kinds: list[str] = []
    for s in segments:
        dp = math.hypot(s.end_pose[0] - s.start_pose[0], s.end_pose[1] - s.start_pose[1])
        dh = wrap_angle(s.end_pose[2] - s.start_pose[2])
        if abs(dh) < 0.25 * math.pi:
            kinds.append("L" if dp >= min_leg_m else "0")
        elif abs(dh) < 0.75 * math.pi and dp < 0.5 * min_leg_m:
            kinds.append("+" if dh > 0 else "-")
        else:
            kinds.append("?")
    squares = []
    i = 0
    while i < len(segments):
        expected = ["L", "T", "L", "T", "L", "T", "L", "T"]
        sign = ""
        j, k, last = i, 0, -1
        while j < len(segments) and k < len(expected):
            kind = kinds[j]
            if kind == "0" and k > 0:
                j += 1
                continue
            want = expected[k]
            if want == "L" and kind == "L":
                pass
            elif want == "T" and kind in "+-" and sign in ("", kind):
                sign = kind
            else:
                break
            last, k, j = j, k + 1, j + 1
        if k >= 7:  # four legs (the last turn is optional: it does not move the robot)
            first_pose, end_pose = segments[i].start_pose, segments[last].end_pose
            side = np.mean(
                [
                    math.hypot(
                        segments[m].end_pose[0] - segments[m].start_pose[0],
                        segments[m].end_pose[1] - segments[m].start_pose[1],
                    )
                    for m in range(i, last + 1)
                    if kinds[m] == "L"
                ]
            )
            gap = math.hypot(end_pose[0] - first_pose[0], end_pose[1] - first_pose[1])
            if gap < 0.25 * side:
                squares.append((i, last, 1 if sign == "+" else -1))
                i = last + 1
                continue
        i += 1
    return squares


def umbmark(
    run: SegmentedRun, geometry: RobotGeometryConfig, *, min_leg_m: float = 0.1
) -> UmbmarkFigures | None:
    """The UMBmark figures of the squares in ``run`` (None without at least one CW and one
    CCW square). ``min_leg_m``: shorter straight motions are not legs."""
    segments = run.segments
    squares = _find_squares(segments, min_leg_m)
    cw = [q for q in squares if q[2] < 0]
    ccw = [q for q in squares if q[2] > 0]
    if not cw or not ccw:
        return None
    ordered = cw + ccw
    blocks = []
    for first, last, _ in ordered:
        i0, i1 = segments[first].start_index, segments[last].stop_index
        blocks.append((run.d_left_m[i0 + 1 : i1 + 1], run.d_right_m[i0 + 1 : i1 + 1]))
    d_l, d_r, starts, lengths = _stack(blocks)
    p0 = np.array([segments[q[0]].start_pose for q in ordered])
    p1 = np.array([segments[q[1]].end_pose for q in ordered])
    legs = [
        math.hypot(s.end_pose[0] - s.start_pose[0], s.end_pose[1] - s.start_pose[1])
        for first, last, _ in ordered
        for s in segments[first : last + 1]
        if abs(wrap_angle(s.end_pose[2] - s.start_pose[2])) < 0.25 * math.pi
        and math.hypot(s.end_pose[0] - s.start_pose[0], s.end_pose[1] - s.start_pose[1])
        >= min_leg_m
    ]
    side = float(np.mean(legs))
    n_cw = len(cw)
    c0, s0 = np.cos(p0[:, 2]), np.sin(p0[:, 2])

    def figures(c_l: float, c_r: float, b: float) -> tuple[np.ndarray, tuple[float, ...]]:
        end, _ = _reckon(d_l, d_r, starts, lengths, p0, (c_l, c_r, b), False)
        ex, ey = p1[:, 0] - end[:, 0], p1[:, 1] - end[:, 1]
        eps = np.column_stack((c0 * ex + s0 * ey, -s0 * ex + c0 * ey))
        x_cw, y_cw = np.mean(eps[:n_cw], axis=0)
        x_ccw, y_ccw = np.mean(eps[n_cw:], axis=0)
        four_l = -4.0 * side
        a_x, a_y = (x_cw + x_ccw) / four_l, (y_cw - y_ccw) / four_l
        b_x, b_y = (x_cw - x_ccw) / four_l, (y_cw + y_ccw) / four_l
        return eps, (x_cw, y_cw, x_ccw, y_ccw, a_x, a_y, b_x, b_y)

    def e_factors(alpha: float, beta: float, b: float) -> tuple[float, float]:
        sb = b * math.sin(0.5 * beta)  # E_d = (R + b/2) / (R - b/2), R = (L/2) / sin(beta/2)
        return (side + sb) / (side - sb), (_HALF_PI + alpha) / _HALF_PI

    b_c = geometry.wheelbase_m
    eps, (x_cw, y_cw, x_ccw, y_ccw, a_x, a_y, b_x, b_y) = figures(1.0, 1.0, b_c)
    alpha, beta = 0.5 * (a_x + a_y), 0.5 * (b_x + b_y)
    e_d1, e_b1 = e_factors(alpha, beta, b_c)
    c_l = c_r = 1.0
    b = b_c
    e_d, e_b = e_d1, e_b1
    iterations = 0
    for iterations in range(1, 51):  # noqa: B007 (the count is reported)
        c_l *= 2.0 / (e_d + 1.0)
        c_r *= 2.0 / (1.0 / e_d + 1.0)
        b *= e_b
        _, f = figures(c_l, c_r, b)
        e_d, e_b = e_factors(0.5 * (f[4] + f[5]), 0.5 * (f[6] + f[7]), b)
        if abs(e_d - 1.0) < 1e-9 and abs(e_b - 1.0) < 1e-9:
            break
    mean_c = 0.5 * (c_l + c_r)  # = 1 up to rounding: the correction keeps the mean radius
    return UmbmarkFigures(
        side_m=side,
        squares_cw=n_cw,
        squares_ccw=len(ccw),
        return_errors_cw_m=tuple((float(x), float(y)) for x, y in eps[:n_cw]),
        return_errors_ccw_m=tuple((float(x), float(y)) for x, y in eps[n_cw:]),
        cg_cw_m=(float(x_cw), float(y_cw)),
        cg_ccw_m=(float(x_ccw), float(y_ccw)),
        alpha_from_x_rad=float(a_x),
        alpha_from_y_rad=float(a_y),
        beta_from_x_rad=float(b_x),
        beta_from_y_rad=float(b_y),
        alpha_rad=float(alpha),
        beta_rad=float(beta),
        e_d_single_pass=float(e_d1),
        e_b_single_pass=float(e_b1),
        e_d=float(c_r / c_l),
        e_b=float(b / b_c),
        iterations=iterations,
        wheel_radius_left_m=float(geometry.radius_left_m * c_l / mean_c),
        wheel_radius_right_m=float(geometry.radius_right_m * c_r / mean_c),
        wheelbase_m=float(b),
    )


# --- the result -------------------------------------------------------------------------------
@dataclass(frozen=True)
class OdometryCalibration:
    """The calibrated geometry, its 1-sigma, and the classic UMBmark figures beside it."""

    wheel_radius_left_m: float
    wheel_radius_right_m: float
    wheelbase_m: float
    wheel_radius_left_sigma_m: float
    wheel_radius_right_sigma_m: float
    wheelbase_sigma_m: float
    wheel_radius_left_sigma_rel: float
    wheel_radius_right_sigma_rel: float
    wheelbase_sigma_rel: float
    scale_left: float
    """k_l = calibrated / configured left radius [-]."""
    scale_right: float
    wheelbase_factor: float
    """Calibrated / configured wheelbase [-]."""
    configured_radius_left_m: float
    configured_radius_right_m: float
    configured_wheelbase_m: float
    covariance: tuple[tuple[float, float, float], ...]
    """3x3 covariance of (r_l, r_r, b) [m^2]."""
    segments: int
    rests: int
    frames: int
    """Camera frames averaged into the rest poses the fit used."""
    residual_rms_position_m: float
    """RMS of the segments' end position misfit (vector length) at the solution [m]."""
    residual_rms_heading_rad: float
    residual_scale: float
    """s of the whitened residuals [-]: ~1 when the camera's scatter explains the misfit."""
    vision_sigma_xy_m: float
    vision_sigma_heading_rad: float
    evaluations: int
    umbmark: UmbmarkFigures | None
    """None when the run holds no complete CW and CCW square."""

    @property
    def umbmark_e_d(self) -> float:
        """UMBmark's D_R / D_L (iterated to convergence); NaN without UMBmark squares."""
        return math.nan if self.umbmark is None else self.umbmark.e_d

    @property
    def umbmark_e_b(self) -> float:
        """UMBmark's b_actual / b_nominal (iterated); NaN without UMBmark squares."""
        return math.nan if self.umbmark is None else self.umbmark.e_b

    def as_dict(self) -> dict[str, Any]:
        """Every field as JSON-ready values (tuples as lists, no NaN)."""
        return json_ready(asdict(self))

    def toml_fragment(self) -> str:
        """The ``[control.geometry]`` lines to merge into racbotd's configuration."""
        return toml_fragment(
            "control.geometry",
            (
                ("wheel_radius_left_m", self.wheel_radius_left_m, None),
                ("wheel_radius_right_m", self.wheel_radius_right_m, None),
                ("wheelbase_m", self.wheelbase_m, None),
            ),
        )

    def summary_lines(self) -> list[str]:
        """The result for a person: each value with its 1-sigma, then UMBmark's."""

        def row(name: str, value: float, sigma: float, rel: float, configured: float) -> str:
            return (
                f"{name:<21}{value * 1e3:9.3f} mm  +/- {sigma * 1e3:.3f} mm ({rel * 100:.3f} %)"
                f"   configured {configured * 1e3:.3f} mm ({(value / configured - 1) * 100:+.2f} %)"
            )

        lines = [
            f"odometry calibration: {self.segments} segments between {self.rests} rests, "
            f"{self.frames} camera frames",
            row(
                "wheel_radius_left_m",
                self.wheel_radius_left_m,
                self.wheel_radius_left_sigma_m,
                self.wheel_radius_left_sigma_rel,
                self.configured_radius_left_m,
            ),
            row(
                "wheel_radius_right_m",
                self.wheel_radius_right_m,
                self.wheel_radius_right_sigma_m,
                self.wheel_radius_right_sigma_rel,
                self.configured_radius_right_m,
            ),
            row(
                "wheelbase_m",
                self.wheelbase_m,
                self.wheelbase_sigma_m,
                self.wheelbase_sigma_rel,
                self.configured_wheelbase_m,
            ),
            f"residuals: {self.residual_rms_position_m * 1e3:.2f} mm, "
            f"{math.degrees(self.residual_rms_heading_rad):.3f} deg RMS (s = "
            f"{self.residual_scale:.2f}); camera at rest {self.vision_sigma_xy_m * 1e3:.2f} mm,"
            f" {math.degrees(self.vision_sigma_heading_rad):.2f} deg per frame",
        ]
        u = self.umbmark
        if u is None:
            lines.append("UMBmark: no complete clockwise and counter-clockwise squares")
        else:
            lines.append(
                f"UMBmark ({u.squares_cw} CW + {u.squares_ccw} CCW squares of {u.side_m:.3f} m):"
                f" E_d {u.e_d:.5f}, E_b {u.e_b:.5f} (single pass {u.e_d_single_pass:.5f}, "
                f"{u.e_b_single_pass:.5f}; alpha {math.degrees(u.alpha_rad):+.3f} deg, "
                f"beta {math.degrees(u.beta_rad):+.3f} deg); least squares: E_d "
                f"{self.scale_right / self.scale_left:.5f}, E_b "
                f"{self.wheelbase_factor / (0.5 * (self.scale_left + self.scale_right)):.5f}"
                " over the mean wheel scale"
            )
        return lines


def _geometry_of(recording: Recording) -> RobotGeometryConfig:
    config = recording.header.get("config")
    try:
        section = config["control"]["geometry"]  # type: ignore[index]
    except (KeyError, TypeError):
        raise CalibrationError(
            "recording header: no control.geometry in its config: pass the geometry the run "
            "was driven with"
        ) from None
    try:
        return RobotGeometryConfig.model_validate(section)
    except ValueError as exc:
        raise CalibrationError(f"recording header: control.geometry: {exc}") from None


def calibrate_odometry(
    recording: Recording,
    geometry: RobotGeometryConfig | None = None,
    *,
    options: RestOptions | None = None,
    max_evaluations: int = 200,
    odometry_noise_rel: float = ODOMETRY_NOISE_REL,
) -> OdometryCalibration:
    """The wheel radii and effective wheelbase from a UMBmark run under vision.

    ``geometry``: the configuration the run was driven with (its radii converted the
    counts into the recorded travels); None: the recording header's. Raises
    CalibrationError when the run cannot give a trustworthy result.
    """
    geometry = geometry if geometry is not None else _geometry_of(recording)
    run = segment_run(recording, geometry, options)
    fit = fit_odometry(
        run, geometry, max_evaluations=max_evaluations, odometry_noise_rel=odometry_noise_rel
    )
    k_l, k_r, b = fit.params
    r_lc, r_rc, b_c = geometry.radius_left_m, geometry.radius_right_m, geometry.wheelbase_m
    to_m = np.diag([r_lc, r_rc, 1.0])
    cov_m = to_m @ fit.covariance @ to_m
    sig = np.sqrt(np.diag(cov_m))
    values = (k_l * r_lc, k_r * r_rc, b)
    res = fit.residuals
    return OdometryCalibration(
        wheel_radius_left_m=values[0],
        wheel_radius_right_m=values[1],
        wheelbase_m=values[2],
        wheel_radius_left_sigma_m=float(sig[0]),
        wheel_radius_right_sigma_m=float(sig[1]),
        wheelbase_sigma_m=float(sig[2]),
        wheel_radius_left_sigma_rel=float(sig[0] / values[0]),
        wheel_radius_right_sigma_rel=float(sig[1] / values[1]),
        wheelbase_sigma_rel=float(sig[2] / values[2]),
        scale_left=k_l,
        scale_right=k_r,
        wheelbase_factor=b / b_c,
        configured_radius_left_m=r_lc,
        configured_radius_right_m=r_rc,
        configured_wheelbase_m=b_c,
        covariance=tuple(tuple(float(v) for v in row) for row in cov_m),  # type: ignore[arg-type]
        segments=len(run.segments),
        rests=len(run.rests),
        frames=run.frames,
        residual_rms_position_m=float(np.sqrt(np.mean(res[:, 0] ** 2 + res[:, 1] ** 2))),
        residual_rms_heading_rad=float(np.sqrt(np.mean(res[:, 2] ** 2))),
        residual_scale=fit.residual_scale,
        vision_sigma_xy_m=run.vision_sigma_xy_m,
        vision_sigma_heading_rad=run.vision_sigma_heading_rad,
        evaluations=fit.evaluations,
        umbmark=umbmark(run, geometry),
    )
