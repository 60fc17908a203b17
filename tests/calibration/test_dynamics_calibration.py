"""Dynamics calibration (racbotd.calibration.dynamics): the manoeuvres, the least squares.

Two kinds of data: a synthetic rigid body (known m, I, frictions; duties of a chosen signal;
the wheels' counts quantised as the encoders do and the speed tracker's lagging speeds), and
closed-loop lock-step runs of the daemon on the motor plant with the camera, the robot 1.3x
as heavy and 0.7x as inert as configured (the issue's test: each recovered within 5 % of what
the daemon's model stands for, ``sim.plant_config.effective_*``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import tomllib

import numpy as np
import pytest
from scipy.signal import butter, sosfiltfilt

import protocol
from racbotd.calibration.dynamics import (
    DEFAULT_TURNS_RAD,
    CalibrationError,
    DynamicsCalibration,
    calibrate_dynamics,
    excitation_program,
)
from racbotd.calibration.errors import CalibrationError as CalibrationErrorOfErrors
from racbotd.config import ControlConfig, RacbotdConfig
from racbotd.control import AlphaBetaTracker, Pose, StepMode
from racbotd.flight.format import Recording
from sim.plant_config import effective_inertia_kgm2, effective_mass_kg, plant_config_from_control
from sim.scenarios_lib._runner import CameraSettings, run_lockstep

CONTROL = ControlConfig()
TICK_S = 0.001


# --- a synthetic rigid body --------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Body:
    """The true robot of a synthetic run (about the lock-step runs' effective values)."""

    mass_kg: float = 1.99
    inertia_kgm2: float = 0.00444
    viscous_linear_n_per_mps: float = 0.5
    viscous_angular_nm_per_radps: float = 0.005
    coulomb_force_n: float = 0.1
    coulomb_torque_nm: float = 0.0067


def excitation_duties(duration_s: float = 26.0) -> tuple[np.ndarray, np.ndarray]:
    """Left and right duties: 1 s at rest, 12 s of linear pushes (a 3 s square wave of 0.7
    plus a 0.7 Hz sine of 0.2), 1 s at rest, 11 s of turning pushes (a 1.5 s square wave of
    +-0.5 per wheel), 1 s at rest."""
    t = np.arange(1, round(duration_s / TICK_S) + 1) * TICK_S
    common = np.where(
        (t >= 1.0) & (t < 13.0),
        0.7 * np.sign(np.sin(2 * np.pi * (t - 1.0) / 3.0)) + 0.2 * np.sin(2 * np.pi * 0.7 * t),
        0.0,
    )
    diff = np.where((t >= 14.0) & (t < 25.0), 0.5 * np.sign(np.sin(2 * np.pi * t / 1.5)), 0.0)
    return common - diff, common + diff


def synthetic_recording(
    body: Body = Body(),
    duties: tuple[np.ndarray, np.ndarray] | None = None,
    *,
    seed: int = 0,
    force_noise_n: float = 0.0,
    torque_noise_nm: float = 0.0,
    missed_fraction: float = 0.0,
    jitter_s: float = 0.0,
    control: ControlConfig = CONTROL,
) -> Recording:
    """A recording of ``body`` driven open loop by ``duties`` (held over each tick, as the
    card does) through DC motors without back-EMF compensation: wheel current (duty V_s -
    k_e N u / r) / R, so the motors add the damping 2 k (linear) and k b^2 / 2 (angular),
    k = eta N^2 k_t k_e / (R r^2). Each tick is integrated exactly (the Coulomb terms, smoothed
    below 1 mm/s and 0.01 rad/s, held at their start-of-tick value). Measured: each wheel's
    counts (quantised, random power-up phase), their deltas as ``d_*_m`` and a plain
    alpha-beta tracker's speeds (no known input: it lags by ~20 ms under acceleration).
    ``*_noise_*``: white disturbances on the body, held over each tick (unmodelled forces).
    ``missed_fraction``: ticks the loop missed at random (no record; the card holds the last
    duty and the next tick's counter delta covers both); ``jitter_s``: uniform noise on the
    recorded tick times (the wake-up's lateness)."""
    duty_l, duty_r = duties if duties is not None else excitation_duties()
    n = len(duty_l)
    rng = np.random.default_rng(seed)
    kept = np.arange(n)
    if missed_fraction > 0.0:
        kept = np.flatnonzero((rng.random(n) >= missed_fraction) | (np.arange(n) == 0))
        held = kept[np.searchsorted(kept, np.arange(n), side="right") - 1]
        duty_l, duty_r = duty_l[held], duty_r[held]
    g, d, mo, enc = control.geometry, control.drivetrain, control.motor, control.encoder
    r, b, gear, eta = g.wheel_radius_m, g.wheelbase_m, d.gear_ratio, d.gear_efficiency
    k_t, res, v_s = mo.back_emf_v_per_radps, mo.resistance_ohm, mo.supply_voltage_v
    force_per_duty = eta * gear * k_t * v_s / (r * res)  # rim force at zero speed [N]
    emf_damping = eta * gear**2 * k_t * k_t / (res * r * r)  # per wheel [N/(m/s)]
    m_per_count = 2 * math.pi * r / (enc.counts_per_motor_rev * gear)
    force = force_per_duty * (duty_l + duty_r) + force_noise_n * rng.standard_normal(n)
    moment = 0.5 * b * force_per_duty * (duty_r - duty_l)
    moment = moment + torque_noise_nm * rng.standard_normal(n)
    axes = (
        # (inertia, total damping, Coulomb, its smoothing, drive per tick)
        (
            body.mass_kg,
            body.viscous_linear_n_per_mps + 2 * emf_damping,
            body.coulomb_force_n,
            1e-3,
            force,
        ),
        (
            body.inertia_kgm2,
            body.viscous_angular_nm_per_radps + emf_damping * b * b / 2,
            body.coulomb_torque_nm,
            1e-2,
            moment,
        ),
    )
    travel_axes = []
    for inertia, damping, coulomb, eps, drive in axes:
        tau = inertia / damping
        decay = math.exp(-TICK_S / tau)
        gain = tau * (1.0 - decay)  # integral of the decaying part over a tick [s]
        speed = travelled = 0.0
        positions = np.zeros(n)
        for k in range(n):
            positions[k] = travelled  # read at tick k; its duty acts until tick k + 1
            steady = (drive[k] - coulomb * speed / math.sqrt(speed * speed + eps * eps)) / damping
            travelled += steady * TICK_S + (speed - steady) * gain
            speed = steady + (speed - steady) * decay
        travel_axes.append(positions)
    distance, heading = travel_axes
    pos = np.column_stack((distance - 0.5 * b * heading, distance + 0.5 * b * heading))
    counts = np.floor(pos / m_per_count + rng.uniform(0.0, 1.0, 2))[kept]
    travel = np.diff(counts, axis=0, prepend=counts[:1]) * m_per_count
    t = (kept + 1) * TICK_S
    speeds = np.zeros((len(kept), 2))
    trackers = [AlphaBetaTracker(enc.speed_filter_time_constant_s) for _ in range(2)]
    for tracker, c in zip(trackers, counts[0], strict=True):
        tracker.reset(float(c))
    intervals = np.diff(t, prepend=t[0] - TICK_S)
    for k, dt in enumerate(intervals):
        for side in (0, 1):
            speeds[k, side] = trackers[side].update(float(counts[k, side]), dt) * m_per_count
    if jitter_s > 0.0:
        t = t + rng.uniform(0.0, jitter_s, len(t))
    torque_per_duty = v_s / res * eta * gear * k_t  # what the daemon believes it commands
    duty_l, duty_r = duty_l[kept], duty_r[kept]
    n = len(kept)
    nominal = control.dynamics
    ticks = {
        "time_s": t,
        "duty_left": duty_l.astype(float),
        "duty_right": duty_r.astype(float),
        "torque_left_nm": torque_per_duty * duty_l,
        "torque_right_nm": torque_per_duty * duty_r,
        "d_left_m": travel[:, 0],
        "d_right_m": travel[:, 1],
        "wheel_speed_left_mps": speeds[:, 0],
        "wheel_speed_right_mps": speeds[:, 1],
        "saturated": np.zeros(n, dtype=bool),
        "actuator_scale": np.ones(n),
        "fault": np.zeros(n, dtype=bool),
        "mode": np.full(n, int(StepMode.TRACK)),
        "mass_kg": np.full(n, nominal.mass_kg),
        "inertia_kgm2": np.full(n, nominal.inertia_kgm2),
        "friction_linear_n_per_mps": np.full(n, nominal.viscous_linear_n_per_mps),
        "friction_angular_nm_per_radps": np.full(n, nominal.viscous_angular_nm_per_radps),
        "bias_force_n": np.zeros(n),
        "bias_torque_nm": np.zeros(n),
    }
    return Recording(header={}, files=[], ticks=ticks)


@functools.cache
def synthetic(seed: int = 0) -> Recording:
    """The default synthetic run (computed once per seed)."""
    return synthetic_recording(seed=seed)


def relative_errors(result: DynamicsCalibration, body: Body) -> dict[str, float]:
    """Relative errors of the four configured parameters."""
    return {
        "m": result.mass_kg / body.mass_kg - 1.0,
        "I": result.inertia_kgm2 / body.inertia_kgm2 - 1.0,
        "c_v": result.viscous_linear_n_per_mps / body.viscous_linear_n_per_mps - 1.0,
        "c_w": result.viscous_angular_nm_per_radps / body.viscous_angular_nm_per_radps - 1.0,
    }


def with_ticks(recording: Recording, **columns: np.ndarray) -> Recording:
    """``recording`` with some tick columns replaced."""
    return dataclasses.replace(recording, ticks={**recording.ticks, **columns})


# --- synthetic: accuracy ----------------------------------------------------------------------
def test_synthetic_rigid_body_is_recovered_within_one_percent():
    body = Body()
    result = calibrate_dynamics(synthetic(), CONTROL)
    errors = relative_errors(result, body)
    assert all(abs(e) < 0.01 for e in errors.values()), errors
    assert result.coulomb_force_n == pytest.approx(body.coulomb_force_n, rel=0.05)
    assert result.coulomb_torque_nm == pytest.approx(body.coulomb_torque_nm, rel=0.05)
    assert abs(result.bias_force_n) < 0.005 and abs(result.bias_torque_nm) < 0.0003
    assert result.r2_linear > 0.999 and result.r2_angular > 0.999
    # the rests (and the slow ends of each swing) are left out, the rest is used
    # (12 s of linear and 11 s of angular pushes, and the coasting after them)
    assert 5000 < result.ticks_linear < 14000 and 4000 < result.ticks_angular < 12000
    assert result.excited_linear > 1000 and result.excited_angular > 1000


def test_missed_ticks_and_late_wake_ups_change_nothing():
    """1 % of the ticks missed (as on the robot: DAEMON.md) and tick times late by up to
    50 us: the fit puts each tick on its 1 ms slot and holds the duty over the missed ones."""
    body = Body()
    recording = synthetic_recording(body, seed=4, missed_fraction=0.01, jitter_s=50e-6)
    assert 0.005 < 1.0 - recording.tick_count / 26000 < 0.02
    result = calibrate_dynamics(recording, CONTROL)
    errors = relative_errors(result, body)
    assert all(abs(e) < 0.01 for e in errors.values()), errors
    assert result.ticks_linear > 5000  # not cut into pieces at each missed tick


def test_the_speed_trackers_lag_would_bias_the_fit_the_counts_do_not():
    """The plain tracker lags ~20 ms behind the counts under acceleration; fitting its
    speeds moves the estimates by several times what fitting the counts leaves."""
    body = Body()
    counts = relative_errors(calibrate_dynamics(synthetic(), CONTROL), body)
    tracker = relative_errors(
        calibrate_dynamics(synthetic(), CONTROL, speed_source="tracker", min_r2=0.0), body
    )
    worst_counts = max(abs(e) for e in counts.values())
    worst_tracker = max(abs(e) for e in tracker.values())
    assert worst_tracker > 0.03 and worst_tracker > 5 * worst_counts, (counts, tracker)


def test_the_commanded_torque_reads_the_back_emf_as_friction():
    """Without back-EMF compensation the motors give less than commanded by a
    speed-proportional force: fitting the commands adds exactly that damping to c_v, c_w
    (2 eta N^2 k_t k_e / (R r^2) and half of it times b^2/2); the delivered torque does not."""
    body = Body()
    result = calibrate_dynamics(synthetic(), CONTROL, torque_source="command")
    g, d, mo = CONTROL.geometry, CONTROL.drivetrain, CONTROL.motor
    per_wheel = (d.gear_efficiency * d.gear_ratio**2 * mo.back_emf_v_per_radps**2) / (
        mo.resistance_ohm * g.wheel_radius_m**2
    )
    assert result.viscous_linear_n_per_mps == pytest.approx(
        body.viscous_linear_n_per_mps + 2 * per_wheel, rel=0.01
    )
    assert result.viscous_angular_nm_per_radps == pytest.approx(
        body.viscous_angular_nm_per_radps + per_wheel * g.wheelbase_m**2 / 2, rel=0.01
    )
    assert result.mass_kg == pytest.approx(body.mass_kg, rel=0.01)


def test_the_one_sigma_matches_the_spread_over_noise_seeds():
    """With unmodelled force noise (the residual's dominant part) the reported 1-sigma
    describes the scatter of the estimates over independent runs: the RMS of error/sigma over
    8 seeds and the four parameters is near 1 (the white-residual formula, which ignores
    that a low-passed residual is correlated over ~50 ticks, gives several times less)."""
    body = Body()
    z = []
    for seed in range(8):
        recording = synthetic_recording(
            body, seed=100 + seed, force_noise_n=0.5, torque_noise_nm=0.02
        )
        result = calibrate_dynamics(recording, CONTROL)
        z += [
            (result.mass_kg - body.mass_kg) / result.mass_sigma_kg,
            (result.inertia_kgm2 - body.inertia_kgm2) / result.inertia_sigma_kgm2,
            (result.viscous_linear_n_per_mps - body.viscous_linear_n_per_mps)
            / result.viscous_linear_sigma_n_per_mps,
            (result.viscous_angular_nm_per_radps - body.viscous_angular_nm_per_radps)
            / result.viscous_angular_sigma_nm_per_radps,
        ]
    rms_z = math.sqrt(sum(x * x for x in z) / len(z))
    assert 0.5 < rms_z < 2.0, z


# --- result formats -------------------------------------------------------------------------
def test_the_toml_fragment_is_a_valid_control_dynamics_section():
    result = calibrate_dynamics(synthetic(), CONTROL)
    fragment = result.toml_fragment()
    document = tomllib.loads(fragment)
    assert set(document) == {"control"} and set(document["control"]) == {"dynamics"}
    assert set(document["control"]["dynamics"]) == {
        "mass_kg",
        "inertia_kgm2",
        "viscous_linear_n_per_mps",
        "viscous_angular_nm_per_radps",
    }
    config = RacbotdConfig.model_validate(document)
    dyn = config.control.dynamics
    for got, want in (
        (dyn.mass_kg, result.mass_kg),
        (dyn.inertia_kgm2, result.inertia_kgm2),
        (dyn.viscous_linear_n_per_mps, result.viscous_linear_n_per_mps),
        (dyn.viscous_angular_nm_per_radps, result.viscous_angular_nm_per_radps),
    ):
        assert got == float(f"{want:.6g}")  # 6 significant digits
    assert dyn.velocity_gain_per_s == ControlConfig().dynamics.velocity_gain_per_s  # untouched


def test_a_friction_fitted_just_below_zero_is_written_as_zero():
    result = calibrate_dynamics(synthetic(), CONTROL)
    slightly_negative = dataclasses.replace(
        result, viscous_angular_nm_per_radps=-1e-5, viscous_angular_sigma_nm_per_radps=1e-4
    )
    fragment = slightly_negative.toml_fragment()
    document = tomllib.loads(fragment)
    assert document["control"]["dynamics"]["viscous_angular_nm_per_radps"] == 0.0
    assert "written as 0" in fragment
    RacbotdConfig.model_validate(document)


def test_as_dict_is_json_ready_and_holds_sigmas_fit_and_cross_check():
    result = calibrate_dynamics(synthetic(), CONTROL)
    data = json.loads(json.dumps(result.as_dict()))
    mass = data["parameters"]["mass_kg"]
    assert mass["value"] == pytest.approx(result.mass_kg)
    assert mass["sigma"] == pytest.approx(result.mass_sigma_kg)
    assert mass["relative_sigma"] == pytest.approx(result.mass_sigma_kg / result.mass_kg)
    # the synthetic run's "adaptive estimates" are the nominal model
    assert mass["adaptive"] == pytest.approx(CONTROL.dynamics.mass_kg)
    assert mass["adaptive_relative_difference"] == pytest.approx(
        CONTROL.dynamics.mass_kg / result.mass_kg - 1.0
    )
    assert "adaptive" not in data["parameters"]["coulomb_force_n"]  # the daemon has none
    bias = data["parameters"]["bias_force_n"]
    assert bias["adaptive"] == 0.0 and "adaptive_relative_difference" not in bias
    with pytest.raises(KeyError):
        result.adaptive_difference("bias_force_n")
    assert data["fit"]["ticks_linear"] == result.ticks_linear
    assert data["fit"]["r2_angular"] == pytest.approx(result.r2_angular)
    assert data["fit"]["torque_source"] == "delivered"
    assert mass["configured"] == CONTROL.dynamics.mass_kg


def test_summary_lines_give_each_value_with_sigma_configured_and_adaptive():
    result = calibrate_dynamics(synthetic(), CONTROL)
    lines = result.summary_lines()
    assert lines[0].startswith(f"dynamics calibration: least squares over {result.ticks_linear}")
    mass = next(line for line in lines if line.startswith("mass_kg"))
    assert f"{result.mass_kg:.6g} kg" in mass
    assert (
        f"+/- {result.mass_sigma_kg:.2g} ({result.relative_sigma('mass_kg') * 100:.3f} %)" in mass
    )
    assert f"configured {CONTROL.dynamics.mass_kg:.6g}" in mass
    assert f"({result.adaptive_difference('mass_kg') * 100:+.1f} %)" in mass
    assert any(line.startswith("viscous_angular_nm_per_radps") for line in lines)
    assert "Coulomb-like drag" in lines[-1]


# --- errors ---------------------------------------------------------------------------------
def test_calibration_error_is_a_value_error_shared_with_the_other_calibrations():
    assert CalibrationError is CalibrationErrorOfErrors
    assert issubclass(CalibrationError, ValueError)


def test_no_turns_is_no_angular_excitation():
    duty_l, duty_r = excitation_duties()
    common = 0.5 * (duty_l + duty_r)
    recording = synthetic_recording(duties=(common, common))
    with pytest.raises(CalibrationError, match=r"angular axis: no angular excitation") as info:
        calibrate_dynamics(recording, CONTROL)
    assert "in-place turns" in str(info.value)


def test_cruising_without_accelerating_is_too_few_excited_ticks():
    """A slow duty ramp: the robot moves for seconds but never accelerates above the
    threshold, so inertia cannot be told from friction."""
    t = np.arange(1, 20001) * TICK_S
    ramp = np.clip(0.05 * t, 0.0, 0.5)
    turn = np.where(t > 10.0, 0.2 * np.sign(np.sin(2 * np.pi * t / 1.5)), 0.0)
    recording = synthetic_recording(duties=(ramp - turn, ramp + turn))
    with pytest.raises(CalibrationError, match=r"linear axis: too few excited ticks: \d+ of"):
        calibrate_dynamics(recording, CONTROL)


def test_a_motor_wired_backwards_gives_an_implausible_mass():
    """The recorded duties of the opposite sign to what drove the wheels (a lead swapped
    after the recording's configuration was written): forces against the accelerations."""
    recording = synthetic()
    flipped = with_ticks(
        recording,
        duty_left=-recording.ticks["duty_left"],
        duty_right=-recording.ticks["duty_right"],
    )
    with pytest.raises(
        CalibrationError, match=r"implausible mass -[\d.]+ \+- [\d.e-]+ kg \(not positive\)"
    ):
        calibrate_dynamics(flipped, CONTROL)


def test_a_mass_outside_the_adaptive_bounds_is_refused_with_the_bounds():
    heavy = Body(mass_kg=6.5)
    recording = synthetic_recording(heavy)
    with pytest.raises(CalibrationError, match=r"mass 6\.\d+ .* outside control\.adaptive"):
        calibrate_dynamics(recording, CONTROL)


def test_forces_the_model_lacks_give_a_low_r2():
    """Large random pushes on the body (a collision-rich run): the fit explains little."""
    recording = synthetic_recording(force_noise_n=40.0, torque_noise_nm=2.0, seed=3)
    with pytest.raises(CalibrationError, match=r"axis: the model explains only R\^2 = 0\.\d+"):
        calibrate_dynamics(recording, CONTROL)


def test_without_a_configuration_the_recordings_own_is_used():
    recording = synthetic()
    own = dataclasses.replace(recording, header={"config": RacbotdConfig().model_dump(mode="json")})
    assert calibrate_dynamics(own) == calibrate_dynamics(recording, CONTROL)
    with pytest.raises(CalibrationError, match="header holds no configuration"):
        calibrate_dynamics(recording)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"torque_source": "current"}, "unknown torque_source 'current'"),
        ({"speed_source": "camera"}, "unknown speed_source 'camera'"),
        ({"cutoff_hz": 300.0}, "cutoff_hz 300 is too high for a 1000 Hz tick"),
        ({"cutoff_hz": 0.0}, "cutoff_hz must be positive"),
    ],
)
def test_bad_options_are_refused(options, message):
    with pytest.raises(CalibrationError, match=message):
        calibrate_dynamics(synthetic(), CONTROL, **options)


def test_missing_columns_are_named():
    recording = synthetic()
    ticks = {k: v for k, v in recording.ticks.items() if k not in ("d_left_m", "duty_right")}
    with pytest.raises(CalibrationError, match=r"lacks the tick columns duty_right, d_left_m"):
        calibrate_dynamics(dataclasses.replace(recording, ticks=ticks), CONTROL)


def test_faulted_ticks_and_gaps_are_left_out():
    """A fault (zero PWM, NaN speeds) and a 50 ms hole in the ticks split the run; the fit
    on the rest is as good as without them."""
    recording = synthetic()
    ticks = recording.ticks
    fault = ticks["fault"].copy()
    fault[5000:5100] = True
    speed = ticks["wheel_speed_left_mps"].copy()
    speed[5000:5100] = np.nan
    duty = ticks["duty_left"].copy()
    duty[5000:5100] = 0.0  # the fault's PWM; not what moved the robot meanwhile
    time_s = ticks["time_s"].copy()
    time_s[16000:] += 0.05
    broken = with_ticks(
        recording, fault=fault, wheel_speed_left_mps=speed, duty_left=duty, time_s=time_s
    )
    errors = relative_errors(calibrate_dynamics(broken, CONTROL), Body())
    assert all(abs(e) < 0.01 for e in errors.values()), errors


# --- the manoeuvres -------------------------------------------------------------------------
def test_excitation_program_drives_a_line_then_turns_on_the_spot():
    start = Pose(0.3, -0.2, 2.5)
    moves = excitation_program(start, line_length_m=0.8, first_seq=7, stamp_s=1.5)
    assert all(isinstance(m, protocol.SetPoint) for m in moves)
    assert [m.seq for m in moves] == list(range(7, 7 + len(moves)))
    assert all(m.stamp_s == 1.5 for m in moves)
    far = (0.3 + 0.8 * math.cos(2.5), -0.2 + 0.8 * math.sin(2.5))
    lines, turns = moves[:4], moves[4:]
    for i, m in enumerate(lines):
        want = far if i % 2 == 0 else (0.3, -0.2)
        assert (m.x_m, m.y_m) == pytest.approx(want)
        assert m.heading_rad == pytest.approx(2.5)  # the way back is driven backwards
    assert len(turns) == len(DEFAULT_TURNS_RAD)
    heading = 2.5
    for m, turn in zip(turns, DEFAULT_TURNS_RAD, strict=True):
        assert (m.x_m, m.y_m) == (0.3, -0.2)
        heading += turn
        assert math.remainder(m.heading_rad - heading, math.tau) == pytest.approx(0.0, abs=1e-12)
    assert turns[-1].heading_rad == pytest.approx(2.5)  # ends as it started


def test_excitation_program_takes_a_plain_tuple_and_starts_at_the_origin_by_default():
    assert excitation_program() == excitation_program((0.0, 0.0, 0.0))
    assert excitation_program((0.3, -0.2, 2.5)) == excitation_program(Pose(0.3, -0.2, 2.5))
    first = excitation_program()[0]
    assert (first.x_m, first.y_m, first.heading_rad) == (1.0, 0.0, 0.0)


def test_excitation_program_rejects_a_line_of_no_length():
    with pytest.raises(CalibrationError, match="line_length_m must be positive"):
        excitation_program(Pose(0.0, 0.0, 0.0), line_length_m=0.0)


# --- closed loop: the daemon on the motor plant -----------------------------------------------
MASS_FACTOR = 1.3
INERTIA_FACTOR = 0.7
LINE_MOVE_S = 4.0
"""Time given to each move along the line before the next is sent: about 2.3 s of planned
approach and the hold's settling (racbotctl sends the next move once the robot rests at the
target instead)."""
TURN_MOVE_S = 3.0
"""Time given to each in-place turn: about 1 s of turning and the hold."""
FIRST_MOVE_S = 0.1
LINE_MOVES = 4
"""excitation_program's default: twice there and back."""


@dataclasses.dataclass(frozen=True)
class ClosedLoopRun:
    recording: Recording
    mass_kg: float  # the plant's effective mass and inertia: what the model stands for
    inertia_kgm2: float
    viscous_linear_n_per_mps: float
    viscous_angular_nm_per_radps: float
    true_v_mps: np.ndarray  # the plant's twist at each tick
    true_w_radps: np.ndarray


@functools.cache
def closed_loop_run(seed: int) -> ClosedLoopRun:
    """The excitation program driven by the daemon's cores in lock-step on the motor plant
    with the default camera, the robot MASS_FACTOR x heavier and INERTIA_FACTOR x as inert
    as configured; each move sent at a fixed time."""
    config = RacbotdConfig()
    plant = plant_config_from_control(
        config.control, mass_factor=MASS_FACTOR, inertia_factor=INERTIA_FACTOR
    )
    start = Pose(0.0, 0.0, 0.0)
    script: list[tuple[float, protocol.Command]] = []
    t = FIRST_MOVE_S
    for i, move in enumerate(excitation_program(start)):
        script.append((t, move.model_copy(update={"stamp_s": t})))
        t += LINE_MOVE_S if i < LINE_MOVES else TURN_MOVE_S
    trace = run_lockstep(t, seed, script=script, start=start, plant=plant, camera=CameraSettings())
    return ClosedLoopRun(
        trace.recording,
        effective_mass_kg(plant),
        effective_inertia_kgm2(plant),
        plant.body.viscous_linear_n_per_mps,
        plant.body.viscous_angular_nm_per_radps,
        trace.v_mps,
        trace.w_radps,
    )


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_closed_loop_heavy_light_robot_is_recovered_within_five_percent(seed):
    run = closed_loop_run(seed)
    assert run.recording.commands and all(c.result == "ack" for c in run.recording.commands)
    result = calibrate_dynamics(run.recording)  # the recording's own configuration
    assert result.mass_kg == pytest.approx(run.mass_kg, rel=0.05)
    assert result.inertia_kgm2 == pytest.approx(run.inertia_kgm2, rel=0.05)
    assert result.viscous_linear_n_per_mps == pytest.approx(run.viscous_linear_n_per_mps, rel=0.05)
    assert result.viscous_angular_nm_per_radps == pytest.approx(
        run.viscous_angular_nm_per_radps, rel=0.05
    )
    # the configured model was off by the factors: the fit moved away from it
    assert abs(result.mass_kg / CONTROL.dynamics.mass_kg - 1.0) > 0.2
    assert abs(result.inertia_kgm2 / CONTROL.dynamics.inertia_kgm2 - 1.0) > 0.2
    assert result.r2_linear > 0.99 and result.r2_angular > 0.99
    assert result.relative_sigma("mass_kg") < 0.01
    assert result.relative_sigma("inertia_kgm2") < 0.01
    assert result.adaptive.time_s == pytest.approx(run.recording.ticks["time_s"][-1])


@pytest.mark.slow
def test_closed_loop_moves_accelerate_far_above_the_measurement_noise():
    """The program's moves excite: the accelerations from the counts (filtered as the fit
    filters them) reach most of the envelope's limits, far above their error against the
    plant's true accelerations (filtered the same way)."""
    run = closed_loop_run(1)
    ticks = run.recording.ticks
    k = CONTROL.kinematic
    sos = butter(4, 10.0, fs=1000.0, output="sos")

    def derivative(x):
        return np.gradient(sosfiltfilt(sos, x), TICK_S)

    p_l, p_r = np.cumsum(ticks["d_left_m"]), np.cumsum(ticks["d_right_m"])
    accel = derivative(derivative(0.5 * (p_l + p_r)))
    alpha = derivative(derivative((p_r - p_l) / CONTROL.geometry.wheelbase_m))
    noise_a = np.sqrt(np.mean((accel - derivative(run.true_v_mps))[500:-500] ** 2))
    noise_alpha = np.sqrt(np.mean((alpha - derivative(run.true_w_radps))[500:-500] ** 2))
    t = ticks["time_s"]
    lines = (t > 0.5) & (t < FIRST_MOVE_S + LINE_MOVES * LINE_MOVE_S)
    turns = t > FIRST_MOVE_S + LINE_MOVES * LINE_MOVE_S + 0.3
    peak_a = np.percentile(np.abs(accel[lines]), 99)
    peak_alpha = np.percentile(np.abs(alpha[turns]), 99)
    assert peak_a > 0.7 * k.max_accel_mps2 and peak_alpha > 0.7 * k.max_angular_accel_radps2
    assert peak_a > 50 * noise_a and peak_alpha > 50 * noise_alpha, (noise_a, noise_alpha)
    result = calibrate_dynamics(run.recording)
    assert result.excited_linear > 2000 and result.excited_angular > 1500
