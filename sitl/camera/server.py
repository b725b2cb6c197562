"""TCP frame server: streams framed camera images to one client on 127.0.0.1.

The daemon connects as a client. One client at a time: a new connection
replaces (closes) the previous one. Frames are queued (a few at most, oldest
dropped when the client is slow) and sent by a background thread, so a slow,
stuck or vanished client never blocks or crashes the renderer; a send error
or timeout just drops that client.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections import deque

log = logging.getLogger("camera.server")


class FrameServer:
    """Listen on ``host:port`` (port 0 = ephemeral; see :attr:`port`) and send published frames."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1", queue_frames: int = 3,
                 send_timeout_s: float = 2.0, delay_s: float = 0.0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(4)
        self.sock.settimeout(0.2)
        self.port: int = self.sock.getsockname()[1]
        self.send_timeout_s = send_timeout_s
        # Each frame is held this long after it is published (a camera's delivery latency).
        self.delay_s = max(0.0, delay_s)
        self._client: socket.socket | None = None
        self._queue: deque[tuple[float, bytes]] = deque(maxlen=max(1, queue_frames))
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self.stats = {"clients": 0, "disconnects": 0, "frames_sent": 0, "frames_dropped": 0}
        self._threads = [threading.Thread(target=self._accept_loop, name="cam-accept", daemon=True),
                         threading.Thread(target=self._send_loop, name="cam-send", daemon=True)]

    def start(self) -> "FrameServer":
        for t in self._threads:
            t.start()
        return self

    @property
    def has_client(self) -> bool:
        with self._cv:
            return self._client is not None

    def wait_client(self, timeout_s: float) -> bool:
        """Block until a client is connected (or timeout)."""
        with self._cv:
            return self._cv.wait_for(lambda: self._client is not None or self._stop.is_set(), timeout_s) \
                and self._client is not None

    def publish(self, frame_bytes: bytes, since_ns: int | None = None) -> bool:
        """Queue one complete frame (header + payload) for the current client; False if no client.
        It is sent ``delay_s`` after ``since_ns`` (host monotonic ns; default now): a camera's
        latency counts from its exposure, not from the end of the rendering."""
        with self._cv:
            if self._client is None:
                return False
            if len(self._queue) == self._queue.maxlen:
                self.stats["frames_dropped"] += 1
            since_s = time.monotonic() if since_ns is None else since_ns / 1e9
            self._queue.append((since_s + self.delay_s, frame_bytes))
            self._cv.notify_all()
            return True

    def close(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
            c, self._client = self._client, None
        if c is not None:
            _close(c)
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=2.0)
        self.sock.close()

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, addr = self.sock.accept()
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(self.send_timeout_s)
            with self._cv:
                old, self._client = self._client, conn
                self._queue.clear()
                self.stats["clients"] += 1
                self._cv.notify_all()
            if old is not None:
                log.info("new camera client %s:%d replaces the previous one", *addr)
                _close(old)
            else:
                log.info("camera client connected from %s:%d", *addr)

    def _send_loop(self) -> None:
        while not self._stop.is_set():
            with self._cv:
                self._cv.wait_for(lambda: (self._queue and self._client is not None) or self._stop.is_set(), 0.2)
                if self._stop.is_set() or not self._queue or self._client is None:
                    continue
                due, _ = self._queue[0]
                if due > time.monotonic():
                    self._cv.wait(due - time.monotonic())
                    continue
                _, data = self._queue.popleft()
                conn = self._client
            try:
                conn.sendall(data)
                self.stats["frames_sent"] += 1
            except OSError as e:  # BrokenPipe, ConnectionReset, timeout, closed by replacement
                with self._cv:
                    if self._client is conn:
                        self._client = None
                        self._queue.clear()
                        self.stats["disconnects"] += 1
                        log.info("camera client gone (%s); waiting for a new one", e.__class__.__name__)
                _close(conn)


def _close(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass
