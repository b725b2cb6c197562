"""Shared helpers for the fake-autopilot tests.

- ``Harness`` drives ``FakeAutopilot`` in simulation time (no sockets, no sleeping).
- ``FakeProcess`` + ``Client`` run ``sitl/fake_autopilot.py`` as a subprocess on a free UDP
  port and talk to it with pymavlink, as a companion computer would. The ``fake`` fixture
  starts them and always kills them afterwards; every fake also gets ``--duration-s`` as a
  safety net so a leaked process ends by itself.
"""

from __future__ import annotations

import faulthandler
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import pytest

os.environ.setdefault("MAVLINK20", "1")
REPO = Path(__file__).resolve().parents[2]
SITL = REPO / "sitl"
if str(SITL) not in sys.path:
    sys.path.insert(0, str(SITL))

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from fake_autopilot.core import FakeAutopilot  # noqa: E402
from fake_autopilot.scenario import Scenario, parse_scenario  # noqa: E402

FAKE_SAFETY_DURATION_S = 60.0
"""Every subprocess fake exits by itself after this long."""

_WIRE = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def wire(msg: Any) -> Any:
    """Pack and decode a message so it carries a header (source ids), as received ones do."""
    return _WIRE.decode(bytearray(msg.pack(_WIRE)))


def cmd_long(command: int, *params: float, target: tuple[int, int] = (1, 1)) -> Any:
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target[0], target[1], command, 0, *p)


def vel_setpoint(ve: float = 0.0, vn: float = 0.0, vu: float = 0.0, mask: int = 3527, frame: int = 1) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED velocity target (east/north/up in, NED on the wire)."""
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, 0, 0, 0, vn, ve, -vu, 0, 0, 0, 0, 0
    )


def pos_setpoint(e: float, n: float, u: float, mask: int = 3576, frame: int = 1) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED position target (east/north/up in, NED on the wire)."""
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, n, e, -u, 0, 0, 0, 0, 0, 0, 0, 0
    )


class Harness:
    """Drives a FakeAutopilot in simulation time and records what it sends."""

    def __init__(self, flavour: str, scenario: Optional[Scenario | dict] = None, seed: int = 0,
                 wait_first_fix: bool = True) -> None:
        if isinstance(scenario, dict):
            scenario = parse_scenario(scenario)
        self.ap = FakeAutopilot(flavour, scenario or Scenario(), seed=seed)
        self.sent: list[tuple[float, Any]] = []
        self._now = 0.0
        if wait_first_fix:
            # ArduPilot's receiver has its first fix ardupilot.first_fix_s after boot: most
            # tests start from there (the time before it is tested on its own).
            while not self.ap.home_set and self._now < self.ap.rules.first_fix_s + 1.0:
                self.run(0.05)

    @property
    def t(self) -> float:
        return self.ap.t_s

    def run(self, seconds: float, every: Optional[Callable[["Harness"], None]] = None, step_s: float = 0.05) -> None:
        """Advance ``seconds`` of simulation; ``every`` is called each ``step_s`` (e.g. to stream)."""
        end = self._now + seconds
        while self._now < end - 1e-9:
            self._now = min(end, self._now + step_s)
            if every is not None:
                every(self)
            for m in self.ap.advance(self._now):
                self.sent.append((self.ap.t_s, m))

    def run_until(self, pred: Callable[["Harness"], bool], timeout_s: float, every=None, step_s: float = 0.05) -> float:
        """Advance until ``pred`` holds; returns the simulation time; fails after ``timeout_s``."""
        end = self._now + timeout_s
        while self._now < end:
            self.run(step_s, every, step_s)
            if pred(self):
                return self.ap.t_s
        raise AssertionError(f"condition not reached within {timeout_s} s of simulation (t={self.ap.t_s:.2f})")

    def send(self, msg: Any) -> None:
        self.ap.handle(wire(msg))

    def command(self, command: int, *params: float) -> int:
        """Send a COMMAND_LONG and return the COMMAND_ACK result."""
        n = len(self.sent)
        self.send(cmd_long(command, *params))
        self.run(0.02)
        acks = [m for _, m in self.sent[n:] if m.get_type() == "COMMAND_ACK" and m.command == command]
        assert len(acks) == 1, f"expected one COMMAND_ACK for {command}, got {acks}"
        return acks[0].result

    def set_mode(self, name: str) -> int:
        """DO_SET_MODE to a mode by name, encoded as the flavour expects."""
        m = self.ap.rules.mode(name)
        if self.ap.flavour == "px4":
            main, sub = self.ap.rules.custom_to_set_mode_params(m.custom_mode)
            return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, main, sub)
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, m.custom_mode)

    def of_type(self, kind: str, since: float = -1.0) -> list[Any]:
        return [m for t, m in self.sent if t >= since and m.get_type() == kind]

    def texts(self, since: float = -1.0) -> list[str]:
        return [m.text for m in self.of_type("STATUSTEXT", since)]


# ------------------------------------------------------------------------ subprocess helpers

class Client:
    """A pymavlink endpoint the fake sends to (udpin on a free port), like a companion."""

    def __init__(self) -> None:
        self.conn = mavutil.mavlink_connection(
            "udpin:127.0.0.1:0", source_system=255, source_component=190, dialect="ardupilotmega"
        )
        self.port: int = self.conn.port.getsockname()[1]
        self.log: list[tuple[float, Any]] = []
        """Every message received, with its arrival time (monotonic)."""
        self._cursor = 0
        """Index in ``log`` of the first message not yet consumed."""

    def _read(self, timeout_s: float) -> None:
        """Receive for up to ``timeout_s`` into ``log``."""
        deadline = time.monotonic() + timeout_s
        while True:
            m = self.conn.recv_msg()
            if m is not None:
                if m.get_type() != "BAD_DATA":
                    self.log.append((time.monotonic(), m))
                continue
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            select.select([self.conn.port], [], [], min(0.02, remaining))

    def pump(self, timeout_s: float) -> list[Any]:
        """Receive for up to ``timeout_s``; returns (and consumes) every message not consumed yet."""
        self._read(timeout_s)
        new = [m for _, m in self.log[self._cursor:]]
        self._cursor = len(self.log)
        return new

    def wait_for(self, pred: Callable[[Any], bool], timeout_s: float, what: str) -> Any:
        """First not-yet-consumed message satisfying ``pred`` within ``timeout_s``; messages after
        it stay available to the next call. Fails naming ``what``."""
        deadline = time.monotonic() + timeout_s
        while True:
            while self._cursor < len(self.log):
                m = self.log[self._cursor][1]
                self._cursor += 1
                if pred(m):
                    return m
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
            self._read(min(0.05, remaining))

    def send(self, msg: Any) -> None:
        self.conn.mav.send(msg)

    def command(self, command: int, *params: float, timeout_s: float = 3.0) -> int:
        """COMMAND_LONG to (1, 1); returns the COMMAND_ACK result."""
        self.send(cmd_long(command, *params))
        ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s,
                            f"COMMAND_ACK for command {command}")
        return ack.result

    def heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))

    def close(self) -> None:
        self.conn.close()


class FakeProcess:
    """``sitl/fake_autopilot.py`` as a subprocess; always stop it (``stop`` is idempotent)."""

    def __init__(self, tmp: Path, flavour: str, port: int, scenario: Optional[dict], extra: list[str]) -> None:
        self.log_path = tmp / f"fake-{flavour}-{port}.log"
        args = [sys.executable, str(SITL / "fake_autopilot.py"), "--flavour", flavour,
                "--mavlink", f"udpout:127.0.0.1:{port}", "--duration-s", str(FAKE_SAFETY_DURATION_S)]
        if scenario is not None:
            sc_path = tmp / f"scenario-{port}.json"
            sc_path.write_text(json.dumps(scenario), encoding="utf-8")
            args += ["--scenario", str(sc_path)]
        args += extra
        self._logf = open(self.log_path, "w", encoding="utf-8")
        self.proc = subprocess.Popen(args, stdout=self._logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def stop(self, timeout_s: float = 5.0) -> Optional[int]:
        """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if not self._logf.closed:
            self._logf.close()
        return self.proc.returncode

    def output(self) -> str:
        if not self._logf.closed:
            self._logf.flush()
        return self.log_path.read_text(encoding="utf-8", errors="replace")


@pytest.fixture
def fake(tmp_path: Path) -> Iterator[Callable[..., tuple[FakeProcess, Client]]]:
    """Factory: ``proc, client = fake("px4", scenario_dict, extra_args)``; waits for the first
    HEARTBEAT; cleans up whatever happens."""
    started: list[tuple[FakeProcess, Client]] = []

    def start(flavour: str, scenario: Optional[dict] = None, extra: Optional[list[str]] = None,
              wait_heartbeat: bool = True) -> tuple[FakeProcess, Client]:
        client = Client()
        proc = FakeProcess(tmp_path, flavour, client.port, scenario, list(extra or []))
        started.append((proc, client))
        if wait_heartbeat:
            try:
                client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 10.0, "first HEARTBEAT")
            except AssertionError:
                proc.stop()
                raise AssertionError("fake did not come up; its output:\n" + proc.output()) from None
            client.heartbeat()  # what a companion does; it also tells a udpin fake where we are
        return proc, client

    yield start
    for proc, client in started:
        proc.stop()
        client.close()


@pytest.fixture(autouse=True)
def _hang_guard(request: pytest.FixtureRequest) -> Iterator[None]:
    """In the fake-autopilot tests: dump tracebacks and abort if one test hangs for 120 s
    (the fakes themselves exit after FAKE_SAFETY_DURATION_S). Other tests here are left alone."""
    mine = request.node.module.__name__.startswith("test_fake_autopilot")
    if mine:
        faulthandler.dump_traceback_later(120, exit=True)
    yield
    if mine:
        faulthandler.cancel_dump_traceback_later()


# ------------------------------------------------------------------------ flight stories

@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Any:
    """Under a failing flight test: the story of each flight the test flew (the daemon's
    decisions and the truth's end), so that a CI log alone says why it went wrong."""
    import homing_run

    if call.when == "setup":
        item.stash[_RESULTS_BEFORE] = list(homing_run.RECENT_RESULTS)
    report = yield
    if call.when == "call" and report.failed:
        before = item.stash.get(_RESULTS_BEFORE, [])
        mine = [r for r in homing_run.RECENT_RESULTS if all(r is not b for b in before)]
        for n, r in enumerate(mine, 1):
            try:
                report.sections.append((f"flight {n} of {len(mine)}", r.story()))
            except Exception as e:  # a story must never hide the failure itself
                report.sections.append((f"flight {n}", f"(no story: {e!r})"))
    return report


_RESULTS_BEFORE = pytest.StashKey[list]()
