"""IO shell: the MAVLink connection and the ground-truth sinks.

Nothing here knows about flight rules; ``core.FakeAutopilot`` does. Read errors are sorted as in
the project's style: "nothing to read" is silent, a corrupt frame is a rate-limited warning, an
OS error on the socket is fatal (raised to the caller, which exits non-zero).
"""

from __future__ import annotations

import json
import logging
import socket
import time
from pathlib import Path
from typing import Any, Callable, Optional

from pymavlink import mavutil  # the package __init__ has set MAVLINK20 before this import

log = logging.getLogger("fake_autopilot.link")

ALLOWED_PREFIXES = ("udpout:", "udpin:", "udp:", "tcp:", "tcpin:", "udpbcast:")


def check_mavlink_url(url: str) -> None:
    """Raise ValueError unless ``url`` is a pymavlink UDP/TCP connection string."""
    if not url.startswith(ALLOWED_PREFIXES) or url.count(":") < 2:
        raise ValueError(
            f"--mavlink {url!r}: expected a pymavlink connection string such as "
            "udpout:127.0.0.1:14540 or udpin:127.0.0.1:14540"
        )


class MavlinkLink:
    """One pymavlink connection (MAVLink 2, ardupilotmega dialect)."""

    def __init__(self, url: str, sysid: int, compid: int, signing_key: Optional[bytes] = None) -> None:
        check_mavlink_url(url)
        self.url = url
        self.conn = mavutil.mavlink_connection(
            url, source_system=sysid, source_component=compid, dialect="ardupilotmega", autoreconnect=True
        )
        if signing_key is not None:
            # As ArduPilot with a key set: everything sent is signed; unsigned or badly signed
            # messages are dropped.
            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
        self._bad_frames = 0
        self._last_bad_warn_s = 0.0

    def fileno(self) -> Optional[int]:
        """Socket to wait on, if the connection has one."""
        port = getattr(self.conn, "port", None)
        try:
            return port.fileno() if port is not None else None
        except (OSError, AttributeError):
            return None

    def receive(self, max_messages: int = 500) -> list[Any]:
        """All messages waiting now (at most ``max_messages``)."""
        out: list[Any] = []
        for _ in range(max_messages):
            msg = self.conn.recv_msg()
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                self._bad_frames += 1
                now = time.monotonic()
                if now - self._last_bad_warn_s > 5.0:
                    log.warning("corrupt MAVLink data received (%d so far)", self._bad_frames)
                    self._last_bad_warn_s = now
                continue
            out.append(msg)
        return out

    def send(self, messages: list[Any]) -> None:
        """Send messages in order; a routed one (``core.Routed``) goes out as the bytes it came
        in with (the sender's ids and signature), as an autopilot forwards it."""
        for m in messages:
            buf = getattr(m, "buf", None)
            if isinstance(buf, bytes):
                self.conn.write(buf)
            else:
                self.conn.mav.send(m)

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # closing is best effort
            pass


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); raises ValueError naming the option."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--truth-udp {text!r}: expected HOST:PORT, e.g. 127.0.0.1:15000")
    return host, int(port)


class TruthSinks:
    """Writes ground-truth records: JSON lines to a file and/or JSON datagrams over UDP."""

    def __init__(
        self,
        log_path: Optional[str],
        log_hz: float,
        udp_addr: Optional[tuple[str, int]],
        udp_hz: float,
    ) -> None:
        self._file = open(Path(log_path), "w", encoding="utf-8", buffering=1) if log_path else None
        self._log_period_s = 1.0 / log_hz
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if udp_addr else None
        self._udp_addr = udp_addr
        self._udp_period_s = 1.0 / udp_hz
        self._next_log_s = 0.0
        self._next_udp_s = 0.0

    @property
    def active(self) -> bool:
        return self._file is not None or self._udp is not None

    def maybe_emit(self, t_s: float, record: Callable[[], dict[str, Any]]) -> None:
        """Emit to whichever sink is due at simulation time ``t_s``."""
        due_log = self._file is not None and t_s + 1e-9 >= self._next_log_s
        due_udp = self._udp is not None and t_s + 1e-9 >= self._next_udp_s
        if not (due_log or due_udp):
            return
        line = json.dumps(record(), separators=(",", ":"))
        if due_log:
            assert self._file is not None
            self._file.write(line + "\n")
            self._next_log_s = max(self._next_log_s + self._log_period_s, t_s)
        if due_udp:
            assert self._udp is not None and self._udp_addr is not None
            try:
                self._udp.sendto(line.encode("utf-8"), self._udp_addr)
            except OSError:
                pass  # nobody listening yet: truth datagrams are best effort
            self._next_udp_s = max(self._next_udp_s + self._udp_period_s, t_s)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._udp is not None:
            self._udp.close()
            self._udp = None
