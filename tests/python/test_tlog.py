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
