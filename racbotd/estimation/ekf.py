"""EKF fusing odometry and late vision frames, with replay, gating and relocation.

filterpy's names (documented once in :class:`filterpy.kalman.ExtendedKalmanFilter`): ``x``
state column, ``P`` covariance, ``F`` state Jacobian, ``Q`` process noise in state space,
``R`` measurement noise, ``H`` measurement Jacobian, ``y`` innovation, ``SI`` = S^-1.

State x = [x, y, h] (or [x, y, h, k_left, k_right] with calibration). Input per prediction
interval: the composed odometry of its ticks (see :mod:`racbotd.estimation.history`).
``_PoseEKF.predict_x`` computes the new mean, F and Q = W Q_u W^T from the prior mean and the
record; filterpy's ``predict`` then does P = F P F^T + Q. ``update`` is filterpy's with
H = [I 0], an angle-wrapping ``residual`` and a chi-square gate on y^T S^-1 y (a rejected
frame is rolled back: filterpy builds new x and P arrays, so the old ones are kept intact).

Per tick (:meth:`propagate`): append the tick, compose it into the open interval (a few
float operations), close the interval (one filterpy predict) every
``prediction_interval_s``. The pose handed to the controller is the filter mean at the last
closed interval composed with the open interval: the exact odometry since then.

Per frame (:meth:`correct`): rewind to the capture time (restore the posterior of the record
before it, split the record that contains it), fuse, then replay the newer records (one
predict each, plus the frames they carry). ESTIMATION.md has the bounds and costs.
Functional core: no I/O, no clock, no logging; deterministic.
"""

from __future__ import annotations

import functools
import math
import struct
from bisect import bisect_left
from itertools import chain
from typing import Any, NamedTuple

import numpy as np

from racbotd.config import EstimatorConfig, InitialPoseConfig, RobotGeometryConfig
from racbotd.control.conventions import wrap_angle
from racbotd.control.interfaces import ORIGIN, Pose, VisionSample
from racbotd.estimation._scipy_stats import import_filterpy_ekf
from racbotd.estimation.gating import RelocationDetector, chi_square_threshold
from racbotd.estimation.history import Record, compose, split_ticks

ExtendedKalmanFilter = import_filterpy_ekf()  # filterpy's EKF alone, scipy.stats deferred

__all__ = ["EstimatorStatus", "OdometryVisionEKF"]

_cos = math.cos
_sin = math.sin
_isfinite = math.isfinite
_PI = math.pi
_TWO_PI = 2.0 * math.pi

_UNLOCALISED_STD_M = 1.0  # placeholder spread while waiting for vision (never reported)
_UNLOCALISED_STD_RAD = math.pi


class EstimatorStatus(NamedTuple):
    """What the estimator believes about itself (for Status/Telemetry and command refusal).

    ``mode``: ``not_localised`` (waiting for vision / no start pose), ``fused`` (vision
    within ``vision_timeout_s``), ``odometry_only`` (vision stale: covariance grows), ``lost``
    (position std above ``max_position_std_m``; not localised until vision returns).
    ``covariance``: pose covariance upper triangle xx, xy, xh, yy, yh, hh (Telemetry order).
    """

    localised: bool
    mode: str
    reason: str
    time_s: float
    covariance: tuple[float, float, float, float, float, float]
    frames_accepted: int
    frames_rejected_outlier: int
    frames_dropped_too_old: int
    frames_dropped_not_finite: int
    frames_dropped_future: int
    relocations: int
    consecutive_rejections: int
    last_vision_age_s: float  # tick time - capture time of the newest fused frame; inf: none
    wheel_scale_left: float  # 1.0 unless calibrating
    wheel_scale_right: float
    history_records: int


def _constant_jacobian(h: np.ndarray, _x: np.ndarray) -> np.ndarray:
    """The measurement Jacobian: the camera sees x, y, h directly (constant)."""
    return h


def _measured_pose(x: np.ndarray) -> np.ndarray:
    """The measurement function: the pose part of the state."""
    return x[:3]


def _residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z - h(x) with the heading component wrapped to (-pi, pi]."""
    r = a - b
    r[2, 0] = wrap_angle(float(r[2, 0]))
    return r


class _PoseEKF(ExtendedKalmanFilter):
    """filterpy EKF whose ``predict_x`` is the odometry motion model of one record."""

    def __init__(self, config: EstimatorConfig, wheelbase_m: float, dim_x: int) -> None:
        super().__init__(dim_x=dim_x, dim_z=3)
        n = config.odometry_noise
        self._kd = n.distance_var_m2_per_m
        self._kh = n.heading_var_rad2_per_rad
        self._khd = n.heading_var_rad2_per_m
        self._fd = n.distance_floor_m2_per_s
        self._fh = n.heading_floor_rad2_per_s
        self._qk = config.calibration.scale_random_walk_var_per_s
        self._inv_b = 1.0 / wheelbase_m
        self._cal = dim_x == 5
        self.F = np.eye(dim_x)
        self.Q = np.zeros((dim_x, dim_x))

    def predict_x(self, u: Record = None) -> None:  # type: ignore[override]
        """New mean, F and Q for the record ``u`` from the prior mean (filterpy hook)."""
        x = self.x
        px = float(x[0, 0])
        py = float(x[1, 0])
        ph = float(x[2, 0])
        dt = u.t1_s - u.t0_s
        f = self.F
        if self._cal:
            kl = float(x[3, 0])
            kr = float(x[4, 0])
            sl = u.sum_left_m
            sr = u.sum_right_m
            ib = self._inv_b
            dd = 0.5 * (kl * sl + kr * sr)
            dh = (kr * sr - kl * sl) * ib
            hm = ph + 0.5 * dh
            cm = _cos(hm)
            sm = _sin(hm)
            dx = dd * cm
            dy = dd * sm
            f[0, 3] = 0.5 * sl * cm + 0.5 * dd * sm * sl * ib
            f[0, 4] = 0.5 * sr * cm - 0.5 * dd * sm * sr * ib
            f[1, 3] = 0.5 * sl * sm - 0.5 * dd * cm * sl * ib
            f[1, 4] = 0.5 * sr * sm + 0.5 * dd * cm * sr * ib
            f[2, 3] = -sl * ib
            f[2, 4] = sr * ib
            self.x = np.array([[px + dx], [py + dy], [wrap_angle(ph + dh)], [kl], [kr]])
        else:
            c = _cos(ph)
            s = _sin(ph)
            bx = u.bx_m
            by = u.by_m
            dh = u.bh_rad
            dx = c * bx - s * by
            dy = s * bx + c * by
            dd = 0.5 * (u.sum_left_m + u.sum_right_m)
            hm = ph + 0.5 * dh
            cm = _cos(hm)
            sm = _sin(hm)
            self.x = np.array([[px + dx], [py + dy], [wrap_angle(ph + dh)]])
        f[0, 2] = -dy
        f[1, 2] = dx
        # Q = W diag(var_d, var_h) W^T, W = d(x, y, h)/d(dd, dh) of the midpoint model.
        qd = self._kd * u.abs_d_m + self._fd * dt
        qh = self._kh * u.abs_h_rad + self._khd * u.abs_d_m + self._fh * dt
        a = 0.5 * dd
        q = self.Q
        q[0, 0] = cm * cm * qd + a * a * sm * sm * qh
        q[0, 1] = q[1, 0] = cm * sm * (qd - a * a * qh)
        q[0, 2] = q[2, 0] = -a * sm * qh
        q[1, 1] = sm * sm * qd + a * a * cm * cm * qh
        q[1, 2] = q[2, 1] = a * cm * qh
        q[2, 2] = qh
        if self._cal:
            q[3, 3] = q[4, 4] = self._qk * dt


class OdometryVisionEKF:
    """Odometry + vision EKF implementing :class:`racbotd.control.PoseEstimator`.

    Args:
        config: the estimator section of the daemon configuration (read once here).
        geometry: the robot's wheel geometry (wheelbase b of eq. (30)).

    Per tick: :meth:`propagate` (wheel travels). Per camera frame: :meth:`correct` (a
    :class:`VisionSample` on the local clock), or ``ControlStep.step(..., vision=...)``.
    :meth:`status` for telemetry and for refusing motion while not localised.
    """

    def __init__(self, config: EstimatorConfig, geometry: RobotGeometryConfig) -> None:
        self.config = config
        self._cal = config.calibration.enabled
        self._n = 5 if self._cal else 3
        self._b = geometry.wheelbase_m
        self._inv_b = 1.0 / self._b
        self._interval = config.prediction_interval_s
        self._history = config.history_s
        self._max_records = config.max_history_records
        self._max_replayed = config.max_replayed_frames
        self._future_tol = config.future_tolerance_s
        self._timeout = config.vision_timeout_s
        self._max_var = config.max_position_std_m**2
        self._gate = chi_square_threshold(config.gating.probability)
        self._reloc = RelocationDetector(config.gating)
        vn = config.vision_noise
        self._R = np.diag([vn.position_std_m**2, vn.position_std_m**2, vn.heading_std_rad**2])
        self._H = np.zeros((3, self._n))
        self._H[0, 0] = self._H[1, 1] = self._H[2, 2] = 1.0
        self._ekf = _PoseEKF(config, self._b, self._n)
        self._ekf.R = self._R
        # filterpy calls these for every update (the Jacobian is constant, the model linear).
        self._hjac = functools.partial(_constant_jacobian, self._H)
        self._hx = _measured_pose
        self.frames_accepted = 0
        self.frames_rejected_outlier = 0
        self.frames_dropped_too_old = 0
        self.frames_dropped_not_finite = 0
        self.frames_dropped_future = 0
        self.relocations = 0
        x0 = np.zeros((self._n, 1))
        p0 = np.eye(self._n)
        if self._cal:
            x0[3, 0] = x0[4, 0] = 1.0
            p0[3, 3] = p0[4, 4] = config.calibration.initial_scale_std**2
        self._ekf.x, self._ekf.P = x0, p0
        self.reset(None, 0.0)

    # --- lifecycle ---------------------------------------------------------------------

    def reset(self, pose: Pose | None, time_s: float) -> None:
        """Restart at ``time_s``: history cleared, counters kept, learned wheel scales kept.

        ``pose`` given: localised there with the configured (or default) start spread.
        ``None``: the configured ``initial_pose``, or not localised until the first vision
        frame (the reported pose is then a placeholder at the origin).
        """
        ip = self.config.initial_pose
        if pose is not None:
            std_p, std_h = (
                (ip.position_std_m, ip.heading_std_rad)
                if ip is not None
                else (
                    InitialPoseConfig.model_fields["position_std_m"].default,
                    InitialPoseConfig.model_fields["heading_std_rad"].default,
                )
            )
            self._localised = True
        elif ip is not None:
            pose = Pose(ip.x_m, ip.y_m, ip.heading_rad)
            std_p, std_h = ip.position_std_m, ip.heading_std_rad
            self._localised = True
        else:
            pose = ORIGIN
            std_p, std_h = _UNLOCALISED_STD_M, _UNLOCALISED_STD_RAD
            self._localised = False
        x = self._ekf.x.copy()
        p = np.zeros((self._n, self._n))
        if self._cal:
            p[3:, 3:] = self._ekf.P[3:, 3:]
        x[0, 0], x[1, 0], x[2, 0] = pose.x_m, pose.y_m, wrap_angle(pose.h_rad)
        p[0, 0] = p[1, 1] = std_p * std_p
        p[2, 2] = std_h * std_h
        self._set_state(x, p)
        t = time_s if _isfinite(time_s) else 0.0
        self._t = t
        self._records: list[Record] = []
        self._base_x, self._base_p, self._base_t = x, p, t
        self._open_t0 = t
        self._open_ticks: list[tuple[float, float, float]] = []
        self._obx = self._oby = self._obh = 0.0
        self._last_fused_t = -math.inf
        self._reloc.accepted()

    # --- per tick ------------------------------------------------------------------------

    def propagate(self, d_left_m: float, d_right_m: float, time_s: float) -> Pose:
        """One tick of wheel travels [m] ending at ``time_s``; returns the pose estimate.

        A time that does not advance (a timing fault of the step) is taken as the previous
        tick time; the travel is still integrated, so no motion is lost.
        """
        if not (_isfinite(d_left_m) and _isfinite(d_right_m)):
            d_left_m = d_right_m = 0.0
        t = time_s if (_isfinite(time_s) and time_s > self._t) else self._t
        self._t = t
        self._open_ticks.append((t, d_left_m, d_right_m))
        dl = d_left_m * self._kl
        dr = d_right_m * self._kr
        dd = 0.5 * (dl + dr)
        dh = (dr - dl) * self._inv_b
        hm = self._obh + 0.5 * dh
        self._obx += dd * _cos(hm)
        self._oby += dd * _sin(hm)
        self._obh += dh
        if t - self._open_t0 >= self._interval:
            self._close_open(t)
        return self.pose

    @property
    def pose(self) -> Pose:
        """Filter mean at the last closed interval composed with the open interval."""
        c, s = self._c, self._s
        bx, by = self._obx, self._oby
        h = self._h + self._obh
        if not -_PI < h <= _PI:
            h = wrap_angle(h)
        return Pose(self._x + c * bx - s * by, self._y + s * bx + c * by, h)

    # --- per frame -------------------------------------------------------------------------

    def correct(self, vision: VisionSample) -> Pose:
        """Fuse one camera pose at its capture time (local clock); returns the pose estimate.

        Non-finite values: dropped and counted. Capture time after the last tick by more
        than ``future_tolerance_s``: dropped; by less: fused at the last tick. Older than
        the history, or needing more than ``max_replayed_frames`` newer frames replayed:
        dropped as too old. Otherwise gated, fused (or counted as an outlier, and after
        ``relocation_frames`` consistent outliers: re-initialised there) and the newer
        odometry and frames replayed.
        """
        tc, zx, zy, zh = vision
        if not (_isfinite(tc) and _isfinite(zx) and _isfinite(zy) and _isfinite(zh)):
            self.frames_dropped_not_finite += 1
            return self.pose
        if tc > self._t:
            if tc > self._t + self._future_tol:
                self.frames_dropped_future += 1
                return self.pose
            tc = self._t
        i = self._rewind(tc)
        if i is None:
            self.frames_dropped_too_old += 1
            return self.pose
        z = np.array([[zx], [zy], [wrap_angle(zh)]])
        if not self._localised:
            i = self._restart_at(i, z, tc)
            self._localised = True
            self.frames_accepted += 1
        elif self._gated_update(z):
            self.frames_accepted += 1
            self._reloc.accepted()
            self._last_fused_t = max(self._last_fused_t, tc)
            if i >= 0:
                rec = self._records[i]
                rec.frames.append(z)
                rec.x, rec.p = self._ekf.x, self._ekf.P
            else:
                self._base_x, self._base_p = self._ekf.x, self._ekf.P
        else:
            self.frames_rejected_outlier += 1
            if self._reloc.rejected(zx, zy, zh):
                i = self._restart_at(i, z, tc)
                self.relocations += 1
        self._replay(i + 1)
        return self.pose

    @property
    def localised(self) -> bool:
        """True when the pose may be used to drive (see :meth:`status`)."""
        return self._localised and self._position_var() <= self._max_var

    def status(self) -> EstimatorStatus:
        """Mode, reason, covariance and counters (cheap; call at the telemetry rate)."""
        p = self._ekf.P
        var = self._position_var()
        age = self._t - self._last_fused_t
        if not self._localised:
            mode, reason = "not_localised", "not localised: waiting for the first vision frame"
        elif var > self._max_var:
            mode = "lost"
            reason = (
                f"not localised: position std {math.sqrt(var):.3f} m above "
                f"{math.sqrt(self._max_var):.3f} m (vision age {age:.2f} s)"
            )
        elif age > self._timeout:
            mode, reason = "odometry_only", f"no vision for {age:.2f} s: odometry only"
        else:
            mode, reason = "fused", "odometry and vision fused"
        return EstimatorStatus(
            self.localised,
            mode,
            reason,
            self._t,
            (
                float(p[0, 0]),
                float(p[0, 1]),
                float(p[0, 2]),
                float(p[1, 1]),
                float(p[1, 2]),
                float(p[2, 2]),
            ),
            self.frames_accepted,
            self.frames_rejected_outlier,
            self.frames_dropped_too_old,
            self.frames_dropped_not_finite,
            self.frames_dropped_future,
            self.relocations,
            self._reloc.consecutive_rejections,
            age,
            self._kl,
            self._kr,
            len(self._records),
        )

    @property
    def wheel_scales(self) -> tuple[float, float]:
        """The odometry's wheel scale factors (left, right): learned when calibrating, else 1."""
        return self._kl, self._kr

    @property
    def covariance(self) -> np.ndarray:
        """Copy of the full covariance P at the last closed interval."""
        return self._ekf.P.copy()

    @property
    def state(self) -> np.ndarray:
        """Copy of the state x at the last closed interval (column)."""
        return self._ekf.x.copy()

    # --- explicit state (flight-recorder snapshots) ---------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """Everything that evolves, as plain msgpack-able values, bit for bit: the filter's
        x and P, the history records (interval, ticks, composed increment, frames,
        posterior), the base state, the open interval, the cached pose terms, counters,
        the relocation run, the localised flag and the times. Arrays are ``[shape, bytes]``
        (float64, little-endian); per-tick travels are packed float64 triples."""
        ekf = self._ekf
        return {
            "x": _array_state(ekf.x),
            "P": _array_state(ekf.P),
            "t": self._t,
            "records": [_record_state(r) for r in self._records],
            "base": [_array_state(self._base_x), _array_state(self._base_p), self._base_t],
            "open": [
                self._open_t0,
                _ticks_state(self._open_ticks),
                self._obx,
                self._oby,
                self._obh,
            ],
            "cached": [self._x, self._y, self._h, self._c, self._s, self._kl, self._kr],
            "last_fused_t": self._last_fused_t,
            "localised": self._localised,
            "counters": [
                self.frames_accepted,
                self.frames_rejected_outlier,
                self.frames_dropped_too_old,
                self.frames_dropped_not_finite,
                self.frames_dropped_future,
                self.relocations,
            ],
            "relocation": self._reloc.state(),
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Set the state from :meth:`snapshot` (same configuration)."""
        ekf = self._ekf
        ekf.x = _array(state["x"])
        ekf.P = _array(state["P"])
        if ekf.x.shape != (self._n, 1):
            raise ValueError(f"estimator state of dimension {ekf.x.shape}, expected {self._n}")
        self._t = float(state["t"])
        self._records = [_record_from_state(r) for r in state["records"]]
        base_x, base_p, self._base_t = state["base"]
        self._base_x, self._base_p = _array(base_x), _array(base_p)
        self._open_t0, ticks, self._obx, self._oby, self._obh = state["open"]
        self._open_ticks = _ticks(ticks)
        self._x, self._y, self._h, self._c, self._s, self._kl, self._kr = state["cached"]
        self._last_fused_t = float(state["last_fused_t"])
        self._localised = bool(state["localised"])
        (
            self.frames_accepted,
            self.frames_rejected_outlier,
            self.frames_dropped_too_old,
            self.frames_dropped_not_finite,
            self.frames_dropped_future,
            self.relocations,
        ) = state["counters"]
        self._reloc.restore(state["relocation"])

    # --- internals ---------------------------------------------------------------------

    def _set_state(self, x: np.ndarray, p: np.ndarray) -> None:
        """Install (x, P) in the filter and refresh the cached floats the tick path reads."""
        ekf = self._ekf
        ekf.x, ekf.P = x, p
        self._refresh()

    def _refresh(self) -> None:
        x = self._ekf.x
        self._x = float(x[0, 0])
        self._y = float(x[1, 0])
        self._h = float(x[2, 0])
        self._c = _cos(self._h)
        self._s = _sin(self._h)
        if self._cal:
            self._kl = float(x[3, 0])
            self._kr = float(x[4, 0])
        else:
            self._kl = self._kr = 1.0

    def _position_var(self) -> float:
        """Largest eigenvalue of the 2x2 position covariance [m^2]."""
        p = self._ekf.P
        a = float(p[0, 0])
        d = float(p[1, 1])
        b = float(p[0, 1])
        return 0.5 * (a + d) + math.sqrt(0.25 * (a - d) * (a - d) + b * b)

    def _gated_update(self, z: np.ndarray) -> bool:
        """filterpy update with the chi-square gate; a rejected frame is rolled back."""
        ekf = self._ekf
        x0, p0 = ekf.x, ekf.P
        ekf.update(z, self._hjac, self._hx, R=self._R, residual=_residual)
        y = ekf.y
        if float((y.T @ ekf.SI @ y)[0, 0]) > self._gate:
            ekf.x, ekf.P = x0, p0
            return False
        ekf.x[2, 0] = wrap_angle(float(ekf.x[2, 0]))
        return True

    def _restart_at(self, i: int, z: np.ndarray, tc: float) -> int:
        """Re-initialise at the vision pose ``z`` (covariance R) at ``tc``; history before
        it is dropped and frames after it are forgotten (they belonged to the old belief).
        Learned wheel scales are kept. Returns the index the replay continues after (-1).
        """
        ekf = self._ekf
        x = ekf.x.copy()
        x[0:3] = z
        p = np.zeros((self._n, self._n))
        p[0:3, 0:3] = self._R
        if self._cal:
            p[3:, 3:] = ekf.P[3:, 3:]
        ekf.x, ekf.P = x, p
        recs = self._records
        del recs[: i + 1]
        for r in recs:
            r.frames = []
        self._base_x, self._base_p, self._base_t = x, p, tc
        self._last_fused_t = max(self._last_fused_t, tc)
        self._reloc.accepted()
        return -1

    def _predict(self, rec: Record) -> None:
        """One filterpy predict over ``rec``, then fuse the frames it carries (replay)."""
        ekf = self._ekf
        ekf.predict(rec)
        for z in rec.frames:
            ekf.update(z, self._hjac, self._hx, R=self._R, residual=_residual)
            ekf.x[2, 0] = wrap_angle(float(ekf.x[2, 0]))
        rec.x, rec.p = ekf.x, ekf.P

    def _close_open(self, t1: float) -> None:
        """Turn the open interval into a record (one predict) and trim the history."""
        rec = Record(self._open_t0, t1, self._open_ticks, self._inv_b)
        self._predict(rec)
        self._records.append(rec)
        self._open_t0 = t1
        self._open_ticks = []
        self._obx = self._oby = self._obh = 0.0
        self._trim(t1)
        self._refresh()

    def _trim(self, now: float) -> None:
        recs = self._records
        horizon = now - self._history
        drop = 0
        while drop < len(recs) and (
            recs[drop].t1_s < horizon or len(recs) - drop > self._max_records
        ):
            drop += 1
        if drop:
            last = recs[drop - 1]
            self._base_x, self._base_p, self._base_t = last.x, last.p, last.t1_s
            del recs[:drop]

    def _rewind(self, tc: float) -> int | None:
        """Put the filter at time ``tc`` with a record boundary there; return its index.

        -1 means the base state (tc equals the history's start); None: too old. The frames
        of the record ending exactly at ``tc`` are fused already; newer records are not
        replayed yet (``_replay``).
        """
        recs = self._records
        end = recs[-1].t1_s if recs else self._base_t
        if tc < self._base_t or (tc == self._base_t and recs):
            return None
        if tc == self._base_t:  # no records: the filter is at the base state
            return -1
        if tc >= end:  # inside the open interval: close the part up to tc
            if tc > end:
                before, after = split_ticks(self._open_ticks, self._open_t0, tc)
                rec = Record(self._open_t0, tc, before, self._inv_b)
                self._predict(rec)
                recs.append(rec)
                self._open_t0 = tc
                self._open_ticks = after
                # Frames faster than the interval and this recent would otherwise keep the
                # open interval from ever closing, and the history from being trimmed.
                self._trim(tc)
            return len(recs) - 1
        i = bisect_left(recs, tc, key=lambda r: r.t1_s)
        replayed = sum(len(r.frames) for r in recs[i:])
        if replayed > self._max_replayed:
            return None
        if i > 0:
            self._ekf.x, self._ekf.P = recs[i - 1].x, recs[i - 1].p
        else:
            self._ekf.x, self._ekf.P = self._base_x, self._base_p
        rec = recs[i]
        if tc < rec.t1_s:
            before, after = split_ticks(rec.ticks, rec.t0_s, tc)
            a = Record(rec.t0_s, tc, before, self._inv_b)
            b = Record(tc, rec.t1_s, after, self._inv_b)
            b.frames = rec.frames
            recs[i : i + 1] = [a, b]
            rec = a
        self._predict(rec)
        return i

    def _replay(self, start: int) -> None:
        """Re-predict records ``start``.. (with their frames) and rebuild the open interval."""
        recs = self._records
        for k in range(start, len(recs)):
            self._predict(recs[k])
        self._refresh()
        self._obx, self._oby, self._obh = compose(
            self._open_ticks, self._inv_b, self._kl, self._kr
        )[:3]


# --- explicit state helpers ------------------------------------------------------------------
_TICK = struct.Struct("<3d")


_F8 = np.dtype("<f8")


def _array_state(value: object) -> list[object] | None:
    """A float64 array as ``[shape, bytes]`` (little-endian; None stays None)."""
    if value is None:
        return None
    array = value
    if type(array) is not np.ndarray or array.dtype != _F8 or not array.flags.c_contiguous:
        array = np.ascontiguousarray(value, dtype=_F8)
    return [list(array.shape), array.tobytes()]


def _array(state: Any) -> Any:
    """An array back from :func:`_array_state` (a writable float64 copy)."""
    if state is None:
        return None
    shape, data = state
    return np.frombuffer(data, dtype=_F8).reshape(shape).astype(np.float64)


def _ticks_state(ticks: list[tuple[float, float, float]]) -> bytes:
    """Per-tick travels (time, left, right) as packed float64 triples."""
    return struct.pack(f"<{3 * len(ticks)}d", *chain.from_iterable(ticks))


def _ticks(data: bytes) -> list[tuple[float, float, float]]:
    return list(_TICK.iter_unpack(data))  # type: ignore[arg-type]


def _record_state(rec: Record) -> list[object]:
    return [
        rec.t0_s,
        rec.t1_s,
        _ticks_state(rec.ticks),
        [
            rec.bx_m,
            rec.by_m,
            rec.bh_rad,
            rec.sum_left_m,
            rec.sum_right_m,
            rec.abs_d_m,
            rec.abs_h_rad,
        ],
        [_array_state(z) for z in rec.frames],
        _array_state(rec.x),
        _array_state(rec.p),
    ]


def _record_from_state(state: list[Any]) -> Record:
    t0, t1, ticks, composed, frames, x, p = state
    rec = Record.__new__(Record)  # the composed values are restored, not recomputed
    rec.t0_s, rec.t1_s, rec.ticks = t0, t1, _ticks(ticks)
    (
        rec.bx_m,
        rec.by_m,
        rec.bh_rad,
        rec.sum_left_m,
        rec.sum_right_m,
        rec.abs_d_m,
        rec.abs_h_rad,
    ) = composed
    rec.frames = [_array(z) for z in frames]
    rec.x, rec.p = _array(x), _array(p)
    return rec
