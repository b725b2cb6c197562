"""Unit tests of the fake autopilot's pure parts: geometry, dynamics, GPS, estimator, scenario
parsing, flavour encodings. No sockets, no sleeping."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import pytest

from fake_autopilot import flavours
from fake_autopilot.estimator import AidSource, Estimator, EstimatorParams
from fake_autopilot.flavours import ArduPilotRules, Px4Rules, classify_mask, px4_custom_mode, px4_decode_custom_mode
from fake_autopilot.geo import WGS84_A_M, WGS84_E2, LatLonAlt, LocalTangentPlane
from fake_autopilot.gps import FIX_2D, FIX_3D, FIX_NO_FIX, GpsModel, GpsParams
from fake_autopilot.scenario import ArduPilotParams, Px4Params, ScenarioError, default_scenario, load_scenario, parse_scenario
from fake_autopilot.vehicle import Demand, HorizontalKind, Multicopter, VehicleState, velocity_towards

from conftest import SITL

HOME = LatLonAlt(47.397742, 8.545594, 488.0)


# ------------------------------------------------------------------------------- geo

@pytest.mark.parametrize("e,n,u", [(0, 0, 0), (10.5, -3.2, 30), (1500, 2200, -50), (-9000, 7000, 120)])
def test_ltp_round_trip(e: float, n: float, u: float) -> None:
    ltp = LocalTangentPlane(HOME)
    lla = ltp.to_lla(e, n, u)
    back = ltp.to_enu(lla.lat_deg, lla.lon_deg, lla.alt_m)
    assert math.dist((e, n, u), (back.e_m, back.n_m, back.u_m)) < 1e-6


def test_ltp_north_step_matches_meridian_radius() -> None:
    ltp = LocalTangentPlane(HOME)
    lat = math.radians(HOME.lat_deg)
    m_radius = WGS84_A_M * (1 - WGS84_E2) / (1 - WGS84_E2 * math.sin(lat) ** 2) ** 1.5
    p = ltp.to_enu(HOME.lat_deg + 0.001, HOME.lon_deg, HOME.alt_m)
    assert p.n_m == pytest.approx(m_radius * math.radians(0.001), abs=0.01)
    assert abs(p.e_m) < 1e-6
    east = ltp.to_enu(HOME.lat_deg, HOME.lon_deg + 0.001, HOME.alt_m)
    assert east.e_m > 0 and abs(east.n_m) < 0.01


# ------------------------------------------------------------------------------- vehicle

def _airborne() -> Multicopter:
    return Multicopter(state=VehicleState(u_m=20.0, on_ground=False))


def test_speed_and_accel_limits() -> None:
    v = _airborne()
    prev = 0.0
    max_acc = 0.0
    for _ in range(1500):
        s = v.step(0.01, Demand(ve_m_s=30.0), 0.0, 0.0)
        max_acc = max(max_acc, (s.ve_m_s - prev) / 0.01)
        prev = s.ve_m_s
    assert max_acc <= v.params.max_accel_h_m_s2 + 1e-6
    assert s.ve_m_s == pytest.approx(v.params.max_speed_h_m_s, abs=0.3)
    assert s.pitch_rad == pytest.approx(0.0, abs=1e-6)  # facing north, moving east: roll, not pitch
    assert s.roll_rad > 0.1  # right wing down to push east against drag


def test_velocity_controller_rejects_steady_wind() -> None:
    v = _airborne()
    for _ in range(3000):
        s = v.step(0.01, Demand(), 6.0, 0.0)
    assert abs(s.ve_m_s) < 0.05
    assert 0.5 < s.e_m < 6.0  # pushed a little downwind before the integrator caught up
    assert s.roll_rad < -0.1  # leaning west into the wind


def test_without_horizontal_control_the_vehicle_drifts_with_the_wind() -> None:
    v = _airborne()
    for _ in range(3000):
        s = v.step(0.01, Demand(kind=HorizontalKind.LEVEL), 4.0, -2.0)
    assert s.ve_m_s == pytest.approx(4.0, abs=0.05)
    assert s.vn_m_s == pytest.approx(-2.0, abs=0.05)
    assert s.e_m > 80.0 and s.n_m < -40.0


def test_estimator_velocity_error_moves_the_truth() -> None:
    v = _airborne()
    for _ in range(2000):
        s = v.step(0.01, Demand(), 0.0, 0.0, vel_err_e_m_s=0.5)
    assert s.ve_m_s == pytest.approx(-0.5, abs=0.05)  # it believes it is still


def test_climb_limit_touchdown_and_liftoff() -> None:
    v = Multicopter()
    s = v.step(0.01, Demand(vu_m_s=0.1), 0, 0)
    assert s.on_ground  # tiny demands (baro noise) do not lift off
    for _ in range(500):
        s = v.step(0.01, Demand(vu_m_s=10.0), 0, 0)
    assert not s.on_ground and s.vu_m_s == pytest.approx(v.params.max_climb_m_s, abs=0.01)
    for _ in range(3000):
        s = v.step(0.01, Demand(vu_m_s=-10.0), 0, 0)
    assert s.on_ground and s.u_m == 0.0 and s.vu_m_s == 0.0


def test_disarmed_in_air_falls() -> None:
    v = _airborne()
    for _ in range(300):
        s = v.step(0.01, Demand(motors_on=False), 0, 0)
    assert s.on_ground


def test_yaw_slews_at_rate_limit() -> None:
    v = _airborne()
    s = v.step(0.5, Demand(yaw_rad=math.pi / 2), 0, 0)
    assert s.yaw_rad == pytest.approx(v.params.max_yaw_rate_rad_s * 0.5)


def test_velocity_towards_stops_at_target() -> None:
    assert velocity_towards(0, 0, 0, 0, 10) == (0.0, 0.0)
    ve, vn = velocity_towards(0, 0, 100, 0, 8)
    assert (ve, vn) == (8.0, 0.0)
    ve, vn = velocity_towards(0, 0, 0, 0.5, 8)
    assert 0 < vn <= 0.5 and ve == 0.0


# ------------------------------------------------------------------------------- gps

def _gps(seed: int = 1) -> GpsModel:
    return GpsModel(GpsParams(), random.Random(seed), fix_type_ok=FIX_3D)


def test_gps_healthy_is_close_to_truth() -> None:
    g = _gps()
    for i in range(100):
        s = g.sample(i * 0.2, 10.0, 20.0, 30.0, 1.0, 0.0, 0.0)
        assert s is not None and s.fix_type == FIX_3D
        assert math.hypot(s.e_m - 10.0, s.n_m - 20.0) < 2.0
    assert s.usable(5.0) and s.satellites >= 10


def test_gps_fix_drop_keeps_reporting_last_position_without_fix() -> None:
    g = _gps()
    good = g.sample(0.0, 5.0, 5.0, 10.0, 0, 0, 0)
    g.fail("fix_drop", 1.0)
    s = g.sample(1.2, 50.0, 50.0, 10.0, 0, 0, 0)
    assert s is not None and s.fix_type == FIX_NO_FIX
    assert (s.e_m, s.n_m) == (good.e_m, good.n_m)
    assert not s.usable(5.0) and math.isinf(s.h_acc_m)
    assert g.state_name == "fix_drop"
    g.restore()
    assert g.sample(2.0, 50.0, 50.0, 10.0, 0, 0, 0).fix_type == FIX_3D


def test_gps_stop_is_silent() -> None:
    g = _gps()
    g.fail("stop", 0.0)
    assert g.sample(0.5, 0, 0, 0, 0, 0, 0) is None


def test_gps_jam_grows_accuracy_drops_satellites_then_loses_fix() -> None:
    g = _gps()
    g.fail("jam", 0.0, h_acc_growth_m_s=2.0, sat_loss_per_s=0.5)
    seen = [g.sample(t, 0, 0, 0, 0, 0, 0) for t in (1.0, 4.0, 8.0, 20.0)]
    h = [s.h_acc_m for s in seen[:3]]
    assert h[0] < h[1] < h[2]
    assert seen[0].satellites > seen[2].satellites
    assert seen[0].fix_type == FIX_3D
    assert any(s.fix_type == FIX_2D for s in seen)
    assert seen[-1].fix_type == FIX_NO_FIX


def test_gps_spoof_step_ramp_and_cap() -> None:
    g = _gps()
    g.fail("spoof", 10.0, offset_e_m=30.0)
    s = g.sample(11.0, 0, 0, 0, 0, 0, 0)
    assert s.fix_type == FIX_3D and s.e_m == pytest.approx(30.0, abs=2.0)
    g.fail("spoof", 10.0, rate_n_m_s=2.0, max_offset_m=10.0)
    assert g.spoof_offset(12.0) == pytest.approx((0.0, 4.0, 0.0))
    assert g.spoof_offset(100.0) == pytest.approx((0.0, 10.0, 0.0))
    s = g.sample(13.0, 0, 0, 0, 0, 0, 0)
    assert s.vn_m_s == pytest.approx(2.0, abs=0.3)  # the lie is self-consistent


def test_gps_rejects_unknown_kind() -> None:
    with pytest.raises(ValueError, match="kind"):
        _gps().fail("wobble", 0.0)


# ------------------------------------------------------------------------------- estimator

def _run_ekf(ekf: Estimator, gps: GpsModel, t0: float, seconds: float, truth: VehicleState,
             allowed=(AidSource.GPS,), extnav=None) -> float:
    t = t0
    next_gps = t0
    while t < t0 + seconds - 1e-9:
        t = round(t + 0.01, 6)
        truth.e_m += truth.ve_m_s * 0.01
        if t >= next_gps:
            s = gps.sample(t, truth.e_m, truth.n_m, truth.u_m, truth.ve_m_s, truth.vn_m_s, truth.vu_m_s)
            if s is not None:
                ekf.on_gps(s, truth)
            next_gps = t + 0.2
        if extnav is not None and int(t * 100) % 10 == 0:
            ekf.on_extnav(t, truth.e_m + extnav[0], truth.n_m + extnav[1], truth)
        ekf.step(0.01, t, truth, list(allowed), extnav is not None)
    return t


def test_ekf_follows_gps_and_dead_reckons_without_it() -> None:
    ekf, gps, truth = Estimator(EstimatorParams(), random.Random(2)), _gps(3), VehicleState(ve_m_s=2.0)
    t = _run_ekf(ekf, gps, 0.0, 10.0, truth)
    assert ekf.aid is AidSource.GPS
    assert math.hypot(ekf.err_e_m, ekf.err_n_m) < 1.0
    gps.fail("stop", t)
    t = _run_ekf(ekf, gps, t, 20.0, truth)
    assert ekf.aid is AidSource.NONE
    assert ekf.seconds_unaided(t) == pytest.approx(19.5, abs=0.6)
    assert ekf.eph_m > 5.0
    drift = math.hypot(ekf.err_e_m, ekf.err_n_m)
    assert 2.0 < drift < 40.0  # 0.05 m/s^2 bias over ~20 s: about 10 m


def test_ekf_believes_a_slow_spoof_and_gates_a_jump_until_reset() -> None:
    ekf, gps, truth = Estimator(EstimatorParams(), random.Random(2)), _gps(3), VehicleState()
    t = _run_ekf(ekf, gps, 0.0, 5.0, truth)
    gps.fail("spoof", t, rate_e_m_s=0.5)
    t = _run_ekf(ekf, gps, t, 20.0, truth)
    assert ekf.err_e_m == pytest.approx(10.0, abs=1.5)  # dragged along with the lie
    gps.fail("spoof", t, offset_n_m=50.0)
    t = _run_ekf(ekf, gps, t, 5.0, truth)
    assert ekf.gps_rejecting_since_s is not None and abs(ekf.err_n_m) < 5.0  # gated out
    t = _run_ekf(ekf, gps, t, 3.0, truth)
    assert ekf.err_n_m == pytest.approx(50.0, abs=2.0)  # reset onto the GPS after 7 s


def test_ekf_switches_to_external_nav() -> None:
    ekf, gps, truth = Estimator(EstimatorParams(), random.Random(2)), _gps(3), VehicleState()
    t = _run_ekf(ekf, gps, 0.0, 3.0, truth)
    gps.fail("stop", t)
    _run_ekf(ekf, gps, t, 5.0, truth, allowed=(AidSource.EXTNAV,), extnav=(1.0, -2.0))
    assert ekf.aid is AidSource.EXTNAV
    assert ekf.err_e_m == pytest.approx(1.0, abs=0.1) and ekf.err_n_m == pytest.approx(-2.0, abs=0.1)


# ------------------------------------------------------------------------------- scenario

def test_default_and_shipped_scenarios_are_valid() -> None:
    sc = default_scenario()
    assert sc.auto.arm_at_s == 2.0 and len(sc.mission) == 4
    shipped = sorted((SITL / "fake_autopilot" / "scenarios").glob("*.json"))
    assert shipped, "example scenarios are shipped"
    for path in shipped:
        load_scenario(path)


def test_scenario_parses_everything_documented() -> None:
    sc = parse_scenario({
        "description": "x",
        "home": {"lat_deg": -35.36, "lon_deg": 149.16, "alt_m": 584},
        "takeoff_alt_m": 12, "cruise_speed_m_s": 5,
        "wind": {"e_m_s": 3, "n_m_s": -1, "gust_std_m_s": 0.5, "gust_tau_s": 2},
        "auto": {"arm_at_s": 1, "takeoff": True, "mission": True},
        "mission": [{"e_m": 10, "n_m": 0}, {"lat_deg": -35.3601, "lon_deg": 149.1601, "alt_m": 20}],
        "events": [
            {"t_s": 9, "event": "gps_fail", "kind": "spoof", "rate_e_m_s": 0.5},
            {"t_s": 5, "event": "gps_fail", "kind": "jam", "h_acc_growth_m_s": 2},
            {"t_s": 12, "event": "gps_restore"},
            {"t_s": 13, "event": "pilot_mode_change", "mode": "LOITER"},
            {"t_s": 14, "event": "link_drop", "duration_s": 2},
            {"t_s": 15, "event": "wind_change", "e_m_s": 0},
        ],
        "px4": {"com_of_loss_t_s": 0.5, "com_obl_rc_act": "land"},
        "ardupilot": {"ekf_failsafe_delay_s": 3, "source_sets": {"3": "extnav"}},
        "vehicle": {"max_speed_h_m_s": 10}, "gps": {"rate_hz": 10}, "estimator": {"dr_accel_bias_m_s2": 0.1},
    })
    assert [e.t_s for e in sc.events] == [5, 9, 12, 13, 14, 15]  # sorted by time
    assert sc.ardupilot.source_sets == {"1": "gps", "2": "extnav", "3": "extnav"}
    assert sc.home.alt_m == 584.0 and sc.vehicle.max_speed_h_m_s == 10.0


def test_scenario_errors_name_every_bad_field() -> None:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario({
            "takeof_alt_m": 10,
            "wind": {"east": 3},
            "px4": {"com_of_loss_t_s": "1"},
            "mission": [{"e_m": 1}],
            "events": [
                {"t_s": 1, "event": "gps_fail", "kind": "sunspots"},
                {"t_s": 2, "event": "gps_fail", "kind": "stop", "rate_e_m_s": 1},
                {"t_s": 3, "event": "link_drop"},
                {"t_s": -1, "event": "gps_restore"},
                {"t_s": 4, "event": "teleport"},
            ],
        })
    text = "\n".join(exc.value.errors)
    for needle in ("takeof_alt_m: unknown key", "wind.east: unknown key", "px4.com_of_loss_t_s: expected number",
                   "mission[0]: needs both e_m and n_m", "events[0].kind", "events[1].rate_e_m_s",
                   "events[2].duration_s: missing", "events[3].t_s", "events[4].event: unknown event"):
        assert needle in text, f"{needle!r} not in:\n{text}"


def test_scenario_file_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json", encoding="utf-8")
    with pytest.raises(ScenarioError, match="not valid JSON"):
        load_scenario(bad)
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps({"takeoff_alt_m": 5}), encoding="utf-8")
    assert load_scenario(ok).takeoff_alt_m == 5.0


# ------------------------------------------------------------------------------- flavours

def test_px4_custom_mode_encoding() -> None:
    assert px4_custom_mode(4, 4) == (4 << 16) | (4 << 24)
    assert px4_decode_custom_mode(px4_custom_mode(4, 3)) == (4, 3)
    rules = Px4Rules(Px4Params())
    assert rules.mode("OFFBOARD").custom_mode == 6 << 16
    assert rules.mode("hold").name == "AUTO.LOITER"
    customs = [m.custom_mode for m in rules.modes]
    assert len(customs) == len(set(customs))
    mode, res, _ = rules.decode_set_mode(1, 4, 6)
    assert mode.name == "AUTO.LAND" and res == flavours.MAV_RESULT_ACCEPTED
    mode, res, _ = rules.decode_set_mode(0, 4, 6)
    assert mode is None and res == flavours.MAV_RESULT_UNSUPPORTED


def test_ardupilot_mode_numbers_match_mode_h() -> None:
    rules = ArduPilotRules(ArduPilotParams())
    expected = {"STABILIZE": 0, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9,
                "BRAKE": 17, "GUIDED_NOGPS": 20, "SMART_RTL": 21, "FLOWHOLD": 22}
    for name, number in expected.items():
        assert rules.mode(name).custom_mode == number
    mode, res, text = rules.decode_set_mode(1, 99, 0)
    assert mode is None and res == flavours.MAV_RESULT_FAILED and "99" in text


@pytest.mark.parametrize("mask,kind", [(3576, "pos"), (3527, "vel"), (3135, "acc"), (3520, "posvel"),
                                       (2552, "pos"), (0b010111000111, "vel")])
def test_setpoint_masks_accepted(mask: int, kind: str) -> None:
    rule = classify_mask(mask)
    assert rule is not None and rule.kind == kind


@pytest.mark.parametrize("mask", [3577, 3528, 0b110111111110, 3576 | 512, 0b110000111000, 4095])
def test_setpoint_masks_rejected(mask: int) -> None:
    assert classify_mask(mask) is None
