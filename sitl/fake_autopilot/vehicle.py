"""Truth dynamics of the fake multicopter: a point mass with a velocity controller, drag and wind.

Model (all horizontal quantities are east/north, metres and seconds):

- The autopilot's velocity controller closes the loop on its *estimated* velocity
  (truth + estimator error, passed in), so an estimator error moves the real vehicle.
- Commanded horizontal thrust acceleration = drag feed-forward on the estimated velocity
  + P term (clipped to ``max_accel_h_m_s2``) + integrator (rejects steady wind), all clipped to
  ``g * tan(max_tilt_rad)``. In still air the acceleration is therefore the P term alone.
- Drag acts on air-relative velocity: ``-drag_1_s * (v - wind)``. With no horizontal control
  (``HorizontalKind.LEVEL``) the vehicle therefore drifts downwind until it moves with the air.
- Vertical: first-order tracking of the demanded climb rate, with rate and acceleration limits.
- Roll/pitch follow from the thrust vector (tilt into the wind when hovering); yaw slews
  towards a target at ``max_yaw_rate_rad_s``.
- The ground is flat at ``u_m = 0`` (home height). Touching it while descending stops the
  vehicle.

Everything here is pure: no clock, no IO; ``dt_s`` is passed in.
"""

from __future__ import annotations

import enum
import math
import random
from dataclasses import dataclass, field
from typing import Optional

from .geo import wrap_pi

GRAVITY_M_S2 = 9.80665
LIFTOFF_CLIMB_M_S = 0.3
"""Demanded climb rate above which a vehicle on the ground lifts off (ignores baro noise)."""


@dataclass
class VehicleParams:
    """Limits and gains of the fake quad. Defaults are typical of a 2 kg quad (PX4 MPC_* /
    ArduPilot WPNAV_* orders of magnitude)."""

    max_speed_h_m_s: float = 12.0
    """Horizontal speed limit (PX4 MPC_XY_VEL_MAX is 12 m/s)."""
    max_accel_h_m_s2: float = 4.0
    """Limit of the P-term horizontal acceleration."""
    max_tilt_rad: float = math.radians(35.0)
    """Tilt limit; bounds the total horizontal thrust acceleration to g*tan(tilt)."""
    max_climb_m_s: float = 3.0
    """Climb-rate limit."""
    max_descent_m_s: float = 1.5
    """Descent-rate limit."""
    max_accel_v_m_s2: float = 3.0
    """Vertical acceleration limit."""
    vel_kp_1_s: float = 2.0
    """Horizontal velocity P gain (1/s): time constant 0.5 s."""
    vel_ki_1_s2: float = 0.6
    """Horizontal velocity I gain (1/s^2): rejects steady wind over a few seconds."""
    vel_tau_v_s: float = 0.4
    """Vertical velocity time constant."""
    drag_1_s: float = 0.3
    """Linear drag coefficient (1/s): 10 m/s of wind pushes with 3 m/s^2."""
    max_yaw_rate_rad_s: float = math.radians(90.0)
    """Yaw slew-rate limit."""
    tilt_tau_s: float = 0.15
    """Time constant of the thrust direction (the attitude loop): a multicopter tilts its
    thrust vector in a tenth of a second or two, not instantly. Without it a stepped velocity
    setpoint steps the attitude, which no real vehicle (or camera) does. 0 = instant."""


class HorizontalKind(enum.Enum):
    """What the horizontal controller is asked to do."""

    VELOCITY = "velocity"
    """Track a ground velocity (in the estimated frame)."""
    ACCEL = "accel"
    """Apply an acceleration on top of holding the current estimated velocity."""
    LEVEL = "level"
    """No horizontal control: level attitude, drifts with the wind (no position estimate)."""


@dataclass
class Demand:
    """One physics step's demand from the flight mode logic."""

    kind: HorizontalKind = HorizontalKind.VELOCITY
    """Horizontal control kind."""
    ve_m_s: float = 0.0
    """Demanded east ground velocity (VELOCITY) or east acceleration in m/s^2 (ACCEL)."""
    vn_m_s: float = 0.0
    """Demanded north ground velocity (VELOCITY) or north acceleration in m/s^2 (ACCEL)."""
    vu_m_s: float = 0.0
    """Demanded climb rate (positive up)."""
    yaw_rad: Optional[float] = None
    """Yaw target (0 = north, clockwise); None keeps the current yaw unless ``yaw_rate_rad_s``."""
    yaw_rate_rad_s: Optional[float] = None
    """Yaw rate demand, used when ``yaw_rad`` is None."""
    motors_on: bool = True
    """False when disarmed: no thrust at all."""


@dataclass
class VehicleState:
    """True state of the vehicle (the ground truth)."""

    e_m: float = 0.0
    n_m: float = 0.0
    u_m: float = 0.0
    """Height above home ground (positive up)."""
    ve_m_s: float = 0.0
    vn_m_s: float = 0.0
    vu_m_s: float = 0.0
    ae_m_s2: float = 0.0
    """Last step's east acceleration (for the estimator's IMU model)."""
    an_m_s2: float = 0.0
    au_m_s2: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    roll_rate_rad_s: float = 0.0
    pitch_rate_rad_s: float = 0.0
    yaw_rate_rad_s: float = 0.0
    on_ground: bool = True
    """True while resting on the ground."""
    thrust_e_m_s2: float = 0.0
    """Last horizontal thrust acceleration, east (what tilts the vehicle)."""
    thrust_n_m_s2: float = 0.0


@dataclass
class WindParams:
    """Constant wind plus first-order Gauss-Markov gusts on each horizontal axis."""

    e_m_s: float = 0.0
    """Constant wind towards the east (the air moves east)."""
    n_m_s: float = 0.0
    """Constant wind towards the north."""
    gust_std_m_s: float = 0.0
    """Standard deviation of the gust on each axis."""
    gust_tau_s: float = 3.0
    """Gust correlation time."""


class WindModel:
    """Wind at the vehicle: ``constant + gust``, gusts from a seeded RNG (reproducible)."""

    def __init__(self, params: WindParams, rng: random.Random) -> None:
        self.params = params
        self._rng = rng
        self.gust_e_m_s = 0.0
        self.gust_n_m_s = 0.0

    def step(self, dt_s: float) -> tuple[float, float]:
        """Advance gusts by ``dt_s``; returns the wind (east, north) in m/s."""
        p = self.params
        if p.gust_std_m_s > 0.0 and p.gust_tau_s > 0.0:
            a = math.exp(-dt_s / p.gust_tau_s)
            s = p.gust_std_m_s * math.sqrt(1.0 - a * a)
            self.gust_e_m_s = a * self.gust_e_m_s + s * self._rng.gauss(0.0, 1.0)
            self.gust_n_m_s = a * self.gust_n_m_s + s * self._rng.gauss(0.0, 1.0)
        else:
            self.gust_e_m_s = self.gust_n_m_s = 0.0
        return p.e_m_s + self.gust_e_m_s, p.n_m_s + self.gust_n_m_s


def _clip_norm(x: float, y: float, limit: float) -> tuple[float, float, bool]:
    """Scale (x, y) down to at most ``limit`` in norm; third value tells whether it clipped."""
    n = math.hypot(x, y)
    if n > limit > 0.0:
        k = limit / n
        return x * k, y * k, True
    return x, y, False


@dataclass
class Multicopter:
    """The truth vehicle with its velocity controller state."""

    params: VehicleParams = field(default_factory=VehicleParams)
    state: VehicleState = field(default_factory=VehicleState)
    integ_e_m_s2: float = 0.0
    """Velocity-controller integrator, east (m/s^2)."""
    integ_n_m_s2: float = 0.0

    def step(
        self,
        dt_s: float,
        demand: Demand,
        wind_e_m_s: float,
        wind_n_m_s: float,
        vel_err_e_m_s: float = 0.0,
        vel_err_n_m_s: float = 0.0,
    ) -> VehicleState:
        """Advance the truth by ``dt_s``.

        ``vel_err_*`` is the estimator's velocity error (estimate - truth): the controller
        sees ``truth + error``.
        """
        p = self.params
        s = self.state
        g = GRAVITY_M_S2
        max_thrust_h = g * math.tan(p.max_tilt_rad)
        prev_roll, prev_pitch, prev_yaw = s.roll_rad, s.pitch_rad, s.yaw_rad

        # --- horizontal thrust from the controller --------------------------------------
        th_e = th_n = 0.0
        if demand.motors_on and not s.on_ground:
            if demand.kind is HorizontalKind.LEVEL:
                self.integ_e_m_s2 = self.integ_n_m_s2 = 0.0
            else:
                est_ve = s.ve_m_s + vel_err_e_m_s
                est_vn = s.vn_m_s + vel_err_n_m_s
                if demand.kind is HorizontalKind.VELOCITY:
                    vd_e, vd_n, _ = _clip_norm(demand.ve_m_s, demand.vn_m_s, p.max_speed_h_m_s)
                    err_e, err_n = vd_e - est_ve, vd_n - est_vn
                    pe, pn, p_clipped = _clip_norm(p.vel_kp_1_s * err_e, p.vel_kp_1_s * err_n, p.max_accel_h_m_s2)
                else:  # ACCEL: hold the current estimated velocity plus the demanded accel
                    pe, pn, _ = _clip_norm(demand.ve_m_s, demand.vn_m_s, p.max_accel_h_m_s2)
                    err_e = err_n = 0.0
                    p_clipped = False
                # Feed-forward cancels the still-air drag of the (estimated) current velocity,
                # so in still air the acceleration is the P term alone (<= max_accel_h_m_s2).
                ff_e, ff_n = p.drag_1_s * est_ve, p.drag_1_s * est_vn
                th_e = ff_e + pe + self.integ_e_m_s2
                th_n = ff_n + pn + self.integ_n_m_s2
                th_e, th_n, saturated = _clip_norm(th_e, th_n, max_thrust_h)
                if not saturated and not p_clipped:  # conditional integration (anti-windup)
                    self.integ_e_m_s2 += p.vel_ki_1_s2 * err_e * dt_s
                    self.integ_n_m_s2 += p.vel_ki_1_s2 * err_n * dt_s
                    self.integ_e_m_s2, self.integ_n_m_s2, _ = _clip_norm(
                        self.integ_e_m_s2, self.integ_n_m_s2, max_thrust_h
                    )

        # The attitude loop tilts the thrust vector towards the demand with a lag.
        if p.tilt_tau_s > 0.0 and dt_s > 0.0 and demand.motors_on and not s.on_ground:
            k = 1.0 - math.exp(-dt_s / p.tilt_tau_s)
            th_e = s.thrust_e_m_s2 + k * (th_e - s.thrust_e_m_s2)
            th_n = s.thrust_n_m_s2 + k * (th_n - s.thrust_n_m_s2)

        # --- vertical ------------------------------------------------------------------
        if demand.motors_on:
            vu_d = min(max(demand.vu_m_s, -p.max_descent_m_s), p.max_climb_m_s)
            au = (vu_d - s.vu_m_s) / p.vel_tau_v_s
            au = min(max(au, -p.max_accel_v_m_s2), p.max_accel_v_m_s2)
        else:
            vu_d = -1e9
            au = -g - p.drag_1_s * s.vu_m_s  # free fall with drag

        # --- integrate ------------------------------------------------------------------
        if s.on_ground:
            if demand.motors_on and vu_d > LIFTOFF_CLIMB_M_S:
                s.on_ground = False  # lift-off
            else:
                s.ve_m_s = s.vn_m_s = s.vu_m_s = 0.0
                s.ae_m_s2 = s.an_m_s2 = s.au_m_s2 = 0.0
                s.u_m = 0.0
                self.integ_e_m_s2 = self.integ_n_m_s2 = 0.0
        if not s.on_ground:
            ae = th_e - p.drag_1_s * (s.ve_m_s - wind_e_m_s)
            an = th_n - p.drag_1_s * (s.vn_m_s - wind_n_m_s)
            s.ve_m_s += ae * dt_s
            s.vn_m_s += an * dt_s
            s.vu_m_s += au * dt_s
            s.e_m += s.ve_m_s * dt_s
            s.n_m += s.vn_m_s * dt_s
            s.u_m += s.vu_m_s * dt_s
            s.ae_m_s2, s.an_m_s2, s.au_m_s2 = ae, an, au
            if s.u_m <= 0.0 and s.vu_m_s <= 0.0:  # touch-down
                s.u_m = 0.0
                s.ve_m_s = s.vn_m_s = s.vu_m_s = 0.0
                s.on_ground = True
                self.integ_e_m_s2 = self.integ_n_m_s2 = 0.0
        s.thrust_e_m_s2, s.thrust_n_m_s2 = th_e, th_n

        # --- attitude -------------------------------------------------------------------
        if demand.yaw_rad is not None:
            dyaw = wrap_pi(demand.yaw_rad - s.yaw_rad)
            lim = p.max_yaw_rate_rad_s * dt_s
            s.yaw_rad = wrap_pi(s.yaw_rad + min(max(dyaw, -lim), lim))
        elif demand.yaw_rate_rad_s is not None and not s.on_ground:
            rate = min(max(demand.yaw_rate_rad_s, -p.max_yaw_rate_rad_s), p.max_yaw_rate_rad_s)
            s.yaw_rad = wrap_pi(s.yaw_rad + rate * dt_s)
        if s.on_ground or not demand.motors_on:
            s.roll_rad = s.pitch_rad = 0.0
        else:
            cy, sy = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
            a_fwd = th_n * cy + th_e * sy
            a_right = -th_n * sy + th_e * cy
            vert = max(g + s.au_m_s2, 1.0)
            s.pitch_rad = -math.atan2(a_fwd, vert)
            s.roll_rad = math.atan2(a_right * math.cos(s.pitch_rad), vert)
        if dt_s > 0.0:
            s.roll_rate_rad_s = (s.roll_rad - prev_roll) / dt_s
            s.pitch_rate_rad_s = (s.pitch_rad - prev_pitch) / dt_s
            s.yaw_rate_rad_s = wrap_pi(s.yaw_rad - prev_yaw) / dt_s
        return s


def velocity_towards(
    from_e_m: float,
    from_n_m: float,
    to_e_m: float,
    to_n_m: float,
    speed_limit_m_s: float,
    decel_m_s2: float = 2.0,
    kp_1_s: float = 1.0,
) -> tuple[float, float]:
    """Horizontal velocity (east, north) to fly from one point to another and stop there.

    Speed is the least of the limit, ``kp * distance`` (exponential final approach) and
    ``sqrt(2 * decel * distance)`` (the speed from which one can still brake in time).
    """
    de, dn = to_e_m - from_e_m, to_n_m - from_n_m
    d = math.hypot(de, dn)
    if d < 1e-6:
        return 0.0, 0.0
    v = min(speed_limit_m_s, kp_1_s * d, math.sqrt(2.0 * decel_m_s2 * d))
    return v * de / d, v * dn / d


def climb_towards(
    from_u_m: float, to_u_m: float, max_climb_m_s: float, max_descent_m_s: float, kp_1_s: float = 1.0
) -> float:
    """Climb rate (positive up) to reach a height, clipped to the climb/descent limits."""
    return min(max(kp_1_s * (to_u_m - from_u_m), -max_descent_m_s), max_climb_m_s)
