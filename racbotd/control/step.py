"""The control step: one synchronous, deterministic call per tick, Fig. 3 end to end.

    counts -> binary interpreter (28) -> displacements (30)-(31) -> estimator -> pose
           -> wheel speeds -> direct kinematics (29) -> measured (v, w)
    reference -> pose error (10) -> Kanayama (15)-(16) | Aicardi point law | halt
           -> speed/acceleration envelope -> (v_d, w_d, dv_d, dw_d)
           -> adaptive dynamics (7)-(9), MRAC -> wheel torques
           -> motor block (21)-(27) -> currents, duties, PWM words
           -> adaptation update unless saturated (anti-windup)

Time is an argument; there is no I/O, no clock, no global state, no logging. Faults (time
not strictly increasing, a gap above ``loop.max_tick_period_s``, a non-finite time, pose,
reference or command) give zero PWM words for that tick and ``mode == StepMode.FAULT``;
odometry still integrates the exact counter deltas so the pose is not lost.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from racbotd.control.adaptive import AdaptiveDynamics
from racbotd.control.encoders import WheelEncoders
from racbotd.control.interfaces import (
    PointTarget,
    Pose,
    PoseEstimator,
    Reference,
    ReferenceSample,
    StepMode,
    StepOutput,
    VisionSample,
)
from racbotd.control.kinematic import KanayamaController, VelocityLimiter
from racbotd.control.motor import TorqueToDuty
from racbotd.control.odometry import DeadReckoning
from racbotd.control.point_stabilisation import PointStabiliser
from racbotd.control.pose_error import pose_error

if TYPE_CHECKING:  # pydantic models at type-check time only: the control loop's
    # process never imports pydantic (it gets the validated values as plain attributes)
    from racbotd.config import ControlConfig

__all__ = ["ControlStep"]

_isfinite = math.isfinite
_NAN = math.nan


class ControlStep:
    """Controller and estimator plumbing of one robot; call :meth:`step` once per tick.

    Args:
        config: the validated control configuration (read once here).
        estimator: a :class:`PoseEstimator`; dead reckoning when omitted. The
            :class:`racbotd.estimation.OdometryVisionEKF` fuses the ``vision`` of
            :meth:`step`.

    Lifecycle: :meth:`reset` latches the counters, the time and the initial pose; the first
    :meth:`step` without a prior reset does that itself and returns a zero command
    (``StepMode.INIT``). Same inputs after the same reset give bit-identical outputs.
    """

    def __init__(self, config: ControlConfig, estimator: PoseEstimator | None = None) -> None:
        self.config = config
        self.estimator: PoseEstimator = (
            estimator if estimator is not None else DeadReckoning(config.geometry.wheelbase_m)
        )
        self._b = config.geometry.wheelbase_m
        self._inv_r_l = 1.0 / config.geometry.radius_left_m  # rim speed -> wheel rad/s
        self._inv_r_r = 1.0 / config.geometry.radius_right_m
        self._max_dt = config.loop.max_tick_period_s
        self.encoders = WheelEncoders(config.encoder, config.drivetrain, config.geometry)
        self.kinematic = KanayamaController(config.kinematic)
        self.limiter = VelocityLimiter(config.kinematic, config.geometry)
        self.point = PointStabiliser(config.point)
        self.dynamics = AdaptiveDynamics(config.dynamics, config.adaptive, config.geometry)
        self.torque_to_duty = TorqueToDuty(config.motor, config.drivetrain)
        self._initialised = False
        self._t = 0.0
        self._last_target: PointTarget | None = None
        self._acc_v = 0.0  # model-predicted acceleration over the coming interval
        self._acc_w = 0.0
        self._ff_tau = config.dynamics.feedforward_time_constant_s
        self._dv_ff = 0.0  # low-passed feed-forward accelerations (dv_d, dw_d)
        self._dw_ff = 0.0

    def state(self) -> list[object]:
        """The evolving state as plain values (flight-recorder snapshots; the estimator is
        its owner's to save)."""
        target = self._last_target
        return [
            self._initialised,
            self._t,
            None if target is None else list(target),
            self._acc_v,
            self._acc_w,
            self._dv_ff,
            self._dw_ff,
            self.encoders.state(),
            self.limiter.state(),
            self.point.state(),
            self.dynamics.state(),
        ]

    def restore(self, state: list[object]) -> None:
        """Set the state from :meth:`state` (the estimator's is restored by its owner)."""
        (
            self._initialised,
            self._t,
            target,
            self._acc_v,
            self._acc_w,
            self._dv_ff,
            self._dw_ff,
            encoders,
            limiter,
            point,
            dynamics,
        ) = state
        self._last_target = None if target is None else PointTarget(*target)  # type: ignore[misc]
        self.encoders.restore(encoders)  # type: ignore[arg-type]
        self.limiter.restore(limiter)  # type: ignore[arg-type]
        self.point.restore(point)  # type: ignore[arg-type]
        self.dynamics.restore(dynamics)  # type: ignore[arg-type]

    def reset(
        self,
        counts_left: int,
        counts_right: int,
        time_s: float,
        pose: Pose | None = None,
        reset_adaptation: bool = True,
    ) -> None:
        """Latch counters and time, set the pose; controller state back to rest.

        ``pose=None`` lets the estimator start as configured (dead reckoning: its start pose,
        ORIGIN by default; the EKF: its configured pose, or wait for vision).
        """
        self.encoders.reset(counts_left, counts_right)
        self.estimator.reset(pose, time_s)
        self.limiter.reset()
        self.point.reset()
        if reset_adaptation:
            self.dynamics.reset()
        self._t = time_s
        self._last_target = None
        self._acc_v = self._acc_w = 0.0
        self._dv_ff = self._dw_ff = 0.0
        self._initialised = True

    def step(
        self,
        counts_left: int,
        counts_right: int,
        time_s: float,
        reference: Reference,
        *,
        vision: VisionSample | None = None,
    ) -> StepOutput:
        """Run one tick: raw counter reads (left, right), the tick time and the reference.

        ``vision``: the camera pose that arrived since the last tick (capture time on the
        local clock), fused after this tick's odometry and before the control law; None
        (the usual tick) changes nothing. On the very first call it is dropped (no odometry
        origin yet).
        """
        if not self._initialised:
            self.reset(counts_left, counts_right, time_s)
            return self._zero_output(time_s, 0.0, StepMode.INIT, fault=False)
        dt = time_s - self._t
        time_ok = _isfinite(dt) and 0.0 < dt <= self._max_dt
        enc = self.encoders
        b = self._b
        hb = 0.5 * b * self._acc_w
        d_l, d_r, s_l, s_r = enc.update(
            counts_left,
            counts_right,
            dt if time_ok else None,
            self._acc_v - hb,
            self._acc_v + hb,
            elapsed_s=dt,
        )
        self._acc_v = self._acc_w = 0.0
        pose = self.estimator.propagate(d_l, d_r, time_s)
        if vision is not None:
            pose = self.estimator.correct(vision)
        if _isfinite(time_s) and time_s > self._t:  # the clock only moves forward
            self._t = time_s
        if not time_ok:
            enc.restart_speed(s_l, s_r)
            self.limiter.reset(0.5 * (s_l + s_r), (s_r - s_l) / b)
            self._dv_ff = self._dw_ff = 0.0
            return self._zero_output(time_s, dt, StepMode.FAULT, fault=True, pose=pose)
        v_meas = 0.5 * (s_l + s_r)
        w_meas = (s_r - s_l) / b
        x, y, h = pose

        # Reference -> desired twist.
        if reference is None:
            mode = StepMode.HALT
            v_cmd = w_cmd = 0.0
            rx, ry, rh, rv, rw = x, y, h, 0.0, 0.0
            x_e = y_e = h_e = 0.0
            self._last_target = None
        elif isinstance(reference, ReferenceSample):
            mode = StepMode.TRACK
            rx, ry, rh, rv, rw = reference[:5]
            x_e, y_e, h_e = pose_error(x, y, h, rx, ry, rh)
            v_cmd, w_cmd = self.kinematic.command(x_e, y_e, h_e, rv, rw)
            self._last_target = None
        elif isinstance(reference, PointTarget):
            if reference != self._last_target:
                self.point.reset()
                self._last_target = reference
            rx, ry, rh_opt = reference
            rh = rh_opt if rh_opt is not None else h
            rv = rw = 0.0
            x_e, y_e, h_e = pose_error(x, y, h, rx, ry, rh)
            v_cmd, w_cmd, mode = self.point.command(x, y, h, rx, ry, rh_opt, dt)
        else:
            raise TypeError(f"unsupported reference type {type(reference).__name__}")
        if not (_isfinite(v_cmd) and _isfinite(w_cmd)):
            self.limiter.reset(v_meas, w_meas)
            self._dv_ff = self._dw_ff = 0.0
            return self._zero_output(time_s, dt, StepMode.FAULT, fault=True, pose=pose)

        # Envelope, dynamics, motor.
        v_d, w_d, dv_d, dw_d, limited = self.limiter.limit(v_cmd, w_cmd, dt)
        dv_raw, dw_raw = dv_d, dw_d
        tau_ff = self._ff_tau
        if tau_ff > 0.0:
            # The backward difference of a command that steps at each camera correction is a
            # one-tick spike at the acceleration limit; low-passed, a step feeds forward its
            # size spread over tau_ff instead (config: feedforward_time_constant_s).
            k = dt / (tau_ff + dt)
            dv_d = self._dv_ff = self._dv_ff + (dv_d - self._dv_ff) * k
            dw_d = self._dw_ff = self._dw_ff + (dw_d - self._dw_ff) * k
        dyn = self.dynamics
        tau_l, tau_r, _, _ = dyn.torques(v_d, w_d, dv_d, dw_d, v_meas, w_meas, dv_raw, dw_raw)
        mc = self.torque_to_duty.command(tau_l, tau_r, s_l * self._inv_r_l, s_r * self._inv_r_r)
        fault = mc.fault
        frozen = not dyn.adapt(dt, mc.saturated, mc.scale)
        if fault:
            mode = StepMode.FAULT
            tau_l = tau_r = 0.0
        else:
            tau_l *= mc.scale
            tau_r *= mc.scale
            self._acc_v, self._acc_w = dyn.expected_accel(mc.scale)
        return StepOutput(
            pwm_word_left=mc.word_left,
            pwm_word_right=mc.word_right,
            duty_left=mc.duty_left,
            duty_right=mc.duty_right,
            current_left_a=mc.current_left_a,
            current_right_a=mc.current_right_a,
            torque_left_nm=tau_l,
            torque_right_nm=tau_r,
            time_s=time_s,
            dt_s=dt,
            mode=mode,
            x_m=x,
            y_m=y,
            h_rad=h,
            ref_x_m=rx,
            ref_y_m=ry,
            ref_h_rad=rh,
            ref_v_mps=rv,
            ref_w_radps=rw,
            x_e_m=x_e,
            y_e_m=y_e,
            h_e_rad=h_e,
            v_cmd_mps=v_cmd,
            w_cmd_radps=w_cmd,
            v_d_mps=v_d,
            w_d_radps=w_d,
            dv_d_mps2=dv_d,
            dw_d_radps2=dw_d,
            v_mps=v_meas,
            w_radps=w_meas,
            wheel_speed_left_mps=s_l,
            wheel_speed_right_mps=s_r,
            mass_kg=dyn.m_hat,
            inertia_kgm2=dyn.i_hat,
            friction_linear_n_per_mps=dyn.cv_hat,
            friction_angular_nm_per_radps=dyn.cw_hat,
            bias_force_n=dyn.dv_hat,
            bias_torque_nm=dyn.dw_hat,
            actuator_scale=mc.scale,
            velocity_limited=limited,
            saturated=mc.saturated,
            adaptation_frozen=frozen,
            fault=fault,
        )

    def _zero_output(
        self, time_s: float, dt: float, mode: StepMode, fault: bool, pose: Pose | None = None
    ) -> StepOutput:
        """What a tick that commands nothing reports: zero actuation, the pose it has, NaN
        for what it did not compute (reference, errors, measured speeds)."""
        x, y, h = pose if pose is not None else self.estimator.pose
        dyn = self.dynamics
        n = _NAN
        return StepOutput(
            pwm_word_left=0,
            pwm_word_right=0,
            duty_left=0.0,
            duty_right=0.0,
            current_left_a=0.0,
            current_right_a=0.0,
            torque_left_nm=0.0,
            torque_right_nm=0.0,
            time_s=time_s,
            dt_s=dt,
            mode=mode,
            x_m=x,
            y_m=y,
            h_rad=h,
            ref_x_m=n,
            ref_y_m=n,
            ref_h_rad=n,
            ref_v_mps=n,
            ref_w_radps=n,
            x_e_m=n,
            y_e_m=n,
            h_e_rad=n,
            v_cmd_mps=0.0,
            w_cmd_radps=0.0,
            v_d_mps=0.0,
            w_d_radps=0.0,
            dv_d_mps2=0.0,
            dw_d_radps2=0.0,
            v_mps=n,
            w_radps=n,
            wheel_speed_left_mps=n,
            wheel_speed_right_mps=n,
            mass_kg=dyn.m_hat,
            inertia_kgm2=dyn.i_hat,
            friction_linear_n_per_mps=dyn.cv_hat,
            friction_angular_nm_per_radps=dyn.cw_hat,
            bias_force_n=dyn.dv_hat,
            bias_torque_nm=dyn.dw_hat,
            actuator_scale=0.0,
            velocity_limited=False,
            saturated=False,
            adaptation_frozen=True,
            fault=fault,
        )
