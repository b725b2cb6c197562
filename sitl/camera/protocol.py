"""Camera frame stream wire format, version 1 (see README-camera.md, "Stream protocol").

Every frame on the TCP stream is a 64-byte little-endian header followed by
``payload_len`` bytes of pixels (row-major, top row first, no row padding).

====== ==== ======= =====================================================
offset size type    field
====== ==== ======= =====================================================
0      4    char[4] magic ``b"HWCF"``
4      2    u16     version (1)
6      2    u16     header_len (64; readers skip bytes beyond the fields they know)
8      8    u64     timestamp_us: exposure mid-time, µs on the autopilot boot time base
16     4    u32     seq: frame sequence number (0, 1, 2 ...; a gap = dropped frames)
20     2    u16     width (px)
22     2    u16     height (px)
24     1    u8      pixel_format: 1 = GRAY8, 2 = BGR8
25     1    u8      flags (0; reserved)
26     2    u16     stride (bytes per row = width * channels)
28     4    u32     payload_len (bytes = stride * height)
32     4    f32     fx (px)
36     4    f32     fy (px)
40     4    f32     cx (px, pixel centres at integer coordinates)
44     4    f32     cy (px)
48     4    f32     k1 (radial distortion, OpenCV model, normalised coords)
52     4    f32     k2
56     4    u32     exposure_us (exposure time of this frame)
60     4    u32     reserved (0)
====== ==== ======= =====================================================
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

MAGIC = b"HWCF"
VERSION = 1
HEADER_FMT = "<4sHHQIHHBBHIffffffII"
HEADER_LEN = struct.calcsize(HEADER_FMT)
assert HEADER_LEN == 64
PIXEL_GRAY8 = 1
PIXEL_BGR8 = 2
CHANNELS = {PIXEL_GRAY8: 1, PIXEL_BGR8: 3}


class ProtocolError(ValueError):
    """Malformed frame header."""


@dataclass(frozen=True)
class FrameHeader:
    """Decoded frame header (see module docstring for units)."""

    timestamp_us: int
    seq: int
    width: int
    height: int
    pixel_format: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float
    k2: float
    exposure_us: int
    payload_len: int = 0
    stride: int = 0
    version: int = VERSION
    header_len: int = HEADER_LEN
    flags: int = 0

    @property
    def channels(self) -> int:
        return CHANNELS[self.pixel_format]

    def pack(self) -> bytes:
        """Encode (payload_len and stride are derived from width/height/format)."""
        ch = CHANNELS[self.pixel_format]
        stride = self.width * ch
        return struct.pack(HEADER_FMT, MAGIC, VERSION, HEADER_LEN, self.timestamp_us, self.seq & 0xFFFFFFFF,
                           self.width, self.height, self.pixel_format, 0, stride, stride * self.height,
                           self.fx, self.fy, self.cx, self.cy, self.k1, self.k2,
                           min(self.exposure_us, 0xFFFFFFFF), 0)


def unpack_header(buf: bytes) -> FrameHeader:
    """Decode the first 64 bytes of a frame; raises ProtocolError if invalid."""
    if len(buf) < HEADER_LEN:
        raise ProtocolError(f"need {HEADER_LEN} header bytes, got {len(buf)}")
    (magic, version, header_len, ts, seq, w, h, fmt, flags, stride, plen,
     fx, fy, cx, cy, k1, k2, exp_us, _res) = struct.unpack(HEADER_FMT, buf[:HEADER_LEN])
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r}")
    if version != VERSION:
        raise ProtocolError(f"unsupported version {version}")
    if header_len < HEADER_LEN:
        raise ProtocolError(f"header_len {header_len} < {HEADER_LEN}")
    if fmt not in CHANNELS:
        raise ProtocolError(f"unknown pixel_format {fmt}")
    if stride != w * CHANNELS[fmt] or plen != stride * h:
        raise ProtocolError(f"inconsistent stride/payload_len ({stride}, {plen}) for {w}x{h} format {fmt}")
    return FrameHeader(ts, seq, w, h, fmt, fx, fy, cx, cy, k1, k2, exp_us, plen, stride, version, header_len, flags)
