"""Tiny client for the camera frame stream (used by the tests; handy for manual checks).

Usage::

    python3 -m sitl.camera.client --port 5610 --count 20 --out /tmp/frames

prints one JSON line per received frame header and optionally writes PNGs.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time

import numpy as np

from .protocol import HEADER_LEN, FrameHeader, ProtocolError, unpack_header


class FrameClient:
    """Connect to the renderer's TCP stream on 127.0.0.1 and read frames."""

    def __init__(self, port: int, host: str = "127.0.0.1", timeout_s: float = 5.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self.sock: socket.socket | None = None

    def connect(self, retry_for_s: float = 0.0) -> "FrameClient":
        """Connect, retrying for up to ``retry_for_s`` seconds (e.g. while the server starts)."""
        deadline = time.monotonic() + retry_for_s
        while True:
            try:
                s = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
                s.settimeout(self.timeout_s)
                self.sock = s
                return self
            except OSError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.05)

    def _recv_exact(self, n: int) -> bytes:
        assert self.sock is not None, "not connected"
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        while got < n:
            k = self.sock.recv_into(view[got:], n - got)
            if k == 0:
                raise ConnectionError("camera stream closed by the server")
            got += k
        return bytes(buf)

    def recv_frame(self) -> tuple[FrameHeader, np.ndarray]:
        """Read one frame: (header, image uint8 (H, W) or (H, W, 3)). Raises on timeout / bad data."""
        head = self._recv_exact(HEADER_LEN)
        hdr = unpack_header(head)
        if hdr.header_len > HEADER_LEN:
            self._recv_exact(hdr.header_len - HEADER_LEN)  # newer minor fields: skip
        payload = self._recv_exact(hdr.payload_len)
        img = np.frombuffer(payload, np.uint8)
        shape = (hdr.height, hdr.width) if hdr.channels == 1 else (hdr.height, hdr.width, hdr.channels)
        return hdr, img.reshape(shape)

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.close()
            finally:
                self.sock = None

    def __enter__(self) -> "FrameClient":
        if self.sock is None:
            self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Read frames from the SITL camera stream.")
    ap.add_argument("--port", type=int, default=5610)
    ap.add_argument("--count", type=int, default=10, help="frames to read (0 = forever)")
    ap.add_argument("--timeout-s", type=float, default=5.0)
    ap.add_argument("--out", help="directory to write <seq>.png into")
    a = ap.parse_args(argv)
    if a.out:
        os.makedirs(a.out, exist_ok=True)
    c = FrameClient(a.port, timeout_s=a.timeout_s).connect(retry_for_s=a.timeout_s)
    n = 0
    try:
        while a.count == 0 or n < a.count:
            hdr, img = c.recv_frame()
            print(json.dumps({"seq": hdr.seq, "timestamp_us": hdr.timestamp_us, "width": hdr.width,
                              "height": hdr.height, "pixel_format": hdr.pixel_format, "fx": hdr.fx, "fy": hdr.fy,
                              "cx": hdr.cx, "cy": hdr.cy, "k1": hdr.k1, "k2": hdr.k2,
                              "exposure_us": hdr.exposure_us, "mean_dn": round(float(img.mean()), 2)}), flush=True)
            if a.out:
                import cv2
                cv2.imwrite(os.path.join(a.out, f"{hdr.seq:06d}.png"), img)
            n += 1
    except (ConnectionError, ProtocolError, socket.timeout) as e:
        print(f"stream ended: {e}", file=sys.stderr)
        return 1
    finally:
        c.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
