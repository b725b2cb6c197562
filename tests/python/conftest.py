"""Shared fixtures of the Python tests of `homeward inspect` and the `homeward` package."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "tests" / "data" / "demo-record"


def homeward_bin() -> str:
    b = os.environ.get("HOMEWARD_BIN") or str(ROOT / "target" / "debug" / "homeward")
    if not Path(b).exists():
        pytest.skip(f"no homeward binary at {b} (set HOMEWARD_BIN)")
    return b


@pytest.fixture
def cli():
    """Runs `homeward ARGS...` and returns its stdout (fails on a non-zero exit)."""

    def run(*args, stdin=None):
        p = subprocess.run(
            [homeward_bin(), *map(str, args)],
            input=stdin,
            capture_output=True,
            text=True,
            timeout=120,
            cwd=ROOT,
        )
        assert p.returncode == 0, p.stderr
        return p.stdout

    return run


@pytest.fixture
def demo_record():
    return DEMO


def chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None
