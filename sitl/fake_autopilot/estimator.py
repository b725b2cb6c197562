"""The fake EKF: what the autopilot believes about its own position and velocity.

The estimate is kept as an *error* relative to the truth (``estimate = truth + error``), which
makes the model exact about what matters and free of lag artefacts:

- Aided (GPS or external nav): a second-order complementary filter pulls the error towards the
  measurement's error (``measurement - truth`` at arrival) with bandwidth ``omega_rad_s``. A
  spoofed GPS is therefore *believed*, and a position controller flying on the estimate moves
  the real vehicle the other way.
- GPS innovation gate: a jump larger than ``gps_gate_sigma`` sigmas is rejected (velocity still
  fused); after ``gps_reset_timeout_s`` of rejection the filter resets onto the GPS (the jump
  then shows in the reported position). PX4 EKF2 and ArduPilot EKF3 both behave this way.
- Unaided (dead-reckoning): the error integrates an IMU accelerometer bias drawn per outage
  (``dr_accel_bias_m_s2``) plus a velocity random walk; ``eph_m`` grows at ``dr_eph_growth_m_s``.
- A change of aiding source resets the estimate onto the new source.
- ``freeze`` models ArduPilot's constant-position mode (position held, velocity zero).
- ``runoff`` (set by the flavour each step) models ArduPilot on an ExtNav source set once the
  vision data stops: unaided, the velocity error grows at a set rate to a set speed along a
  random direction, so a controller holding the estimate runs the vehicle off at that speed.
- Height comes from a "baro": truth plus slow noise, always available.

Pure: time and truth come in as arguments; randomness from the RNG given.
"""

from __future__ import annotations

import enum
import math
import random
from dataclasses import dataclass
from typing import Optional, Sequence

from .gps import GpsSample
from .vehicle import VehicleState


class AidSource(str, enum.Enum):
    """Horizontal aiding source the estimator is using."""

    GPS = "gps"
    EXTNAV = "extnav"
    NONE = "none"


@dataclass
class EstimatorParams:
    """Tuning of the fake EKF."""

    omega_rad_s: float = 1.0
    """Complementary-filter bandwidth (rad/s)."""
    zeta: float = 0.8
    """Complementary-filter damping."""
    gps_vel_gain_1_s: float = 2.0
    """Gain of GPS velocity fusion (1/s)."""
    gps_max_h_acc_m: float = 5.0
    """GPS fixes with a worse horizontal accuracy are not fused (jamming ends aiding here)."""
    gps_gate_sigma: float = 5.0
    """Innovation gate in sigmas (EKF2_GPS_P_GATE / EK3_POS_I_GATE are 5 sigma)."""
    gps_gate_floor_m: float = 0.5
    """Lower bound of the sigma used by the gate (EKF2_GPS_P_NOISE / EK3_POSNE_M_NSE 0.5 m)."""
    gps_reset_timeout_s: float = 7.0
    """Rejected GPS for this long makes the filter reset onto it (PX4 reset_timeout_max 7 s)."""
    extnav_h_acc_m: float = 0.3
    """Accuracy assumed for external-nav fixes."""
    meas_max_age_s: float = 0.5
    """A measurement older than this does not aid."""
    dr_accel_bias_m_s2: float = 0.05
    """Accelerometer bias magnitude during an outage (random direction per outage)."""
    dr_vel_walk_m_s_sqrt_s: float = 0.02
    """Velocity random walk during an outage."""
    dr_eph_growth_m_s: float = 0.5
    """Growth rate of the reported horizontal accuracy while dead-reckoning."""
    eph_floor_m: float = 0.3
    """Lowest horizontal accuracy ever reported."""
    baro_noise_m: float = 0.1
    """Standard deviation of the height error."""
    baro_tau_s: float = 5.0
    """Correlation time of the height error."""


class Estimator:
    """The fake EKF. Feed measurements with ``on_gps`` / ``on_extnav``; call ``step`` every
    physics step; read ``est_*`` after it."""

    def __init__(self, params: EstimatorParams, rng: random.Random) -> None:
        self.params = params
        self._rng = rng
        self.err_e_m = 0.0
        self.err_n_m = 0.0
        self.err_u_m = 0.0
        self.err_ve_m_s = 0.0
        self.err_vn_m_s = 0.0
        self.aid = AidSource.NONE
        """Aiding in use after the last step."""
        self.last_aid_t_s: Optional[float] = None
        """Last time any horizontal aiding was fused; None before the first."""
        self.eph_m = math.inf
        """Horizontal position accuracy the estimator claims (1 sigma)."""
        self.frozen_en_m: Optional[tuple[float, float]] = None
        """Constant-position mode: the held (east, north); None when not frozen."""
        self.gps_rejecting_since_s: Optional[float] = None
        """Start of the current run of gated-out GPS fixes."""
        self.runoff: Optional[tuple[float, float]] = None
        """(growth m/s^2, cap m/s) of the velocity error while unaided; None: the ordinary
        dead-reckoning drift. Set by the flavour (ArduPilot ExtNav set without vision)."""
        self._runoff_dir = (1.0, 0.0)
        self._bias_e = 0.0
        self._bias_n = 0.0
        self._gps: Optional[tuple[float, float, float, float, float, float, bool]] = None
        self._ext: Optional[tuple[float, float, float]] = None
        self._truth_e = self._truth_n = self._truth_u = 0.0
        self._truth_ve = self._truth_vn = self._truth_vu = 0.0

    # --- measurements ---------------------------------------------------------------------
    def on_gps(self, sample: GpsSample, truth: VehicleState) -> None:
        """A receiver report arrived (errors are taken against the truth at arrival)."""
        usable = sample.usable(self.params.gps_max_h_acc_m)
        self._gps = (
            sample.t_s,
            sample.e_m - truth.e_m,
            sample.n_m - truth.n_m,
            sample.ve_m_s - truth.ve_m_s,
            sample.vn_m_s - truth.vn_m_s,
            sample.h_acc_m,
            usable,
        )

    def on_extnav(self, t_s: float, e_m: float, n_m: float, truth: VehicleState) -> None:
        """An external-nav position (local frame) arrived."""
        self._ext = (t_s, e_m - truth.e_m, n_m - truth.n_m)

    def gps_available(self, t_s: float) -> bool:
        """Whether a fresh, fusable GPS fix is at hand."""
        g = self._gps
        return g is not None and g[6] and t_s - g[0] <= self.params.meas_max_age_s

    def extnav_available(self, t_s: float) -> bool:
        """Whether a fresh external-nav fix is at hand."""
        x = self._ext
        return x is not None and t_s - x[0] <= self.params.meas_max_age_s

    # --- state changes ----------------------------------------------------------------------
    def freeze(self, truth: VehicleState) -> None:
        """Enter constant-position mode at the current estimate (ArduPilot AID_NONE)."""
        if self.frozen_en_m is None:
            self.frozen_en_m = (truth.e_m + self.err_e_m, truth.n_m + self.err_n_m)

    def _reset_to(self, source: AidSource) -> None:
        if source is AidSource.GPS and self._gps is not None:
            self.err_e_m, self.err_n_m = self._gps[1], self._gps[2]
            self.err_ve_m_s, self.err_vn_m_s = self._gps[3], self._gps[4]
        elif source is AidSource.EXTNAV and self._ext is not None:
            self.err_e_m, self.err_n_m = self._ext[1], self._ext[2]
            self.err_ve_m_s = self.err_vn_m_s = 0.0
        self.gps_rejecting_since_s = None

    def step(self, dt_s: float, t_s: float, truth: VehicleState, allowed: Sequence[AidSource], extnav_healthy: bool) -> None:
        """Advance the estimate by ``dt_s``.

        ``allowed`` lists the sources the autopilot may use, best first; ``extnav_healthy``
        says whether the external-nav stream meets the flavour's rate requirement.
        """
        p = self.params
        avail = AidSource.NONE
        for src in allowed:
            if src is AidSource.GPS and self.gps_available(t_s):
                avail = src
                break
            if src is AidSource.EXTNAV and extnav_healthy and self.extnav_available(t_s):
                avail = src
                break
        if avail is not self.aid:
            if avail is AidSource.NONE:
                ang = self._rng.uniform(0.0, 2.0 * math.pi)
                self._bias_e = p.dr_accel_bias_m_s2 * math.cos(ang)
                self._bias_n = p.dr_accel_bias_m_s2 * math.sin(ang)
                self._runoff_dir = (math.cos(ang), math.sin(ang))
                if not math.isfinite(self.eph_m):
                    self.eph_m = 10.0
            else:
                self._reset_to(avail)
                self.frozen_en_m = None
            self.aid = avail

        k1 = 2.0 * p.zeta * p.omega_rad_s
        k2 = p.omega_rad_s * p.omega_rad_s
        if avail is AidSource.GPS:
            assert self._gps is not None
            _, me, mn, mve, mvn, h_acc, _ = self._gps
            ie, in_ = me - self.err_e_m, mn - self.err_n_m
            gate_m = p.gps_gate_sigma * max(h_acc, p.gps_gate_floor_m)
            kv = p.gps_vel_gain_1_s
            if math.hypot(ie, in_) > gate_m:
                if self.gps_rejecting_since_s is None:
                    self.gps_rejecting_since_s = t_s
                if t_s - self.gps_rejecting_since_s >= p.gps_reset_timeout_s:
                    self._reset_to(AidSource.GPS)
                else:  # velocity-only fusion while the position is gated out
                    self.err_ve_m_s += kv * (mve - self.err_ve_m_s) * dt_s
                    self.err_vn_m_s += kv * (mvn - self.err_vn_m_s) * dt_s
                    self.err_e_m += self.err_ve_m_s * dt_s
                    self.err_n_m += self.err_vn_m_s * dt_s
            else:
                self.gps_rejecting_since_s = None
                self.err_e_m += (self.err_ve_m_s + k1 * ie) * dt_s
                self.err_n_m += (self.err_vn_m_s + k1 * in_) * dt_s
                self.err_ve_m_s += (k2 * ie + kv * (mve - self.err_ve_m_s)) * dt_s
                self.err_vn_m_s += (k2 * in_ + kv * (mvn - self.err_vn_m_s)) * dt_s
            self.last_aid_t_s = t_s
            self.eph_m = max(p.eph_floor_m, h_acc)
        elif avail is AidSource.EXTNAV:
            assert self._ext is not None
            _, me, mn = self._ext
            ie, in_ = me - self.err_e_m, mn - self.err_n_m
            self.err_e_m += (self.err_ve_m_s + k1 * ie) * dt_s
            self.err_n_m += (self.err_vn_m_s + k1 * in_) * dt_s
            self.err_ve_m_s += k2 * ie * dt_s
            self.err_vn_m_s += k2 * in_ * dt_s
            self.last_aid_t_s = t_s
            self.eph_m = max(p.eph_floor_m, p.extnav_h_acc_m)
        elif self.runoff is not None and self.frozen_en_m is None:
            growth, cap = self.runoff
            de, dn = self._runoff_dir
            along = self.err_ve_m_s * de + self.err_vn_m_s * dn
            if along < cap:
                step = min(growth * dt_s, cap - along)
                self.err_ve_m_s += step * de
                self.err_vn_m_s += step * dn
            self.err_e_m += self.err_ve_m_s * dt_s
            self.err_n_m += self.err_vn_m_s * dt_s
            self.eph_m += p.dr_eph_growth_m_s * dt_s
        else:
            walk = p.dr_vel_walk_m_s_sqrt_s * math.sqrt(max(dt_s, 0.0))
            self.err_ve_m_s += self._bias_e * dt_s + walk * self._rng.gauss(0.0, 1.0)
            self.err_vn_m_s += self._bias_n * dt_s + walk * self._rng.gauss(0.0, 1.0)
            self.err_e_m += self.err_ve_m_s * dt_s
            self.err_n_m += self.err_vn_m_s * dt_s
            self.eph_m += p.dr_eph_growth_m_s * dt_s

        a = math.exp(-dt_s / p.baro_tau_s) if p.baro_tau_s > 0 else 0.0
        self.err_u_m = a * self.err_u_m + math.sqrt(max(0.0, 1 - a * a)) * p.baro_noise_m * self._rng.gauss(0.0, 1.0)
        self._truth_e, self._truth_n, self._truth_u = truth.e_m, truth.n_m, truth.u_m
        self._truth_ve, self._truth_vn, self._truth_vu = truth.ve_m_s, truth.vn_m_s, truth.vu_m_s

    # --- outputs (valid after step) -----------------------------------------------------------
    @property
    def est_e_m(self) -> float:
        """Estimated east position (metres from the EKF origin)."""
        return self.frozen_en_m[0] if self.frozen_en_m else self._truth_e + self.err_e_m

    @property
    def est_n_m(self) -> float:
        """Estimated north position."""
        return self.frozen_en_m[1] if self.frozen_en_m else self._truth_n + self.err_n_m

    @property
    def est_u_m(self) -> float:
        """Estimated height above home (baro)."""
        return self._truth_u + self.err_u_m

    @property
    def est_ve_m_s(self) -> float:
        """Estimated east velocity (zero when frozen)."""
        return 0.0 if self.frozen_en_m else self._truth_ve + self.err_ve_m_s

    @property
    def est_vn_m_s(self) -> float:
        """Estimated north velocity (zero when frozen)."""
        return 0.0 if self.frozen_en_m else self._truth_vn + self.err_vn_m_s

    @property
    def est_vu_m_s(self) -> float:
        """Estimated climb rate."""
        return self._truth_vu

    def seconds_unaided(self, t_s: float) -> float:
        """Time since horizontal aiding was last fused (inf if never)."""
        return math.inf if self.last_aid_t_s is None else max(0.0, t_s - self.last_aid_t_s)
