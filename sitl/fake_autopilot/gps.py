"""GPS receiver model with failure injection.

A ``GpsModel`` turns the true position into what the receiver reports, sample by sample. Healthy
errors are slow first-order Gauss-Markov processes (GPS errors are correlated over tens of
seconds). Failure kinds (scenario ``gps_fail`` events):

- ``fix_drop``: the receiver keeps reporting, with ``fix_type`` 1 (NO_FIX), few satellites,
  accuracy unknown and the last good position.
- ``stop``: the receiver says nothing at all (``sample`` returns None; GPS_RAW_INT stops).
- ``jam``: accuracy degrades linearly (``h_acc_growth_m_s``), position noise grows with it,
  satellites drop (``sat_loss_per_s``); fix falls to 2D at ``fix_2d_h_acc_m`` and is lost at
  ``fix_lost_h_acc_m`` (or when fewer than 4 satellites remain).
- ``spoof``: a healthy-looking 3D fix offset from the truth by a step (``offset_*_m``) plus a
  ramp (``rate_*_m_s``), optionally capped at ``max_offset_m``; the reported velocity carries the
  ramp rate so the lie is self-consistent.

``restore`` returns to healthy. Pure: time is passed in; randomness comes from the RNG given.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Optional

FIX_NO_GPS = 0
FIX_NO_FIX = 1
FIX_2D = 2
FIX_3D = 3
FIX_RTK_FIXED = 6

FAIL_KINDS = ("fix_drop", "stop", "jam", "spoof")
"""Failure kinds accepted by ``GpsModel.fail``."""


@dataclass
class GpsParams:
    """Healthy receiver characteristics."""

    rate_hz: float = 5.0
    """Sample rate of the receiver (the estimator sees fixes this often)."""
    fix_type_ok: Optional[int] = None
    """fix_type when healthy; None lets the flavour choose (PX4 3, ArduPilot SITL 6)."""
    satellites_ok: int = 14
    """Satellites visible when healthy."""
    h_acc_m: float = 0.6
    """Horizontal accuracy reported when healthy (1 sigma, metres)."""
    v_acc_m: float = 1.0
    """Vertical accuracy reported when healthy."""
    h_noise_m: float = 0.3
    """Standard deviation of the healthy horizontal position error on each axis."""
    v_noise_m: float = 0.5
    """Standard deviation of the healthy vertical position error."""
    noise_tau_s: float = 20.0
    """Correlation time of the position error."""
    vel_noise_m_s: float = 0.05
    """White noise on the reported velocity, per axis."""


@dataclass
class GpsSample:
    """One receiver report, in the local frame (the core converts to lat/lon)."""

    t_s: float
    fix_type: int
    e_m: float
    n_m: float
    u_m: float
    ve_m_s: float
    vn_m_s: float
    vu_m_s: float
    h_acc_m: float
    """Horizontal accuracy (1 sigma); ``math.inf`` when unknown."""
    v_acc_m: float
    vel_acc_m_s: float
    hdop: float
    """Horizontal dilution of precision (unitless); ``math.inf`` when unknown."""
    vdop: float
    satellites: int

    def usable(self, max_h_acc_m: float) -> bool:
        """Whether an estimator would fuse this fix: 3D or better and accurate enough."""
        return self.fix_type >= FIX_3D and self.h_acc_m <= max_h_acc_m


@dataclass
class GpsFailure:
    """The active failure and its parameters."""

    kind: str
    t0_s: float
    h_acc_growth_m_s: float = 1.0
    sat_loss_per_s: float = 0.5
    fix_2d_h_acc_m: float = 10.0
    fix_lost_h_acc_m: float = 30.0
    offset_e_m: float = 0.0
    offset_n_m: float = 0.0
    offset_u_m: float = 0.0
    rate_e_m_s: float = 0.0
    rate_n_m_s: float = 0.0
    rate_u_m_s: float = 0.0
    max_offset_m: Optional[float] = None


@dataclass
class GpsModel:
    """The receiver. Call ``sample`` at ``params.rate_hz``."""

    params: GpsParams
    rng: random.Random
    fix_type_ok: int = FIX_3D
    failure: Optional[GpsFailure] = None
    first_fix_s: float = 0.0
    """No fix before this time (a receiver acquiring satellites after boot): NO_FIX reports
    with no satellites and lat = lon = 0."""
    err_e_m: float = 0.0
    err_n_m: float = 0.0
    err_u_m: float = 0.0
    _last_t_s: Optional[float] = None
    _last_good: Optional[GpsSample] = field(default=None, repr=False)

    @property
    def state_name(self) -> str:
        """``ok`` or the active failure kind (for the truth log)."""
        return "ok" if self.failure is None else self.failure.kind

    def fail(self, kind: str, t_s: float, **params: float) -> None:
        """Start a failure of ``kind`` at ``t_s`` with optional ``GpsFailure`` parameters."""
        if kind not in FAIL_KINDS:
            raise ValueError(f"gps failure kind {kind!r} is not one of {FAIL_KINDS}")
        self.failure = GpsFailure(kind=kind, t0_s=t_s, **params)

    def restore(self) -> None:
        """End any failure."""
        self.failure = None

    def spoof_offset(self, t_s: float) -> tuple[float, float, float]:
        """Current spoofing offset (east, north, up) in metres; zeros when not spoofing."""
        f = self.failure
        if f is None or f.kind != "spoof":
            return 0.0, 0.0, 0.0
        dt = max(0.0, t_s - f.t0_s)
        oe = f.offset_e_m + f.rate_e_m_s * dt
        on = f.offset_n_m + f.rate_n_m_s * dt
        ou = f.offset_u_m + f.rate_u_m_s * dt
        if f.max_offset_m is not None:
            mag = math.sqrt(oe * oe + on * on + ou * ou)
            if mag > f.max_offset_m > 0.0:
                k = f.max_offset_m / mag
                oe, on, ou = oe * k, on * k, ou * k
        return oe, on, ou

    def _spoof_rate(self, t_s: float) -> tuple[float, float, float]:
        f = self.failure
        assert f is not None
        if f.max_offset_m is not None:
            oe, on, ou = self.spoof_offset(t_s)
            if math.sqrt(oe * oe + on * on + ou * ou) >= f.max_offset_m - 1e-9:
                return 0.0, 0.0, 0.0
        return f.rate_e_m_s, f.rate_n_m_s, f.rate_u_m_s

    def _advance_noise(self, t_s: float) -> None:
        p = self.params
        dt = 0.0 if self._last_t_s is None else max(0.0, t_s - self._last_t_s)
        self._last_t_s = t_s
        a = math.exp(-dt / p.noise_tau_s) if p.noise_tau_s > 0 else 0.0
        k = math.sqrt(max(0.0, 1.0 - a * a))
        self.err_e_m = a * self.err_e_m + k * p.h_noise_m * self.rng.gauss(0.0, 1.0)
        self.err_n_m = a * self.err_n_m + k * p.h_noise_m * self.rng.gauss(0.0, 1.0)
        self.err_u_m = a * self.err_u_m + k * p.v_noise_m * self.rng.gauss(0.0, 1.0)

    def sample(
        self,
        t_s: float,
        e_m: float,
        n_m: float,
        u_m: float,
        ve_m_s: float,
        vn_m_s: float,
        vu_m_s: float,
    ) -> Optional[GpsSample]:
        """Receiver report for the true position/velocity at ``t_s``; None if it is silent."""
        p = self.params
        f = self.failure
        vn_noise = p.vel_noise_m_s
        if f is None and t_s < self.first_fix_s - 1e-9:
            return self._no_fix(t_s, satellites=0)
        if f is None or f.kind == "spoof":
            self._advance_noise(t_s)
            oe, on, ou = self.spoof_offset(t_s)
            re, rn, ru = (0.0, 0.0, 0.0) if f is None else self._spoof_rate(t_s)
            hdop = max(0.6, 1.4 * p.h_acc_m)
            s = GpsSample(
                t_s=t_s,
                fix_type=self.fix_type_ok,
                e_m=e_m + self.err_e_m + oe,
                n_m=n_m + self.err_n_m + on,
                u_m=u_m + self.err_u_m + ou,
                ve_m_s=ve_m_s + re + self.rng.gauss(0.0, vn_noise),
                vn_m_s=vn_m_s + rn + self.rng.gauss(0.0, vn_noise),
                vu_m_s=vu_m_s + ru + self.rng.gauss(0.0, vn_noise),
                h_acc_m=p.h_acc_m,
                v_acc_m=p.v_acc_m,
                vel_acc_m_s=max(0.1, 3 * vn_noise),
                hdop=hdop,
                vdop=hdop * 1.5,
                satellites=p.satellites_ok,
            )
            self._last_good = s
            return s
        if f.kind == "stop":
            self._last_t_s = t_s
            return None
        if f.kind == "fix_drop":
            return self._no_fix(t_s, satellites=min(3, p.satellites_ok))
        # jam
        dt = max(0.0, t_s - f.t0_s)
        h_acc = p.h_acc_m + f.h_acc_growth_m_s * dt
        v_acc = p.v_acc_m + 1.5 * f.h_acc_growth_m_s * dt
        sats = max(0, p.satellites_ok - int(f.sat_loss_per_s * dt))
        if h_acc >= f.fix_lost_h_acc_m or sats < 4:
            return self._no_fix(t_s, satellites=sats)
        fix = FIX_2D if (h_acc >= f.fix_2d_h_acc_m or sats < 6) else min(self.fix_type_ok, FIX_3D)
        self._advance_noise(t_s)
        scale = h_acc / max(p.h_acc_m, 1e-3)
        hdop = max(0.6, 1.4 * h_acc)
        s = GpsSample(
            t_s=t_s,
            fix_type=fix,
            e_m=e_m + self.err_e_m * scale,
            n_m=n_m + self.err_n_m * scale,
            u_m=u_m + self.err_u_m * scale,
            ve_m_s=ve_m_s + self.rng.gauss(0.0, vn_noise * scale),
            vn_m_s=vn_m_s + self.rng.gauss(0.0, vn_noise * scale),
            vu_m_s=vu_m_s + self.rng.gauss(0.0, vn_noise * scale),
            h_acc_m=h_acc,
            v_acc_m=v_acc,
            vel_acc_m_s=max(0.1, 3 * vn_noise * scale),
            hdop=hdop,
            vdop=hdop * 1.5,
            satellites=sats,
        )
        self._last_good = s
        return s

    def _no_fix(self, t_s: float, satellites: int) -> GpsSample:
        """A NO_FIX report: last good position (or zeros), unknown accuracy, zero velocity."""
        self._last_t_s = t_s
        last = self._last_good
        e, n, u = (last.e_m, last.n_m, last.u_m) if last is not None else (0.0, 0.0, 0.0)
        return GpsSample(
            t_s=t_s,
            fix_type=FIX_NO_FIX,
            e_m=e,
            n_m=n,
            u_m=u,
            ve_m_s=0.0,
            vn_m_s=0.0,
            vu_m_s=0.0,
            h_acc_m=math.inf,
            v_acc_m=math.inf,
            vel_acc_m_s=math.inf,
            hdop=math.inf,
            vdop=math.inf,
            satellites=satellites,
        )
