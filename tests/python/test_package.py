"""The Python package `homeward` against the command line: each call gives what the CLI
gives (`inspect --json`, `plan`, `study --json`)."""

import json
import math

import numpy as np
import pytest

homeward = pytest.importorskip("homeward", reason="the wheel is not installed (bash scripts/test.sh builds it)")


def test_flight_reads_the_record_as_the_cli_summarizes_it(cli, demo_record):
    f = homeward.Flight(demo_record)
    cli_summary = json.loads(cli("inspect", demo_record, "--json"))
    assert f.summary == cli_summary
    assert f.summary["outcome"] == "arrived" and f.version == 1
    assert f.estimates.shape[1] == 6 and f.estimates.dtype == np.float64
    assert len(f.estimates) == sum(1 for _ in open(demo_record / "estimates.jsonl"))
    assert f.fixes.shape == (cli_summary["fixes"], 6)
    assert f.keyframes.shape == (cli_summary["keyframes"], 6)
    assert len(f.gps) > 1000 and np.all(np.isfinite(f.gps))
    # The estimate at the end of the homing is near home, as the summary says.
    assert math.isclose(np.hypot(*f.estimates[-1, 1:3]), cli_summary["home_error_m"])
    assert sum(f.tlog_counts.values()) == cli_summary["tlog_frames"]
    assert f.notes == []


def test_the_exports_equal_the_cli_files(cli, demo_record, tmp_path):
    f = homeward.Flight(demo_record)
    cli("inspect", demo_record, "--geojson", tmp_path / "a.geojson", "--kml", tmp_path / "a.kml")
    assert f.geojson() == json.loads((tmp_path / "a.geojson").read_text())
    assert f.kml() == (tmp_path / "a.kml").read_text()
    assert "<svg" in f.html()


def test_a_bad_path_raises_oserror(tmp_path):
    with pytest.raises(OSError, match="neither a flight record folder"):
        homeward.Flight(tmp_path)


REQ = {"keyframes": [[0, 0], [-50, 0], [-50, 10], [50, 10], [50, 100]], "position": [0, 100], "alpha_deg": 2.86}


def test_plan_answers_as_the_service(cli):
    lines = [REQ, {**REQ, "strategy": "paper"}, {**REQ, "alpha_deg": 95}, {"keyframes": []}]
    answers = [json.loads(l) for l in cli("plan", stdin="".join(json.dumps(r) + "\n" for r in lines)).splitlines()]
    assert [homeward.plan(r) for r in lines] == answers
    assert answers[0]["leg"] == "shortcut"
    assert "error" in answers[2]
    assert homeward.plan(json.dumps(REQ)) == answers[0]
    assert homeward.plan(REQ, strategy="paper") == answers[1]


def test_every_recorded_request_replans_to_the_leg_flown(demo_record):
    f = homeward.Flight(demo_record)
    assert len(f.plans) >= 2
    for p in f.plans:
        a = homeward.plan(p["request"])
        assert "error" not in a, a
        assert a["case"] == p["answer"]["case"]


@pytest.mark.parametrize("args", [dict(graphs=20, runs=5, seed=3), dict(graphs=10, runs=4, alpha_deg=5, strategy="paper", family="mission")])
def test_study_equals_study_json(cli, args):
    flags = []
    for k, v in args.items():
        flags += ["--" + k.replace("_", "-"), str(v)]
    want = json.loads(cli("study", *flags, "--json").strip().splitlines()[-1])
    got = homeward.study(**args)
    for d in (want, got):
        d.pop("wall_s", None)
        d.pop("threads", None)
    assert got == want


def test_study_names_a_bad_argument():
    with pytest.raises(ValueError, match="vertices"):
        homeward.study(vertices=1)
    with pytest.raises(ValueError, match="colour: unknown argument"):
        homeward.study(colour="red")
