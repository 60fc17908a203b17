"""The full plant: a differential-drive robot on a plane, two DC motors, encoders.

Model (left wheel at y = +b/2, right at -b/2; u = wheel rim speed r*omega_wheel; every pair
left first; full derivation and parameter sources in SIMULATOR.md)::

    motor i:   L di/dt = d V_s - k_e N u/r - R i        (bridge enabled, |i| <= I_lim)
               i -> 0 (or diode clamp when |k_e N u/r| > V_s)   (bridge disabled: coast)
    wheel i:   mu_w du/dt = F_drive - F_i,   mu_w = (J_wheel + N^2 J_rotor) / r^2
               F_drive = (eta N k_t i - N tau_c sgn_eps(u)) / r
    body:      m dv/dt = F_l + F_r + G_v,   I dw/dt = (b/2)(F_r - F_l) + G_w
               G_v = -c_v v + castor_x + external_x,  G_w = -c_w w + x_c castor_y + moments
    contact i: no lateral slip (always); longitudinally either STICK (u = v -/+ w b/2, the
               contact force F_i is what the constraint needs) or SLIP (|F_i| = mu_i N_i,
               opposing the slip velocity) when a traction limit is active.
    pose:      dx/dt = v cos h, dy/dt = v sin h, dh/dt = w; wheel angle dphi/dt = u / r

Integrator: fixed sub-step (default 0.25 ms, 4 kHz); the current is advanced EXACTLY
(exponential, back-EMF held over the sub-step: L/R = 33 us << sub-step, so an explicit
step would be unstable and the exact one is the stable choice); the mechanics by
semi-implicit Euler (velocities first, then positions with the new velocities, midpoint
heading). Coulomb terms use sgn_eps(v) = v / sqrt(v^2 + eps^2) so the step stays stable and
the robot can stop. The stick/slip mode of each wheel follows Karnopp: stick while the
needed force is within the limit, slip otherwise, re-stick when the slip velocity changes
sign. The duty and the bridge-enable flags are held over one :meth:`Plant.advance` call
(zero-order hold; the average of the 20 kHz PWM, see SIMULATOR.md).

Hot path: plain floats in ``__slots__`` attributes, no allocation per sub-step; the
no-disturbance case (both wheels rolling) solves a 2x2 system with a precomputed inverse.

Contacts with other robots and the walls (:mod:`sim.field`) act between two
:meth:`Plant.advance` calls, through :meth:`Plant.apply_contact` (a shove and an impulse);
without a contact nothing changes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

from sim.disturbances import BlockWheel, CableForce, Disturbance, ExternalForce, WheelSlip
from sim.plant_config import PlantConfig

__all__ = ["Plant", "PlantState"]

_sqrt = math.sqrt
_cos = math.cos
_sin = math.sin
_exp = math.exp
_copysign = math.copysign
_TAU = math.tau


class PlantState(NamedTuple):
    """Ground truth at ``time_s``: pose, twist, wheels, motor currents, contact modes."""

    time_s: float
    x_m: float
    y_m: float
    h_rad: float  # wrapped to (-pi, pi]
    v_mps: float
    w_radps: float
    wheel_angle_left_rad: float
    wheel_angle_right_rad: float
    wheel_rim_speed_left_mps: float
    wheel_rim_speed_right_mps: float
    current_left_a: float
    current_right_a: float
    slipping_left: bool
    slipping_right: bool
    blocked_left: bool
    blocked_right: bool
    h_unwrapped_rad: float


def _wrap(angle: float) -> float:
    a = math.remainder(angle, _TAU)
    return math.pi if a == -math.pi else a


class Plant:
    """The simulated robot's physics; mutable, deterministic, no I/O.

    Args:
        config: the true robot's parameters.
        schedule: disturbances (:mod:`sim.disturbances`), any order.
        x_m, y_m, h_rad: start pose (at rest).
        encoder_power_up: counter value (left, right) the encoders show at t = 0.
    """

    __slots__ = (
        "_A",
        "_B",
        "_alpha",
        "_alpha_h",
        "_b",
        "_blk_l",
        "_blk_r",
        "_cables",
        "_castor_f",
        "_ci",
        "_counts_per_rad",
        "_cv",
        "_cw",
        "_eps",
        "_eps2",
        "_forces",
        "_fric_l",
        "_fric_r",
        "_h",
        "_hb",
        "_i_l",
        "_i_lim",
        "_i_mass",
        "_i_r",
        "_inv_r_l",
        "_inv_r_r",
        "_ke_l",
        "_ke_r",
        "_kinv",
        "_kt_l",
        "_kt_r",
        "_m",
        "_mask",
        "_mu",
        "_mu_l",
        "_mu_r",
        "_normal",
        "_ntc_l",
        "_ntc_r",
        "_off_l",
        "_off_r",
        "_phi_l",
        "_phi_r",
        "_r_ohm",
        "_schedule",
        "_sdir_l",
        "_sdir_r",
        "_slip_l",
        "_slip_r",
        "_substep",
        "_t",
        "_tau_e",
        "_th",
        "_traction",
        "_u_l",
        "_u_r",
        "_v",
        "_vs",
        "_w",
        "_x",
        "_xc",
        "_y",
        "config",
    )

    def __init__(
        self,
        config: PlantConfig | None = None,
        schedule: Sequence[Disturbance] = (),
        x_m: float = 0.0,
        y_m: float = 0.0,
        h_rad: float = 0.0,
        encoder_power_up: tuple[int, int] = (0, 0),
    ) -> None:
        c = config if config is not None else PlantConfig()
        self.config = c
        mo, dr, bo, co = c.motor, c.drivetrain, c.body, c.contact
        n = dr.gear_ratio
        r_l, r_r = dr.radius_left_m, dr.radius_right_m
        self._inv_r_l, self._inv_r_r = 1.0 / r_l, 1.0 / r_r
        self._b = bo.wheelbase_m
        self._hb = 0.5 * bo.wheelbase_m
        self._m = bo.mass_kg
        self._i_mass = bo.inertia_kgm2
        self._cv = bo.viscous_linear_n_per_mps
        self._cw = bo.viscous_angular_nm_per_radps
        self._xc = bo.castor_offset_m
        self._castor_f = bo.castor_drag_n
        self._r_ohm = mo.resistance_ohm
        self._tau_e = mo.inductance_h / mo.resistance_ohm
        self._vs = mo.supply_voltage_v
        self._i_lim = mo.current_limit_a
        # Per wheel (a wheel's own radius): back-EMF per rim speed [V/(m/s)], force per
        # ampere [N/A], the motor's Coulomb friction at the rim [N], drivetrain inertia as a
        # mass at the rim [kg].
        kt, j = mo.torque_constant_nm_per_a, dr.wheel_inertia_kgm2 + n * n * mo.rotor_inertia_kgm2
        self._ke_l, self._ke_r = kt * n / r_l, kt * n / r_r
        self._kt_l, self._kt_r = (
            dr.gear_efficiency * n * kt / r_l,
            dr.gear_efficiency * n * kt / r_r,
        )
        self._ntc_l, self._ntc_r = (
            n * mo.coulomb_friction_nm / r_l,
            n * mo.coulomb_friction_nm / r_r,
        )
        self._mu_l, self._mu_r = j / (r_l * r_l), j / (r_r * r_r)
        self._eps = c.integrator.coulomb_smoothing_mps
        self._eps2 = self._eps**2
        self._substep = c.integrator.substep_s
        self._mu = co.friction_coefficient
        self._traction = co.traction_limited
        self._normal = 0.5 * bo.mass_kg * co.gravity_mps2 * (1.0 - co.castor_load_fraction)
        # Contact-acceleration form of the body: [F_l, F_r] = [[A, B], [B, A]] a - g.
        b2 = bo.wheelbase_m**2
        self._A = 0.25 * bo.mass_kg + bo.inertia_kgm2 / b2
        self._B = 0.25 * bo.mass_kg - bo.inertia_kgm2 / b2
        ap_l, ap_r = self._A + self._mu_l, self._A + self._mu_r
        det = ap_l * ap_r - self._B * self._B
        # inverse of [[A+mu_l, B], [B, A+mu_r]]: (k_ll, k_lr, k_rr)
        self._kinv = (ap_r / det, -self._B / det, ap_l / det)
        self._counts_per_rad = c.encoder.counts_per_motor_rev * n / _TAU  # per WHEEL rad
        self._mask = (1 << c.encoder.counter_bits) - 1
        self._off_l, self._off_r = encoder_power_up
        self._schedule = tuple(schedule)
        self._alpha_h = -1.0
        self._alpha = 0.0
        self._t = 0.0
        self._x, self._y, self._th = x_m, y_m, h_rad
        self._v = self._w = self._u_l = self._u_r = 0.0
        self._phi_l = self._phi_r = 0.0
        self._i_l = self._i_r = 0.0
        self._slip_l = self._slip_r = False
        self._sdir_l = self._sdir_r = 0.0
        self._blk_l = self._blk_r = False
        self._fric_l = self._fric_r = 0.0  # active traction limit [N]; 0 = unlimited
        self._forces: tuple[ExternalForce, ...] = ()
        self._cables: tuple[CableForce, ...] = ()

    # --- ground truth ------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Simulated time [s]."""
        return self._t

    @property
    def state(self) -> PlantState:
        """Ground truth as an immutable value."""
        return PlantState(
            self._t,
            self._x,
            self._y,
            _wrap(self._th),
            self._v,
            self._w,
            self._phi_l,
            self._phi_r,
            self._u_l,
            self._u_r,
            self._i_l,
            self._i_r,
            self._slip_l,
            self._slip_r,
            self._blk_l,
            self._blk_r,
            self._th,
        )

    def encoder_positions(self) -> tuple[int, int]:
        """Unbounded quadrature positions (left, right) [counts], power-up value included:
        floor(motor angle / count angle), as a counter that never wraps."""
        k = self._counts_per_rad
        return (
            math.floor(self._phi_l * k) + self._off_l,
            math.floor(self._phi_r * k) + self._off_r,
        )

    def encoder_counts(self) -> tuple[int, int]:
        """The wrapping unsigned counter values (left, right) (counter_bits wide)."""
        p_l, p_r = self.encoder_positions()
        return p_l & self._mask, p_r & self._mask

    def set_twist(self, v_mps: float, w_radps: float) -> None:
        """Teleport the velocities (tests: start coasting/rotating); wheels roll with them."""
        self._v, self._w = v_mps, w_radps
        self._u_l = v_mps - self._hb * w_radps
        self._u_r = v_mps + self._hb * w_radps
        self._slip_l = self._slip_r = False

    def twist(self) -> tuple[float, float]:
        """(v [m/s], w [rad/s]) without building a full state."""
        return self._v, self._w

    def apply_contact(self, dx_m: float, dy_m: float, dvx_mps: float, dvy_mps: float) -> None:
        """A contact's correction between two :meth:`advance` calls (:mod:`sim.field`).

        The body is shoved by (``dx_m``, ``dy_m``) in the world frame without its wheels
        turning (they skid: the encoders do not see a shove), and the world-frame velocity
        change (``dvx_mps``, ``dvy_mps``) of the contact's impulse is taken along the heading
        only: the wheels cannot roll sideways and their skid absorbs the lateral part (the
        non-holonomic plant has no lateral velocity). Both wheels then roll with the new
        speed (a held wheel stays at 0); the yaw rate and the motor currents are kept (a
        contact through the disc's centre has no moment; the inductance holds the current).
        """
        self._x += dx_m
        self._y += dy_m
        if dvx_mps or dvy_mps:
            th = self._th
            v = self._v + dvx_mps * _cos(th) + dvy_mps * _sin(th)
            hw = self._hb * self._w
            self._v = v
            self._u_l = 0.0 if self._blk_l else v - hw
            self._u_r = 0.0 if self._blk_r else v + hw
            self._slip_l = self._slip_r = False

    def kinetic_energy_j(self) -> float:
        """Body + wheel/rotor kinetic energy [J] (magnetic energy of L i^2/2 included)."""
        lm = 0.5 * self._tau_e * self._r_ohm
        return (
            0.5 * self._m * self._v**2
            + 0.5 * self._i_mass * self._w**2
            + 0.5 * (self._mu_l * self._u_l**2 + self._mu_r * self._u_r**2)
            + lm * (self._i_l**2 + self._i_r**2)
        )

    # --- dynamics ------------------------------------------------------------------------------
    def _apply_schedule(self) -> None:
        """Sample the schedule at the current time (start of an advance call)."""
        t = self._t
        blk_l = blk_r = False
        slip_l = slip_r = 1.0 if self._traction else -1.0  # -1: unlimited
        forces: list[ExternalForce] = []
        cables: list[CableForce] = []
        for d in self._schedule:
            if not d.start_s <= t < d.end_s:
                continue
            if isinstance(d, BlockWheel):
                if d.wheel == "left":
                    blk_l = True
                else:
                    blk_r = True
            elif isinstance(d, WheelSlip):
                if d.wheel == "left":
                    slip_l = abs(slip_l) * d.factor
                else:
                    slip_r = abs(slip_r) * d.factor
            elif isinstance(d, ExternalForce):
                forces.append(d)
            elif isinstance(d, CableForce):
                cables.append(d)
        self._forces = tuple(forces)
        self._cables = tuple(cables)
        lim = self._mu * self._normal
        self._fric_l = slip_l * lim if slip_l >= 0.0 else 0.0
        self._fric_r = slip_r * lim if slip_r >= 0.0 else 0.0
        if self._fric_l == 0.0 and slip_l >= 0.0:
            self._fric_l = 1e-12  # "ice": limited to (almost) nothing, still a limit
        if self._fric_r == 0.0 and slip_r >= 0.0:
            self._fric_r = 1e-12
        if blk_l and not self._blk_l:
            self._block_impulse(left=True)
        if blk_r and not self._blk_r:
            self._block_impulse(left=False)
        self._blk_l, self._blk_r = blk_l, blk_r
        if blk_l and blk_r:
            self._v = self._w = 0.0
        if not self._fric_l:
            self._slip_l = False
        if not self._fric_r:
            self._slip_r = False

    def _block_impulse(self, left: bool) -> None:
        """The wheel is grabbed: its rim stops, and (sticking) the contact point stops; an
        impulse at that contact removes the contact's velocity from the body."""
        hb, m, inertia = self._hb, self._m, self._i_mass
        arm = -hb if left else hb  # contact at y = +-b/2: vc = v + arm * w
        vc = self._v + arm * self._w
        p = -vc / (1.0 / m + hb * hb / inertia)
        self._v += p / m
        self._w += arm * p / inertia
        if left:
            self._u_l, self._slip_l = 0.0, False
            self._u_r = self._v + hb * self._w if not self._slip_r else self._u_r
        else:
            self._u_r, self._slip_r = 0.0, False
            self._u_l = self._v - hb * self._w if not self._slip_l else self._u_l

    def _external(self) -> tuple[float, float]:
        """(G_v, G_w) contributions of external forces and cables at the current pose."""
        gv = gw = 0.0
        c, s = _cos(self._th), _sin(self._th)
        for f in self._forces:
            fx, fy = f.fx_n, f.fy_n
            if f.frame == "world":
                fx, fy = c * fx + s * fy, -s * fx + c * fy
            px, py = f.point_robot_m
            gv += fx
            gw += px * fy - py * fx
        for cb in self._cables:
            px, py = cb.attach_robot_m
            ax = self._x + c * px - s * py
            ay = self._y + s * px + c * py
            dx, dy = cb.anchor_x_m - ax, cb.anchor_y_m - ay
            dist = math.hypot(dx, dy)
            if dist <= cb.slack_length_m or dist == 0.0:
                continue
            k = cb.tension_n / dist
            fx, fy = k * (c * dx + s * dy), k * (-s * dx + c * dy)
            gv += fx
            gw += px * fy - py * fx
        return gv, gw

    def advance(
        self,
        dt_s: float,
        duty_left: float,
        duty_right: float,
        enabled_left: bool = True,
        enabled_right: bool = True,
    ) -> None:
        """Integrate ``dt_s`` with the bridge inputs held (duty in [-1, 1]; disabled = coast).

        Positive duty drives that wheel forward. Sub-steps: ceil(dt / substep) equal steps.
        """
        if not dt_s > 0.0:
            return
        self._apply_schedule()
        # At least one sub-step: an interval split at a watchdog trip can leave a remainder
        # of a few ulps, for which ceil(dt / substep - 1e-9) would be 0.
        n = max(math.ceil(dt_s / self._substep - 1e-9), 1)
        h = dt_s / n
        if h != self._alpha_h:
            self._alpha_h = h
            self._alpha = _exp(-h / self._tau_e)
        simple = not (self._fric_l or self._fric_r or self._blk_l or self._blk_r) and not (
            self._slip_l or self._slip_r
        )
        has_ext = bool(self._forces or self._cables)
        ext_v = ext_w = 0.0
        vs = self._vs
        vl = duty_left * vs
        vr = duty_right * vs
        if simple and not has_ext:
            self._run_rolling(n, h, vl, vr, enabled_left, enabled_right)
        else:
            for _ in range(n):
                if has_ext:
                    ext_v, ext_w = self._external()
                if simple:
                    self._substep_rolling(h, vl, vr, enabled_left, enabled_right, ext_v, ext_w)
                else:
                    self._substep_general(h, vl, vr, enabled_left, enabled_right, ext_v, ext_w)
        self._t += dt_s

    def _run_rolling(self, n: int, h: float, vl: float, vr: float, en_l: bool, en_r: bool) -> None:
        """``n`` sub-steps of :meth:`_substep_rolling` without external loads, state in locals.

        The same arithmetic as ``_currents`` + ``_body_forces`` + ``_substep_rolling`` (a
        test checks both paths agree bit for bit); inlined because this is the hot path.
        """
        a = self._alpha
        r_ohm, vs, lim = self._r_ohm, self._vs, self._i_lim
        ke_l, ke_r, kt_l, kt_r = self._ke_l, self._ke_r, self._kt_l, self._kt_r
        eps2, ntc_l, ntc_r = self._eps2, self._ntc_l, self._ntc_r
        xc, fc, cv, cw, b, hb = self._xc, self._castor_f, self._cv, self._cw, self._b, self._hb
        k_ll, k_lr, k_rr = self._kinv
        hr_l, hr_r = h * self._inv_r_l, h * self._inv_r_r
        hh = 0.5 * h
        x, y, th, v, w = self._x, self._y, self._th, self._v, self._w
        u_l, u_r, i_l, i_r = self._u_l, self._u_r, self._i_l, self._i_r
        phi_l, phi_r = self._phi_l, self._phi_r
        for _ in range(n):
            e = ke_l * u_l
            if en_l:
                target = (vl - e) / r_ohm
            elif e > vs or e < -vs:
                target = (_copysign(vs, e) - e) / r_ohm
            else:
                target = 0.0
            i = target + (i_l - target) * a
            i_l = lim if i > lim else (-lim if i < -lim else i)
            e = ke_r * u_r
            if en_r:
                target = (vr - e) / r_ohm
            elif e > vs or e < -vs:
                target = (_copysign(vs, e) - e) / r_ohm
            else:
                target = 0.0
            i = target + (i_r - target) * a
            i_r = lim if i > lim else (-lim if i < -lim else i)
            fd_l = kt_l * i_l - ntc_l * u_l / _sqrt(u_l * u_l + eps2)
            fd_r = kt_r * i_r - ntc_r * u_r / _sqrt(u_r * u_r + eps2)
            cy = w * xc
            k = fc / _sqrt(v * v + cy * cy + eps2)
            gv = 0.0 - cv * v - k * v
            gw = 0.0 - cw * w - xc * k * cy
            q = gw / b
            rl = fd_l + (0.5 * gv - q)
            rr = fd_r + (0.5 * gv + q)
            a_l = k_ll * rl + k_lr * rr
            a_r = k_lr * rl + k_rr * rr
            v = v + h * 0.5 * (a_l + a_r)
            w = w + h * (a_r - a_l) / b
            u_l, u_r = v - hb * w, v + hb * w
            phi_l += hr_l * u_l
            phi_r += hr_r * u_r
            hm = th + hh * w
            x += h * v * _cos(hm)
            y += h * v * _sin(hm)
            th += h * w
        self._x, self._y, self._th, self._v, self._w = x, y, th, v, w
        self._u_l, self._u_r, self._i_l, self._i_r = u_l, u_r, i_l, i_r
        self._phi_l, self._phi_r = phi_l, phi_r

    def _currents(self, h: float, vl: float, vr: float, en_l: bool, en_r: bool) -> None:
        """Exact exponential current update over h with the back-EMF held."""
        a = self._alpha
        r_ohm, vs, lim = self._r_ohm, self._vs, self._i_lim
        e = self._ke_l * self._u_l
        if en_l:
            target = (vl - e) / r_ohm
        elif e > vs or e < -vs:  # freewheel diodes clamp the terminals to the supply
            target = (_copysign(vs, e) - e) / r_ohm
        else:
            target = 0.0
        i = target + (self._i_l - target) * a
        self._i_l = lim if i > lim else (-lim if i < -lim else i)
        e = self._ke_r * self._u_r
        if en_r:
            target = (vr - e) / r_ohm
        elif e > vs or e < -vs:
            target = (_copysign(vs, e) - e) / r_ohm
        else:
            target = 0.0
        i = target + (self._i_r - target) * a
        self._i_r = lim if i > lim else (-lim if i < -lim else i)

    def _body_forces(self, ext_v: float, ext_w: float) -> tuple[float, float]:
        """(g_l, g_r): body friction, castor and external loads in contact coordinates."""
        v, w, xc, fc = self._v, self._w, self._xc, self._castor_f
        cy = w * xc
        k = fc / _sqrt(v * v + cy * cy + self._eps2)
        gv = ext_v - self._cv * v - k * v
        gw = ext_w - self._cw * w - xc * k * cy
        q = gw / self._b
        return 0.5 * gv - q, 0.5 * gv + q

    def pose(self) -> tuple[float, float, float]:
        """(x [m], y [m], unwrapped heading [rad]) without building a full state."""
        return self._x, self._y, self._th

    def _substep_rolling(
        self, h: float, vl: float, vr: float, en_l: bool, en_r: bool, ext_v: float, ext_w: float
    ) -> None:
        """Both wheels roll without slip: the fast path."""
        self._currents(h, vl, vr, en_l, en_r)
        u_l, u_r, eps2 = self._u_l, self._u_r, self._eps2
        fd_l = self._kt_l * self._i_l - self._ntc_l * u_l / _sqrt(u_l * u_l + eps2)
        fd_r = self._kt_r * self._i_r - self._ntc_r * u_r / _sqrt(u_r * u_r + eps2)
        g_l, g_r = self._body_forces(ext_v, ext_w)
        rl, rr = fd_l + g_l, fd_r + g_r
        k_ll, k_lr, k_rr = self._kinv
        a_l = k_ll * rl + k_lr * rr
        a_r = k_lr * rl + k_rr * rr
        v = self._v + h * 0.5 * (a_l + a_r)
        w = self._w + h * (a_r - a_l) / self._b
        self._v, self._w = v, w
        hb = self._hb
        u_l, u_r = v - hb * w, v + hb * w
        self._u_l, self._u_r = u_l, u_r
        self._phi_l += h * self._inv_r_l * u_l
        self._phi_r += h * self._inv_r_r * u_r
        hm = self._th + 0.5 * h * w
        self._x += h * v * _cos(hm)
        self._y += h * v * _sin(hm)
        self._th += h * w

    def _substep_general(
        self, h: float, vl: float, vr: float, en_l: bool, en_r: bool, ext_v: float, ext_w: float
    ) -> None:
        """Blocked wheels and traction limits: Karnopp stick/slip per wheel."""
        self._currents(h, vl, vr, en_l, en_r)
        eps2, hb = self._eps2, self._hb
        u_l, u_r = self._u_l, self._u_r
        fd_l = self._kt_l * self._i_l - self._ntc_l * u_l / _sqrt(u_l * u_l + eps2)
        fd_r = self._kt_r * self._i_r - self._ntc_r * u_r / _sqrt(u_r * u_r + eps2)
        g_l, g_r = self._body_forces(ext_v, ext_w)
        big_a, big_b, mu_l, mu_r = self._A, self._B, self._mu_l, self._mu_r
        blk_l, blk_r = self._blk_l, self._blk_r
        lim_l, lim_r = self._fric_l, self._fric_r
        slip_l, slip_r = self._slip_l, self._slip_r
        fs_l = _copysign(lim_l, self._sdir_l) if slip_l else 0.0
        fs_r = _copysign(lim_r, self._sdir_r) if slip_r else 0.0
        a_l = a_r = 0.0
        for _ in range(3):
            # Row of each wheel's condition, then Cramer's rule.
            if slip_l:
                c00, c01, q0 = big_a, big_b, fs_l + g_l
            elif blk_l:
                c00, c01, q0 = 1.0, 0.0, 0.0
            else:
                c00, c01, q0 = big_a + mu_l, big_b, fd_l + g_l
            if slip_r:
                c10, c11, q1 = big_b, big_a, fs_r + g_r
            elif blk_r:
                c10, c11, q1 = 0.0, 1.0, 0.0
            else:
                c10, c11, q1 = big_b, big_a + mu_r, fd_r + g_r
            det = c00 * c11 - c01 * c10
            a_l = (q0 * c11 - c01 * q1) / det
            a_r = (c00 * q1 - q0 * c10) / det
            changed = False
            if not slip_l and lim_l:
                f = (big_a * a_l + big_b * a_r - g_l) if blk_l else (fd_l - mu_l * a_l)
                if abs(f) > lim_l:
                    slip_l, self._sdir_l, fs_l, changed = True, f, _copysign(lim_l, f), True
            if not slip_r and lim_r:
                f = (big_b * a_l + big_a * a_r - g_r) if blk_r else (fd_r - mu_r * a_r)
                if abs(f) > lim_r:
                    slip_r, self._sdir_r, fs_r, changed = True, f, _copysign(lim_r, f), True
            if not changed:
                break
        v = self._v + h * 0.5 * (a_l + a_r)
        w = self._w + h * (a_r - a_l) / self._b
        vc_l, vc_r = v - hb * w, v + hb * w
        # Wheels: rolling wheels follow their contact, held ones stay at 0, slipping spin.
        if blk_l:
            u_l = 0.0
        elif slip_l:
            u_l = u_l + h * (fd_l - fs_l) / mu_l
        else:
            u_l = vc_l
        if blk_r:
            u_r = 0.0
        elif slip_r:
            u_r = u_r + h * (fd_r - fs_r) / mu_r
        else:
            u_r = vc_r
        # Re-stick when the slip velocity reverses (Karnopp).
        if slip_l and (u_l - vc_l) * self._sdir_l <= 0.0:
            slip_l = False
            if blk_l:
                p = -vc_l / (1.0 / self._m + hb * hb / self._i_mass)
                v += p / self._m
                w -= hb * p / self._i_mass
            else:
                u_l = vc_l
        if slip_r and (u_r - vc_r) * self._sdir_r <= 0.0:
            slip_r = False
            if blk_r:
                p = -vc_r / (1.0 / self._m + hb * hb / self._i_mass)
                v += p / self._m
                w += hb * p / self._i_mass
            else:
                u_r = vc_r
        if slip_l:
            self._sdir_l = u_l - vc_l if u_l != vc_l else self._sdir_l
        if slip_r:
            self._sdir_r = u_r - vc_r if u_r != vc_r else self._sdir_r
        self._slip_l, self._slip_r = slip_l, slip_r
        self._v, self._w, self._u_l, self._u_r = v, w, u_l, u_r
        self._phi_l += h * u_l * self._inv_r_l
        self._phi_r += h * u_r * self._inv_r_r
        hm = self._th + 0.5 * h * w
        self._x += h * v * _cos(hm)
        self._y += h * v * _sin(hm)
        self._th += h * w
