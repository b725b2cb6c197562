"""`homeward inspect --html` in a real headless browser (Debian's Chromium): the report
renders offline, its console shows no error, its elements are there. The screenshot goes to
target/inspect-report.png, and with HOMEWARD_UPDATE_SCREENSHOT=1 to docs/img/inspect-report.png
(the README's)."""

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from conftest import ROOT, chromium

FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run"]


def run_chromium(*args):
    exe = chromium()
    if exe is None:
        pytest.skip("no chromium (scripts/setup.sh installs it)")
    return subprocess.run(
        [exe, *FLAGS, *args], capture_output=True, text=True, timeout=120
    )


def console_lines(stderr: str):
    return [l for l in stderr.splitlines() if ":CONSOLE" in l]


def test_the_console_check_catches_an_error(tmp_path):
    # The check below must be able to fail: a page with an error shows it.
    bad = tmp_path / "bad.html"
    bad.write_text("<html><body><script>console.error('x'); nothing();</script></body></html>")
    p = run_chromium("--enable-logging=stderr", "--v=0", "--dump-dom", bad.as_uri())
    assert any("nothing is not defined" in l for l in console_lines(p.stderr)), p.stderr


def test_the_report_renders_without_console_errors(cli, demo_record, tmp_path):
    html = tmp_path / "report.html"
    cli("inspect", demo_record.relative_to(ROOT), "--html", html)
    text = html.read_text()
    # Self-contained: nothing is fetched.
    assert not re.search(r'(src|href)="(https?:)?//', text)
    p = run_chromium(
        "--enable-logging=stderr", "--v=0", "--virtual-time-budget=3000", "--dump-dom", html.as_uri()
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert console_lines(p.stderr) == [], console_lines(p.stderr)
    dom = p.stdout
    assert 'data-ready="1"' in dom  # the zoom/pan script ran to its end
    for element in (
        'id="map"', 'id="mapped-path"', 'id="gps-track"', 'id="estimate-track"', 'id="keyframes"',
        'id="fixes"', 'class="sigma3"', 'class="drift"', 'id="home"', 'id="touchdown"',
        'id="scale-bar"', 'id="timeline"', 'id="plot-distance"', 'id="plot-height"',
        'id="plot-speed"', 'id="plot-estimate"', 'id="plot-corrections"', 'id="plot-planning"',
    ):
        assert element in dom, element
    shot = ROOT / "target" / "inspect-report.png"
    shot.parent.mkdir(parents=True, exist_ok=True)
    p = run_chromium("--hide-scrollbars", "--window-size=1100,2000", f"--screenshot={shot}", html.as_uri())
    assert p.returncode == 0 and shot.stat().st_size > 10_000
    if os.environ.get("HOMEWARD_UPDATE_SCREENSHOT") == "1":
        shutil.copy(shot, ROOT / "docs" / "img" / "inspect-report.png")
