"""Tests of ``FakeAutopilot`` driven in simulation time (no sockets, no sleeping): streams,
commands, flavour rules, failsafes, missions, failure injection."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fake_autopilot.flavours import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    px4_custom_mode,
)

from conftest import Harness, cmd_long, pos_setpoint, vel_setpoint

SET_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
SOURCE_SET = 42007


def hover(flavour: str, alt_m: float = 10.0, **extra) -> Harness:
    """A fake that auto-arms at 0.5 s and takes off; returned once it hovers."""
    sc = {"takeoff_alt_m": alt_m, "auto": {"arm_at_s": 0.5, "takeoff": True, "mission": False}}
    sc.update(extra)
    h = Harness(flavour, sc)
    loiter = "GUIDED" if flavour == "ardupilot" else "AUTO.LOITER"
    h.run_until(lambda h: h.ap.mode.name == loiter and h.ap.takeoff_complete, 30.0)
    h.run(1.0)
    return h


def vision_from_truth(h: Harness) -> None:
    s = h.ap.vehicle.state
    h.send(mavlink.MAVLink_vision_position_estimate_message(int(h.t * 1e6), s.n_m, s.e_m, -s.u_m, 0, 0, s.yaw_rad))


# ------------------------------------------------------------------------------- streams, heartbeat

def test_ardupilot_streams_only_heartbeat_until_asked() -> None:
    h = Harness("ardupilot")
    h.run(3.0)
    kinds = {m.get_type() for _, m in h.sent} - {"STATUSTEXT"}
    assert kinds == {"HEARTBEAT"}
    hb = h.of_type("HEARTBEAT")
    assert 2 <= len(hb) <= 4
    assert hb[-1].autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb[-1].type == mavlink.MAV_TYPE_QUADROTOR
    assert hb[-1].custom_mode == 0 and hb[-1].base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb[-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED

    assert h.command(SET_INTERVAL, 33, 100_000) == MAV_RESULT_ACCEPTED
    t0 = h.t
    h.run(2.0)
    assert 19 <= len(h.of_type("GLOBAL_POSITION_INT", since=t0)) <= 21
    assert h.command(SET_INTERVAL, 33, -1) == MAV_RESULT_ACCEPTED
    t1 = h.t
    h.run(1.0)
    assert h.of_type("GLOBAL_POSITION_INT", since=t1 + 0.01) == []
    assert h.command(SET_INTERVAL, 33, 0) == MAV_RESULT_ACCEPTED  # default rate: off on Copter
    assert h.command(SET_INTERVAL, 9999, 100_000) == MAV_RESULT_FAILED


def test_px4_streams_its_default_set_unasked() -> None:
    h = Harness("px4")
    h.run(4.0)
    count = {}
    for _, m in h.sent:
        count[m.get_type()] = count.get(m.get_type(), 0) + 1
    for kind, hz in {"HEARTBEAT": 1, "SYS_STATUS": 1, "GPS_RAW_INT": 5, "ATTITUDE": 100, "LOCAL_POSITION_NED": 30,
                     "GLOBAL_POSITION_INT": 50, "EXTENDED_SYS_STATE": 5, "HOME_POSITION": 0.5}.items():
        assert count.get(kind, 0) == pytest.approx(4 * hz, rel=0.15, abs=1), kind
    hb = h.of_type("HEARTBEAT")[-1]
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.custom_mode == px4_custom_mode(4, 3)
    assert h.command(SET_INTERVAL, 0, 500_000) == MAV_RESULT_FAILED  # PX4 will not change HEARTBEAT
    ess = h.of_type("EXTENDED_SYS_STATE")[-1]
    assert ess.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_request_message_and_unknown_command_are_acked() -> None:
    h = Harness("ardupilot")
    h.run(0.5)
    n = len(h.sent)
    assert h.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242) == MAV_RESULT_ACCEPTED
    home = [m for _, m in h.sent[n:] if m.get_type() == "HOME_POSITION"]
    assert len(home) == 1 and home[0].latitude == round(47.397742 * 1e7)
    assert h.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 4242) == MAV_RESULT_UNSUPPORTED
    assert h.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == MAV_RESULT_ACCEPTED
    assert h.of_type("AUTOPILOT_VERSION")
    assert h.command(mavlink.MAV_CMD_DO_FENCE_ENABLE, 1) == MAV_RESULT_UNSUPPORTED
    assert h.command(SOURCE_SET, 7) == MAV_RESULT_DENIED
    assert Harness("px4").command(SOURCE_SET, 2) == MAV_RESULT_UNSUPPORTED


def test_ardupilot_answers_parameter_reads_by_name_px4_has_none() -> None:
    h = Harness("ardupilot", {"ardupilot": {"viso_type": 0}})
    h.run(0.2)
    for name in ("VISO_TYPE", "EK3_SRC2_POSXY", "EK3_SRC1_POSXY", "NO_SUCH_PARAM"):
        h.send(mavlink.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
    h.run(0.05)
    got = {m.param_id: m.param_value for m in h.of_type("PARAM_VALUE")}
    assert got == {"VISO_TYPE": 0.0, "EK3_SRC2_POSXY": 6.0, "EK3_SRC1_POSXY": 3.0}, got
    p = Harness("px4")
    p.send(mavlink.MAVLink_param_request_read_message(1, 1, b"VISO_TYPE", -1))
    p.run(0.05)
    assert not p.of_type("PARAM_VALUE")


# ------------------------------------------------------------------------------- arming, takeoff, modes

def test_ardupilot_arming_rules_and_guided_takeoff() -> None:
    h = Harness("ardupilot")
    h.run(0.5)
    assert h.set_mode("AUTO") == MAV_RESULT_FAILED  # no mission
    assert h.set_mode("RTL") == MAV_RESULT_ACCEPTED
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_FAILED
    assert "Arm: Mode not armable" in h.texts()
    assert h.set_mode("GUIDED") == MAV_RESULT_ACCEPTED
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 8) == MAV_RESULT_FAILED  # not armed
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED
    h.run(2.0, every=lambda h: h.send(pos_setpoint(0, 0, 5)), step_s=0.2)
    assert h.ap.vehicle.state.on_ground  # GUIDED targets do not take off by themselves
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 8) == MAV_RESULT_ACCEPTED
    h.run(1.0)
    assert h.ap.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF
    h.run_until(lambda h: h.ap.takeoff_complete, 10.0)
    h.run(2.0)
    assert h.ap.vehicle.state.u_m == pytest.approx(8.0, abs=0.6)
    assert h.ap.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == MAV_RESULT_FAILED  # not landed
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == MAV_RESULT_ACCEPTED  # forced
    h.run(3.0)
    assert h.ap.vehicle.state.on_ground


def test_px4_takeoff_then_land_and_auto_disarm() -> None:
    h = hover("px4", alt_m=6.0)
    assert h.ap.vehicle.state.u_m == pytest.approx(6.0, abs=0.7)
    assert h.ap.armed
    assert h.command(mavlink.MAV_CMD_NAV_LAND) == MAV_RESULT_ACCEPTED
    assert h.ap.mode.name == "AUTO.LAND"
    h.run_until(lambda h: not h.ap.armed, 30.0)
    assert h.ap.vehicle.state.on_ground


def test_pilot_mode_change_event_switches_immediately() -> None:
    sc = {"events": [{"t_s": 2.0, "event": "pilot_mode_change", "mode": "LOITER"},
                     {"t_s": 3.0, "event": "pilot_mode_change", "mode": "ALT_HOLD"}]}
    h = Harness("ardupilot", sc)
    h.run(2.05)
    assert h.ap.mode.name == "LOITER"
    h.run(1.0)
    assert h.ap.mode.name == "ALT_HOLD"
    h.run(1.0)
    assert h.of_type("HEARTBEAT")[-1].custom_mode == 2
    with pytest.raises(ValueError, match="not a px4 mode"):
        Harness("px4", {"events": [{"t_s": 1, "event": "pilot_mode_change", "mode": "ALT_HOLD"}]})


# ------------------------------------------------------------------------------- PX4 offboard

def test_px4_offboard_needs_a_prior_stream_and_is_left_when_it_stops() -> None:
    h = hover("px4", alt_m=5.0)
    assert h.set_mode("OFFBOARD") == MAV_RESULT_TEMPORARILY_REJECTED
    assert "Switching to Offboard is currently not available" in h.texts()
    stream = lambda h: h.send(vel_setpoint(ve=1.0))  # noqa: E731
    h.run(0.6, every=stream, step_s=0.1)
    assert h.set_mode("OFFBOARD") == MAV_RESULT_TEMPORARILY_REJECTED  # stream too young
    h.run(0.8, every=stream, step_s=0.1)
    assert h.set_mode("OFFBOARD") == MAV_RESULT_ACCEPTED
    h.run(4.0, every=stream, step_s=0.1)
    assert h.ap.mode.name == "OFFBOARD"
    assert h.ap.vehicle.state.ve_m_s == pytest.approx(1.0, abs=0.15)
    t_stop = h.t
    h.run_until(lambda h: h.ap.mode.name != "OFFBOARD", 3.0)
    assert h.t - t_stop == pytest.approx(1.0, abs=0.15)  # COM_OF_LOSS_T
    assert h.ap.mode.name == "AUTO.LOITER"
    assert "Failsafe enabled: no offboard" in h.texts(since=t_stop)


def test_px4_offboard_refused_for_a_slow_stream() -> None:
    h = hover("px4", alt_m=5.0)
    h.run(3.0, every=lambda h: h.send(vel_setpoint()), step_s=1.0)  # 1 Hz
    assert h.set_mode("OFFBOARD") == MAV_RESULT_TEMPORARILY_REJECTED


def test_px4_offboard_position_setpoint_takeoff_from_ground() -> None:
    h = Harness("px4")
    stream = lambda h: h.send(pos_setpoint(0.0, 0.0, 4.0))  # noqa: E731
    h.run(1.5, every=stream, step_s=0.1)
    assert h.set_mode("OFFBOARD") == MAV_RESULT_ACCEPTED
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED
    h.run(8.0, every=stream, step_s=0.1)
    assert h.ap.vehicle.state.u_m == pytest.approx(4.0, abs=0.5)


# ------------------------------------------------------------------------------- position loss

def test_px4_position_loss_descends_drifting_downwind() -> None:
    h = hover("px4", alt_m=10.0, wind={"e_m_s": 4.0})
    t_cut = h.t
    h.ap.gps_fail("stop")
    h.run(4.5)
    assert h.ap.mode.name == "AUTO.LOITER"
    assert h.of_type("GLOBAL_POSITION_INT", since=h.t - 0.1)
    h.run_until(lambda h: h.ap.mode.name == "AUTO.LAND", 2.0)
    assert h.t - t_cut == pytest.approx(5.25, abs=0.35)  # EKF2_NOAID_TOUT after the last fix aged out
    assert "Failsafe enabled: no local position" in h.texts()
    assert h.of_type("GPS_RAW_INT", since=t_cut + 0.05) == []  # receiver silent
    e0 = h.ap.vehicle.state.e_m
    h.run(1.0)
    assert h.of_type("GLOBAL_POSITION_INT", since=h.t - 0.5) == []  # no global position any more
    h.run_until(lambda h: not h.ap.armed, 40.0)
    assert h.ap.vehicle.state.e_m - e0 > 10.0  # no position control: drifted east with the wind


def test_px4_external_vision_keeps_position_modes() -> None:
    h = hover("px4", alt_m=8.0)
    h.run(0.5, every=vision_from_truth)
    h.ap.gps_fail("stop")
    h.run(15.0, every=vision_from_truth)
    assert h.ap.mode.name == "AUTO.LOITER"
    assert h.ap.ekf.aid.value == "extnav"
    assert h.ap.truth_record()["vision_in_use"]


# ------------------------------------------------------------------------------- ArduPilot EKF failsafe

def test_ardupilot_gps_cut_ekf_failsafe_after_measured_8_s() -> None:
    h = hover("ardupilot", alt_m=10.0)
    assert h.command(SET_INTERVAL, 24, 100_000) == MAV_RESULT_ACCEPTED
    assert h.command(SET_INTERVAL, 33, 200_000) == MAV_RESULT_ACCEPTED
    h.run(1.0)
    assert h.of_type("GPS_RAW_INT")[-1].fix_type == 6
    h.ap.gps_fail("fix_drop")
    t_cut = h.t
    h.run(0.3)
    assert h.of_type("GPS_RAW_INT", since=t_cut)[-1].fix_type == 1  # within 0.3 s
    h.run(7.2)
    assert h.ap.mode.name == "GUIDED" and "EKF variance" not in h.texts()
    h.run_until(lambda h: h.ap.mode.name == "LAND", 2.0)
    assert h.t - t_cut == pytest.approx(8.0, abs=0.3)
    texts = h.texts(since=t_cut)
    assert texts.index("EKF variance") < texts.index("EKF Failsafe: changed to LAND Mode")
    assert h.of_type("HEARTBEAT")[-1].custom_mode in (4, 9)
    h.run(1.5)
    assert h.of_type("HEARTBEAT")[-1].custom_mode == 9
    assert h.of_type("HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_CRITICAL
    gpi = h.of_type("GLOBAL_POSITION_INT", since=h.t - 1.0)
    assert len({(m.lat, m.lon) for m in gpi}) == 1  # constant-position mode: frozen
    assert h.ap.mode.name == "LAND"
    assert h.set_mode("GUIDED") == MAV_RESULT_FAILED
    assert "Mode change failed: GUIDED requires position" in h.texts()
    h.run_until(lambda h: not h.ap.armed, 30.0)


def test_ardupilot_failsafe_delay_is_a_scenario_parameter() -> None:
    h = hover("ardupilot", alt_m=5.0, ardupilot={"ekf_failsafe_delay_s": 2.0})
    t_cut = h.t
    h.ap.gps_fail("stop")
    h.run_until(lambda h: h.ap.mode.name == "LAND", 4.0)
    assert h.t - t_cut == pytest.approx(2.2, abs=0.3)


def test_ardupilot_external_nav_keeps_guided_and_follows_velocity() -> None:
    h = hover("ardupilot", alt_m=10.0)
    h.ap.gps_fail("fix_drop")
    t_cut = h.t
    assert h.command(SOURCE_SET, 2) == MAV_RESULT_ACCEPTED
    u0 = h.ap.vehicle.state.u_m
    e0 = h.ap.vehicle.state.e_m

    def companion(h: Harness) -> None:
        vision_from_truth(h)
        h.send(vel_setpoint(ve=2.0))

    h.run(20.0, every=companion, step_s=0.1)
    # A source change while the EKF aids prints no "using" text (measured on the real SITL).
    assert "EKF3 IMU0 is using external nav data" not in h.texts(since=t_cut)
    assert "EKF3 lane switch 1" in h.texts(since=t_cut)
    assert "EKF variance" not in h.texts(since=t_cut)
    assert h.ap.mode.name == "GUIDED"
    s = h.ap.vehicle.state
    assert s.e_m - e0 == pytest.approx(2.0 * 20.0, rel=0.1)
    assert abs(s.u_m - u0) < 1.0


def test_ardupilot_external_nav_needs_the_source_switch_and_4_hz() -> None:
    h = hover("ardupilot", alt_m=5.0, ardupilot={"ekf_failsafe_delay_s": 2.0})
    h.ap.gps_fail("stop")
    h.run(4.0, every=vision_from_truth, step_s=0.1)  # streaming but source set still 1 (GPS)
    assert h.ap.mode.name == "LAND"

    h = hover("ardupilot", alt_m=5.0, ardupilot={"ekf_failsafe_delay_s": 2.0})
    h.command(SOURCE_SET, 2)
    h.ap.gps_fail("stop")
    h.run(4.0, every=vision_from_truth, step_s=0.5)  # 2 Hz: not healthy
    assert h.ap.mode.name == "LAND"


def test_ardupilot_guided_velocity_timeout_stops_the_vehicle() -> None:
    h = hover("ardupilot", alt_m=5.0)
    h.send(vel_setpoint(ve=3.0))
    h.run(2.5)
    assert h.ap.vehicle.state.ve_m_s == pytest.approx(3.0, abs=0.3)
    h.run(3.0)  # GUID_TIMEOUT 3 s after the last target
    assert abs(h.ap.vehicle.state.ve_m_s) < 0.3


def test_ardupilot_ignores_unsupported_masks_and_targets_outside_guided() -> None:
    h = hover("ardupilot", alt_m=5.0)
    e0 = h.ap.vehicle.state.e_m
    h.run(3.0, every=lambda h: h.send(vel_setpoint(ve=3.0, mask=0b110111000110)), step_s=0.2)  # x ignored only
    assert abs(h.ap.vehicle.state.e_m - e0) < 0.5
    assert h.set_mode("LOITER") == MAV_RESULT_ACCEPTED
    h.run(3.0, every=lambda h: h.send(vel_setpoint(ve=3.0)), step_s=0.2)
    assert abs(h.ap.vehicle.state.e_m - e0) < 0.5
    assert h.set_mode("GUIDED") == MAV_RESULT_ACCEPTED
    h.run(3.0, every=lambda h: h.send(pos_setpoint(10.0, 0.0, 5.0)), step_s=0.2)
    h.run(6.0)
    assert h.ap.vehicle.state.e_m == pytest.approx(10.0, abs=1.0)


def test_ardupilot_guided_refused_without_position() -> None:
    h = Harness("ardupilot", {"ardupilot": {"ekf_failsafe_delay_s": 1.0}})
    h.ap.gps_fail("stop")
    h.run(2.0)
    assert h.set_mode("GUIDED") == MAV_RESULT_FAILED
    assert "Mode change failed: GUIDED requires position" in h.texts()


# ------------------------------------------------------------------------------- missions, RTL

@pytest.mark.parametrize("flavour,loiter", [("ardupilot", "LOITER"), ("px4", "AUTO.LOITER")])
def test_mission_is_flown_then_loiter_at_the_last_waypoint(flavour: str, loiter: str) -> None:
    wps = [(30.0, 0.0), (30.0, 30.0), (0.0, 30.0)]
    sc = {"takeoff_alt_m": 8, "cruise_speed_m_s": 8, "auto": {"arm_at_s": 0.5},
          "mission": [{"e_m": e, "n_m": n} for e, n in wps], "wind": {"e_m_s": 2, "gust_std_m_s": 0.5}}
    h = Harness(flavour, sc, seed=4)
    closest = [math.inf] * len(wps)
    seen_modes = set()

    def watch(h: Harness) -> None:
        s = h.ap.vehicle.state
        seen_modes.add(h.ap.mode.name)
        for i, (e, n) in enumerate(wps):
            closest[i] = min(closest[i], math.hypot(s.e_m - e, s.n_m - n))

    h.run_until(lambda h: h.ap.mode.name == loiter and h.ap.mission_done, 60.0, every=watch)
    h.run(5.0)
    assert ("AUTO" if flavour == "ardupilot" else "AUTO.MISSION") in seen_modes
    assert max(closest) < 3.0
    s = h.ap.vehicle.state
    assert math.hypot(s.e_m - 0.0, s.n_m - 30.0) < 2.0 and s.u_m == pytest.approx(8.0, abs=1.0)


def test_px4_rtl_returns_home_and_lands() -> None:
    h = hover("px4", alt_m=5.0, px4={"rtl_return_alt_m": 8.0})
    h.ap.hold_e_m, h.ap.hold_n_m = 25.0, 0.0  # move the Hold point 25 m east
    h.run(8.0)
    assert h.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == MAV_RESULT_ACCEPTED
    h.run_until(lambda h: not h.ap.armed, 60.0)
    s = h.ap.vehicle.state
    assert s.on_ground and math.hypot(s.e_m, s.n_m) < 2.0


# ------------------------------------------------------------------------------- failure kinds, link

def test_gps_fail_kinds_in_gps_raw_int() -> None:
    sc = {"events": [
        {"t_s": 1.0, "event": "gps_fail", "kind": "fix_drop"},
        {"t_s": 2.0, "event": "gps_restore"},
        {"t_s": 3.0, "event": "gps_fail", "kind": "jam", "h_acc_growth_m_s": 8.0, "sat_loss_per_s": 1.0},
        {"t_s": 8.0, "event": "gps_restore"},
        {"t_s": 9.0, "event": "gps_fail", "kind": "spoof", "offset_n_m": 100.0},
        {"t_s": 10.0, "event": "gps_fail", "kind": "stop"},
        {"t_s": 11.0, "event": "gps_restore"},
    ]}
    h = Harness("px4", sc)
    h.run(12.0)
    gps = [(t, m) for t, m in h.sent if m.get_type() == "GPS_RAW_INT"]

    def during(a: float, b: float) -> list:
        return [m for t, m in gps if a < t <= b]

    assert all(m.fix_type == 3 for m in during(0, 1.0))
    assert all(m.fix_type == 1 for m in during(1.05, 2.0))
    jam = during(3.05, 8.0)
    assert [m.eph for m in jam if m.fix_type >= 2] == sorted(m.eph for m in jam if m.fix_type >= 2)
    assert jam[0].satellites_visible > jam[-1].satellites_visible and jam[-1].fix_type == 1
    spoof = during(9.05, 10.0)
    before = during(8.5, 9.0)
    assert spoof and all(m.fix_type == 3 for m in spoof)
    assert (spoof[-1].lat - before[-1].lat) / 1e7 * 111_000 == pytest.approx(100.0, abs=3.0)
    assert during(10.05, 11.0) == []
    assert during(11.05, 12.0)


def test_spoof_ramp_drags_the_real_vehicle_away() -> None:
    h = hover("px4", alt_m=10.0)
    e0 = h.ap.vehicle.state.e_m
    h.ap.gps_fail("spoof", rate_e_m_s=0.5)
    h.run(20.0)
    s = h.ap.vehicle.state
    assert s.e_m - e0 == pytest.approx(-10.0, abs=2.0)  # truth went west
    assert abs(h.ap.ekf.est_e_m - h.ap.hold_e_m) < 1.0  # while the estimate holds the point
    assert h.ap.mode.name == "AUTO.LOITER"  # nothing noticed


def test_link_drop_silences_both_directions() -> None:
    h = Harness("px4", {"events": [{"t_s": 2.0, "event": "link_drop", "duration_s": 3.0}]})
    h.run(2.5)
    n = len(h.sent)
    assert h.ap.link_down
    h.send(mavlink.MAVLink_command_long_message(1, 1, SET_INTERVAL, 0, 33, -1, 0, 0, 0, 0, 0))
    h.run(2.0)
    assert len(h.sent) == n
    h.run(1.0)
    assert not h.ap.link_down and len(h.sent) > n
    assert h.of_type("GLOBAL_POSITION_INT", since=h.t - 0.5)  # the command sent during the drop was lost


def test_same_seed_replays_exactly() -> None:
    sc = {"takeoff_alt_m": 5, "auto": {"arm_at_s": 0.5, "mission": False}, "wind": {"e_m_s": 2, "gust_std_m_s": 1.0}}
    a, b, c = Harness("px4", sc, seed=7), Harness("px4", sc, seed=7), Harness("px4", sc, seed=8)
    for h in (a, b, c):
        h.run(15.0)
    assert a.ap.truth_record() == b.ap.truth_record()
    assert a.ap.truth_record() != c.ap.truth_record()


def test_truth_record_fields() -> None:
    rec = Harness("ardupilot").ap.truth_record()
    for key in ("t_s", "x_e_m", "y_n_m", "z_u_m", "lat_deg", "lon_deg", "alt_m", "vel_e_m_s", "vel_n_m_s",
                "vel_u_m_s", "roll_rad", "pitch_rad", "yaw_rad", "mode", "armed", "gps", "vision_in_use"):
        assert key in rec


def test_global_int_setpoint_odometry_and_command_int() -> None:
    h = hover("ardupilot", alt_m=6.0)
    target = h.ap.ltp.to_lla(15.0, -10.0, 0.0)
    sp = mavlink.MAVLink_set_position_target_global_int_message(
        0, 1, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 3576,
        int(target.lat_deg * 1e7), int(target.lon_deg * 1e7), 9.0, 0, 0, 0, 0, 0, 0, 0, 0)
    h.send(sp)
    h.run(15.0)
    s = h.ap.vehicle.state
    assert (s.e_m, s.n_m, s.u_m) == (pytest.approx(15.0, abs=1.0), pytest.approx(-10.0, abs=1.0), pytest.approx(9.0, abs=0.7))

    def odometry(h: Harness) -> None:
        st = h.ap.vehicle.state
        h.send(mavlink.MAVLink_odometry_message(
            int(h.t * 1e6), mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD, st.n_m, st.e_m, -st.u_m,
            [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [float("nan")] * 21, [float("nan")] * 21, 0, 0, 100))

    cmd_int = mavlink.MAVLink_command_int_message(1, 1, 0, 42007, 0, 0, 2, 0, 0, 0, 0, 0, 0)
    h.send(cmd_int)
    h.run(0.1)
    assert h.of_type("COMMAND_ACK")[-1].command == 42007 and h.of_type("COMMAND_ACK")[-1].result == MAV_RESULT_ACCEPTED
    h.ap.gps_fail("stop")
    h.run(12.0, every=odometry, step_s=0.1)
    assert h.ap.mode.name == "GUIDED" and h.ap.ekf.aid.value == "extnav"


# ------------------------------------------------------------------------------- terrain, rangefinder

@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_the_rangefinder_measures_the_height_above_the_shared_terrain(flavour: str) -> None:
    """Over a relief the DISTANCE_SENSOR (downward, cm, min/max) is the range to the same height
    field the camera renderer draws; the barometric height stays relative to home; without
    a rangefinder nothing is sent."""
    from fake_autopilot.core import FakeAutopilot
    from fake_autopilot.scenario import parse_scenario
    from fake_autopilot.terrain_link import Rangefinder, Terrain

    terrain = Terrain(1, 30.0)
    sc = parse_scenario({"takeoff_alt_m": 40, "cruise_speed_m_s": 8, "auto": {"arm_at_s": 0.5},
                         "mission": [{"e_m": 150.0, "n_m": 0.0}]})
    h = Harness(flavour, None)
    h.ap = FakeAutopilot(flavour, sc, terrain=terrain, rangefinder=Rangefinder(0.2, 100.0))
    bare = Harness(flavour, None)
    if flavour == "ardupilot":
        for x in (h, bare):
            assert x.command(SET_INTERVAL, 132, 100_000) == MAV_RESULT_ACCEPTED
    pairs: list[tuple[float, float, float]] = []
    seen = [0]

    def watch(x: Harness) -> None:
        # one physics step per advance: the state now is the one the last messages were made from
        new = [m for _, m in x.sent[seen[0]:] if m.get_type() == "DISTANCE_SENSOR"]
        seen[0] = len(x.sent)
        st = x.ap.vehicle.state
        if new and st.u_m > 20.0 and abs(st.roll_rad) < 0.03 and abs(st.pitch_rad) < 0.03:
            agl = st.u_m - terrain.height_m(st.e_m, st.n_m)
            # a tilt of a rad moves the hit agl * a sideways, where slopes reach 0.5
            pairs.append((new[-1].current_distance / 100.0, agl, 0.08 + 0.5 * agl * max(abs(st.roll_rad), abs(st.pitch_rad))))

    h.run_until(lambda x: x.ap.mission_done, 60.0, every=watch, step_s=h.ap.dt_s)
    bare.run(3.0)
    assert not bare.of_type("DISTANCE_SENSOR")
    ds = h.of_type("DISTANCE_SENSOR", since=10.0)
    assert len(ds) > 20
    m = ds[-1]
    assert m.orientation == mavlink.MAV_SENSOR_ROTATION_PITCH_270
    assert (m.min_distance, m.max_distance) == (20, 10000)
    # level and above 20 m: the reading is the true height above that terrain (not u_m)
    assert len(pairs) >= 5
    bad = [p for p in pairs if abs(p[0] - p[1]) >= p[2]]
    assert not bad, (len(pairs), bad[:5])
    assert max(abs(r - h.ap.vehicle.state.u_m) for r, _, _ in pairs[-3:]) > 1.0  # not the baro height
    s = h.ap.vehicle.state
    ground = terrain.height_m(s.e_m, s.n_m)
    assert abs(ground) > 1.0  # the vehicle really is over a slope, not at the home ground height
    assert h.ap.truth_record()["ground_u_m"] == pytest.approx(ground, abs=1e-3)


# ------------------------------------------------------------------------------- measured on the real ArduCopter SITL

def test_ardupilot_sends_lat_lon_0_before_its_first_fix() -> None:
    """ArduCopter SITL: GLOBAL_POSITION_INT with lat = lon = 0 until the first fix (10 s there),
    no HOME_POSITION and no LOCAL_POSITION_NED; PX4 sends no global position instead."""
    h = Harness("ardupilot", {"ardupilot": {"first_fix_s": 10.0}}, wait_first_fix=False)
    for mid in (24, 32, 33):
        assert h.command(SET_INTERVAL, mid, 100_000) == MAV_RESULT_ACCEPTED
    h.run(9.5)
    gpi = h.of_type("GLOBAL_POSITION_INT")
    assert len(gpi) >= 80 and all(m.lat == 0 and m.lon == 0 for m in gpi), gpi[:2]
    assert not h.of_type("LOCAL_POSITION_NED") and not h.of_type("HOME_POSITION")
    raw = h.of_type("GPS_RAW_INT")
    assert raw and all(m.fix_type <= 1 and m.lat == 0 and m.lon == 0 for m in raw)
    assert h.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242) == MAV_RESULT_FAILED  # no home yet
    assert h.set_mode("GUIDED") == MAV_RESULT_FAILED
    h.run(1.0)
    assert h.ap.home_set
    last = h.of_type("GLOBAL_POSITION_INT")[-1]
    assert last.lat == pytest.approx(47.397742e7, abs=100) and last.lon == pytest.approx(8.545594e7, abs=100)
    assert h.of_type("GPS_RAW_INT")[-1].fix_type == 6
    p = Harness("px4", wait_first_fix=False)
    p.run(0.5)
    assert all(m.lat != 0 for m in p.of_type("GLOBAL_POSITION_INT"))


def _ardupilot_on_vision(alt_m: float = 20.0, **ardupilot) -> Harness:
    """Hovering in GUIDED after a GPS cut, source set 2, vision streaming from the truth."""
    h = hover("ardupilot", alt_m=alt_m, ardupilot=ardupilot)
    h.ap.gps_fail("fix_drop")
    h.run(0.5)
    assert h.command(SOURCE_SET, 2) == MAV_RESULT_ACCEPTED
    h.run(5.0, every=vision_from_truth, step_s=0.1)
    assert h.ap.ekf.aid.value == "extnav" and h.ap.mode.name == "GUIDED"
    return h


def test_ardupilot_lane_switch_texts_after_the_source_set_switch() -> None:
    h = hover("ardupilot", alt_m=10.0)
    t0 = h.t
    assert h.command(SOURCE_SET, 2) == MAV_RESULT_ACCEPTED
    h.run(30.0, every=vision_from_truth, step_s=0.02)
    got = [(round(t - t0, 2), m.severity, m.text) for t, m in h.sent if t >= t0 and m.get_type() == "STATUSTEXT"]
    lanes = [(t, sev, txt) for t, sev, txt in got if "lane switch" in txt or "primary changed" in txt]
    # 60 ms after the switch, back 0.2 s later, the pair again 14 s later (real ArduCopter SITL).
    assert [txt for _, _, txt in lanes[:4]] == ["EKF3 lane switch 1", "EKF primary changed:1",
                                                "EKF3 lane switch 0", "EKF primary changed:0"], got
    assert lanes[0][0] == pytest.approx(0.06, abs=0.03) and lanes[2][0] == pytest.approx(0.26, abs=0.03)
    assert lanes[0][1] == mavlink.MAV_SEVERITY_CRITICAL and lanes[1][1] == mavlink.MAV_SEVERITY_WARNING
    assert len(lanes) == 12 and lanes[4][0] == pytest.approx(14.06, abs=0.03), lanes
    assert "EKF3 IMU0 is using external nav data" not in [txt for _, _, txt in got]
    n = len(lanes)
    assert h.command(SOURCE_SET, 2) == MAV_RESULT_ACCEPTED  # no change: no new pair
    h.run(1.0)
    assert len([m for m in h.texts(since=h.t - 1.0) if "lane switch" in m]) == 0 and n == 12


def test_ardupilot_stopped_aiding_then_using_external_nav() -> None:
    """EKF3 prints "using external nav data" when aiding starts: after a GPS cut it stops
    aiding 15 s later (measured), and the vision that comes after that starts it again."""
    h = hover("ardupilot", alt_m=20.0, ardupilot={"ekf_failsafe_delay_s": 30.0})
    h.ap.gps_fail("fix_drop")
    t_cut = h.t
    h.run(14.5)
    assert "EKF3 IMU0 stopped aiding" not in h.texts(since=t_cut)
    h.run(1.0)
    assert {"EKF3 IMU0 stopped aiding", "EKF3 IMU1 stopped aiding"} <= set(h.texts(since=t_cut))
    t1 = h.t
    assert h.command(SOURCE_SET, 2) == MAV_RESULT_ACCEPTED
    h.run(3.0, every=vision_from_truth, step_s=0.1)
    assert "EKF3 IMU0 is using external nav data" in h.texts(since=t1)


def test_ardupilot_land_on_source_set_2_without_vision_runs_off_and_does_not_disarm() -> None:
    """Measured on ArduCopter SITL: with source set 2 selected and the vision stopping, LAND
    ran off at 10-13 m/s while descending, touched down hundreds of metres away and did not
    disarm within 4-5 minutes."""
    h = _ardupilot_on_vision(alt_m=30.0)
    s = h.ap.vehicle.state
    e0, n0 = s.e_m, s.n_m
    assert h.set_mode("LAND") == MAV_RESULT_ACCEPTED  # and the vision stops
    speeds: list[float] = []

    def watch(h: Harness) -> None:
        speeds.append(math.hypot(h.ap.vehicle.state.ve_m_s, h.ap.vehicle.state.vn_m_s))

    h.run_until(lambda h: h.ap.vehicle.state.on_ground, 60.0, every=watch, step_s=0.1)
    s = h.ap.vehicle.state
    assert 10.0 <= max(speeds) <= 13.0, max(speeds)
    assert math.hypot(s.e_m - e0, s.n_m - n0) > 200.0
    h.run(60.0)
    assert h.ap.armed and h.ap.mode.name == "LAND"
    # The land detector never fired: EXTENDED_SYS_STATE goes on saying LANDING.
    assert h.ap.landed_state == mavlink.MAV_LANDED_STATE_LANDING
    assert "EKF variance" in h.texts()


def test_ardupilot_land_after_switching_back_to_source_set_1_lands_near_and_disarms() -> None:
    """The daemon's hand-back: SET_EKF_SOURCE_SET 1 before LAND. ArduPilot then lands as with
    no companion (the EKF failsafe's constant-position mode) near where it was, and disarms."""
    h = _ardupilot_on_vision()
    s = h.ap.vehicle.state
    e0, n0 = s.e_m, s.n_m
    assert h.command(SOURCE_SET, 1) == MAV_RESULT_ACCEPTED
    assert h.set_mode("LAND") == MAV_RESULT_ACCEPTED
    h.run_until(lambda h: not h.ap.armed, 90.0)
    s = h.ap.vehicle.state
    assert math.hypot(s.e_m - e0, s.n_m - n0) < 10.0
    assert h.ap.ekf.runoff is None


def test_ardupilot_runoff_is_a_scenario_parameter() -> None:
    h = _ardupilot_on_vision(extnav_runoff_m_s=0.0)
    s = h.ap.vehicle.state
    e0, n0 = s.e_m, s.n_m
    assert h.set_mode("LAND") == MAV_RESULT_ACCEPTED
    h.run_until(lambda h: not h.ap.armed, 90.0)
    s = h.ap.vehicle.state
    assert math.hypot(s.e_m - e0, s.n_m - n0) < 10.0


def test_messages_are_routed_between_the_companion_and_a_ground_station_link() -> None:
    """Both real autopilots forward the companion's HEARTBEAT and VISION_POSITION_ESTIMATE to
    the ground station's link (measured), and ArduPilot's MAVLink_routing forwards broadcast
    messages to every other link: a ground station's HEARTBEAT reaches the companion."""
    from fake_autopilot.core import LINK_GCS, Routed

    companion = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    ground = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def from_(enc, msg):
        return enc.decode(bytearray(msg.pack(enc)))

    for flavour in ("ardupilot", "px4"):
        h = Harness(flavour)
        h.ap.gcs_link = True
        hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                               0, 0, 0, 3)
        gcs_hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
        h.ap.handle(from_(companion, hb))
        h.ap.handle(from_(companion, mavlink.MAVLink_vision_position_estimate_message(1, 0, 0, 0, 0, 0, 0)))
        h.ap.handle(from_(companion, cmd_long(mavlink.MAV_CMD_REQUEST_MESSAGE, 148)))  # for the autopilot
        h.ap.handle(from_(ground, gcs_hb), LINK_GCS)
        h.ap.handle(from_(ground, cmd_long(mavlink.MAV_CMD_DO_SET_MODE, 1, 99)), LINK_GCS)
        h.run(1.1)
        to_gcs = h.ap.take_gcs()
        routed = [(m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for m in to_gcs if isinstance(m, Routed)]
        assert routed == [("HEARTBEAT", 1, 191), ("VISION_POSITION_ESTIMATE", 1, 191)], (flavour, routed)
        own = [m.get_type() for m in to_gcs if not isinstance(m, Routed)]
        assert "HEARTBEAT" in own and "COMMAND_ACK" in own, own
        # The forwarded bytes are the sender's: they decode to its ids.
        back = mavlink.MAVLink(None).decode(bytearray(to_gcs[0].buf))
        assert (back.get_srcSystem(), back.get_srcComponent(), back.type) == (1, 191, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
        to_companion = [m for _, m in h.sent]
        assert [(m.get_type(), m.get_srcSystem()) for m in to_companion if isinstance(m, Routed)] == [("HEARTBEAT", 255)]
        acks = [m for m in to_companion if not isinstance(m, Routed) and m.get_type() == "COMMAND_ACK"]
        # The ground station's command is answered on its link only.
        assert [a.command for a in acks] == [mavlink.MAV_CMD_REQUEST_MESSAGE], acks
        # A command for the ground station, from the companion, goes there (its route is known).
        h.ap.handle(from_(companion, cmd_long(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, target=(255, 190))))
        h.run(0.1)
        assert [m.get_type() for m in h.ap.take_gcs() if isinstance(m, Routed)] == ["COMMAND_LONG"]
    # Without a ground-station link nothing is routed (and nothing queued for one).
    h = Harness("ardupilot")
    h.ap.handle(from_(companion, mavlink.MAVLink_vision_position_estimate_message(1, 0, 0, 0, 0, 0, 0)))
    h.run(0.5)
    assert h.ap.take_gcs() == [] and not any(isinstance(m, Routed) for _, m in h.sent)


def test_attitude_rates_are_body_rates_as_the_gyros_give() -> None:
    """ATTITUDE's rollspeed/pitchspeed/yawspeed are body rates (ArduPilot sends its gyros, PX4
    vehicle_angular_velocity): in a banked, pitched turn the daemon's yaw rate from them,
    (q sin(roll) + r cos(roll)) / cos(pitch), is the yaw angle's rate. The fake sent the Euler
    rates until 2026-12-17 (the daemon's heading integral over-turned by 1/cos(pitch))."""
    import math
    h = hover("px4", alt_m=10.0)
    s = h.ap.vehicle.state
    s.roll_rad, s.pitch_rad = 0.3, -0.35
    s.roll_rate_rad_s, s.pitch_rate_rad_s, s.yaw_rate_rad_s = 0.0, 0.0, 0.2
    m = h.ap._msg_attitude()
    euler = (m.pitchspeed * math.sin(m.roll) + m.yawspeed * math.cos(m.roll)) / math.cos(m.pitch)
    assert euler == pytest.approx(0.2, rel=0.01)
    assert m.yawspeed == pytest.approx(0.2 * math.cos(0.3) * math.cos(0.35), rel=0.01)
