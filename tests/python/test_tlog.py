"""The flight record's telemetry log opens in pymavlink (what MAVProxy and MAVExplorer use)
with the message counts the daemon reported (`summary.json`)."""

import collections
import json

import pytest

mavutil = pytest.importorskip("pymavlink.mavutil")


def replay_counts(path):
    m = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    c = collections.Counter()
    while True:
        msg = m.recv_match()
        if msg is None:
            return c
        c[msg.get_type()] += 1


def test_the_tlog_replays_with_the_daemons_counts(demo_record, cli):
    got = replay_counts(demo_record / "telemetry.tlog")
    summary = json.loads((demo_record / "summary.json").read_text())["tlog"]
    want = collections.Counter(summary["received"]) + collections.Counter(summary["sent"])
    assert "BAD_DATA" not in got
    assert got == want
    assert sum(got.values()) == summary["frames"] > 20000
    # And inspect counts the same.
    s = json.loads(cli("inspect", demo_record, "--json"))
    assert s["tlog_messages"] == dict(got)
    # The daemon's own frames are there too: its heartbeat and its setpoints.
    assert summary["sent"]["HEARTBEAT"] > 50 and summary["sent"]["SET_POSITION_TARGET_LOCAL_NED"] > 500


def test_a_cut_tlog_replays_up_to_the_cut(demo_record, tmp_path, cli):
    b = (demo_record / "telemetry.tlog").read_bytes()
    cut = tmp_path / "telemetry.tlog"
    cut.write_bytes(b[: len(b) // 2 + 5])
    got = replay_counts(cut)
    assert 10000 < sum(got.values()) < 12500


def test_a_udpin_flight_logs_every_frame_of_the_pinned_link(tmp_path):
    """A short SITL flight on the daemon's udpin link (pinned to the autopilot's address,
    `src/daemon/udp_pinned.rs`), the daemon killed and restarted mid-flight, then a takeover,
    and a forger sending HEARTBEATs from another address: the restarted daemon's folder
    holds the whole map (the one loaded from disk first), its telemetry log every frame
    received from the autopilot and sent by the daemon, pymavlink counts what the daemon
    counted, and the forgeries (dropped before parsing) are not in it."""
    import os
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    binary = Path(os.environ.get("HOMEWARD_BIN") or root / "target" / "debug" / "homeward")
    if not binary.exists():
        pytest.skip(f"no homeward binary at {binary} (set HOMEWARD_BIN)")
    sys.path.insert(0, str(root / "sitl"))
    from homing_run import Flight, fly, short_scenario

    r = fly(Flight("px4", short_scenario(14.0), duration_s=22.0, transport="udp", binary=binary,
                   restart_daemon_at_s=8.0, forge_heartbeat_at_s=16.5), tmp_path)
    assert r.daemon_exit_codes == [-9, 0], r.daemon_exit_codes
    assert r.first(event="homing_started"), [e["event"] for e in r.events]
    assert any("another address" in e["text"] for e in r.all(event="warning"))  # the forger was heard
    killed, record = sorted((tmp_path / "state" / "flights").glob("flight-*"))
    assert not (killed / "summary.json").exists()
    # The map: loaded from disk after the restart, recorded first, then the new keyframes.
    loaded = next(e["loaded"] for e in r.events if e["event"] == "map" and e.get("loaded"))
    ns = [json.loads(l)["n"] for l in (record / "keyframes.jsonl").read_text().splitlines()]
    # (without the loaded map the folder would start at n = loaded + 1)
    assert loaded >= 1 and ns == list(range(1, len(ns) + 1)) and len(ns) > loaded, (loaded, ns)
    # The SITL harness's map reader gives the same points from the record (the package) as
    # from map.jsonl (by hand), the map loaded at the restart included.
    import math

    import homing_bench

    by_hand = homing_bench.read_map(tmp_path / "state", package=False)
    assert len(by_hand) > loaded + 1
    try:
        import homeward  # noqa: F401
    except ImportError:
        pass  # scripts/test.sh installs it before these tests
    else:
        with_package = homing_bench.read_map(tmp_path / "state", package=True)
        assert len(with_package) == len(by_hand)
        assert max(math.dist(a, b) for a, b in zip(with_package, by_hand)) < 1e-9
    # The telemetry log of the restarted daemon's folder.
    summary = json.loads((record / "summary.json").read_text())["tlog"]
    assert (record / "telemetry.tlog").stat().st_size > 100_000
    got = replay_counts(record / "telemetry.tlog")
    assert "BAD_DATA" not in got
    assert got == collections.Counter(summary["received"]) + collections.Counter(summary["sent"])
    assert sum(got.values()) == summary["frames"] > 3000 and summary["dropped"] == 0
    assert summary["received"]["HEARTBEAT"] > 10 and summary["received"]["GLOBAL_POSITION_INT"] > 100
    assert summary["sent"]["HEARTBEAT"] > 10 and summary["sent"]["SET_POSITION_TARGET_LOCAL_NED"] > 50
    # The forged HEARTBEATs (PX4 POSCTL) came from another address: none is in the log.
    m = mavutil.mavlink_connection(str(record / "telemetry.tlog"), dialect="ardupilotmega")
    modes = set()
    while (msg := m.recv_match(type="HEARTBEAT")) is not None:
        if msg.get_srcComponent() == 1:
            modes.add(msg.custom_mode)
    assert modes and (3 << 16) not in modes, modes
