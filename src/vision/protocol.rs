//! The SITL camera stream, wire format version 1 (`sitl/README-camera.md`, "Stream
//! protocol"): a 64-byte little-endian header, then `payload_len` bytes of pixels. No IO
//! here: bytes in, frames out ([`StreamDecoder`]); the socket lives in [`super::source`].

use thiserror::Error;

/// `HWCF`.
pub const MAGIC: [u8; 4] = *b"HWCF";
/// The only version understood.
pub const VERSION: u16 = 1;
/// Bytes of the fields this reader knows.
pub const HEADER_LEN: usize = 64;
/// Largest payload accepted (a 4096 x 4096 BGR frame): protects against a corrupt length.
pub const MAX_PAYLOAD: usize = 4096 * 4096 * 3;

/// Pixel formats of the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// 1 byte per pixel.
    Gray8,
    /// 3 bytes per pixel, blue first.
    Bgr8,
}

impl PixelFormat {
    /// Bytes per pixel.
    pub fn channels(self) -> usize {
        match self {
            Self::Gray8 => 1,
            Self::Bgr8 => 3,
        }
    }
}

/// A decoded frame header.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameHeader {
    /// Exposure mid-time, microseconds since autopilot boot (MAVLink `time_boot_ms` base).
    pub timestamp_us: u64,
    /// Sequence number; a gap means frames were dropped.
    pub seq: u32,
    /// Width, px.
    pub width: u16,
    /// Height, px.
    pub height: u16,
    /// Pixel format.
    pub format: PixelFormat,
    /// Total header length on the wire (>= 64; extra bytes are skipped).
    pub header_len: u16,
    /// Pixel bytes that follow the header.
    pub payload_len: u32,
    /// Intrinsics as sent, px: fx, fy, cx, cy.
    pub intrinsics_px: [f32; 4],
    /// Radial distortion k1, k2.
    pub k1_k2: [f32; 2],
    /// Exposure time, microseconds.
    pub exposure_us: u32,
}

/// A header that cannot be right.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ProtocolError {
    /// The first four bytes are not `HWCF`.
    #[error("bad magic {found:02x?} (expected \"HWCF\")")]
    BadMagic {
        /// What was there.
        found: [u8; 4],
    },
    /// Another protocol version.
    #[error("unsupported version {version} (this reader speaks {VERSION})")]
    Version {
        /// The version field.
        version: u16,
    },
    /// `header_len` below 64.
    #[error("header_len {header_len} < {HEADER_LEN}")]
    HeaderLen {
        /// The field.
        header_len: u16,
    },
    /// Unknown `pixel_format`.
    #[error("unknown pixel_format {format}")]
    Format {
        /// The field.
        format: u8,
    },
    /// `stride` / `payload_len` do not match the size and format.
    #[error(
        "inconsistent stride {stride} / payload_len {payload_len} for {width}x{height} format {format}"
    )]
    Inconsistent {
        /// Width field.
        width: u16,
        /// Height field.
        height: u16,
        /// Format field.
        format: u8,
        /// Stride field.
        stride: u16,
        /// Payload length field.
        payload_len: u32,
    },
}

fn u16_at(b: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([b[o], b[o + 1]])
}
fn u32_at(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}
fn f32_at(b: &[u8], o: usize) -> f32 {
    f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}

impl FrameHeader {
    /// Decodes the first 64 bytes of a frame (`buf.len() >= 64`).
    pub fn parse(buf: &[u8; HEADER_LEN]) -> Result<Self, ProtocolError> {
        let magic = [buf[0], buf[1], buf[2], buf[3]];
        if magic != MAGIC {
            return Err(ProtocolError::BadMagic { found: magic });
        }
        let version = u16_at(buf, 4);
        if version != VERSION {
            return Err(ProtocolError::Version { version });
        }
        let header_len = u16_at(buf, 6);
        if usize::from(header_len) < HEADER_LEN {
            return Err(ProtocolError::HeaderLen { header_len });
        }
        let fmt = buf[24];
        let format = match fmt {
            1 => PixelFormat::Gray8,
            2 => PixelFormat::Bgr8,
            f => return Err(ProtocolError::Format { format: f }),
        };
        let width = u16_at(buf, 20);
        let height = u16_at(buf, 22);
        let stride = u16_at(buf, 26);
        let payload_len = u32_at(buf, 28);
        let want_stride = usize::from(width) * format.channels();
        if width == 0
            || height == 0
            || usize::from(stride) != want_stride
            || payload_len as usize != want_stride * usize::from(height)
            || payload_len as usize > MAX_PAYLOAD
        {
            return Err(ProtocolError::Inconsistent {
                width,
                height,
                format: fmt,
                stride,
                payload_len,
            });
        }
        let mut ts = [0u8; 8];
        ts.copy_from_slice(&buf[8..16]);
        Ok(Self {
            timestamp_us: u64::from_le_bytes(ts),
            seq: u32_at(buf, 16),
            width,
            height,
            format,
            header_len,
            payload_len,
            intrinsics_px: [
                f32_at(buf, 32),
                f32_at(buf, 36),
                f32_at(buf, 40),
                f32_at(buf, 44),
            ],
            k1_k2: [f32_at(buf, 48), f32_at(buf, 52)],
            exposure_us: u32_at(buf, 56),
        })
    }

    /// Encodes (for tests and fakes): the exact inverse of [`FrameHeader::parse`] for a
    /// 64-byte header.
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[0..4].copy_from_slice(&MAGIC);
        b[4..6].copy_from_slice(&VERSION.to_le_bytes());
        b[6..8].copy_from_slice(&self.header_len.to_le_bytes());
        b[8..16].copy_from_slice(&self.timestamp_us.to_le_bytes());
        b[16..20].copy_from_slice(&self.seq.to_le_bytes());
        b[20..22].copy_from_slice(&self.width.to_le_bytes());
        b[22..24].copy_from_slice(&self.height.to_le_bytes());
        b[24] = match self.format {
            PixelFormat::Gray8 => 1,
            PixelFormat::Bgr8 => 2,
        };
        let stride = (usize::from(self.width) * self.format.channels()) as u16;
        b[26..28].copy_from_slice(&stride.to_le_bytes());
        b[28..32].copy_from_slice(&self.payload_len.to_le_bytes());
        for (i, v) in self
            .intrinsics_px
            .iter()
            .chain(self.k1_k2.iter())
            .enumerate()
        {
            b[32 + 4 * i..36 + 4 * i].copy_from_slice(&v.to_le_bytes());
        }
        b[56..60].copy_from_slice(&self.exposure_us.to_le_bytes());
        b
    }
}

/// One frame off the stream.
#[derive(Debug, Clone, PartialEq)]
pub struct RawFrame {
    /// Its header.
    pub header: FrameHeader,
    /// `payload_len` bytes, row-major, top row first.
    pub pixels: Vec<u8>,
}

/// Incremental decoder: feed bytes in any chunking, take whole frames out. After a corrupt
/// header it scans forward for the next `HWCF` (and counts the resync).
#[derive(Debug, Default)]
pub struct StreamDecoder {
    buf: Vec<u8>,
    /// Header errors seen (each one made the decoder resynchronise).
    pub errors: u64,
    /// The latest of them, at most [`RECENT_ERRORS`] (a stream of garbage must not grow
    /// the decoder's memory).
    pub recent_errors: std::collections::VecDeque<ProtocolError>,
}

/// Header errors kept by [`StreamDecoder`] for reports.
pub const RECENT_ERRORS: usize = 8;

impl StreamDecoder {
    /// A decoder at the start of a stream.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends bytes read from the socket.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes buffered but not yet decoded.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// The next whole frame, if the buffer holds one.
    pub fn next_frame(&mut self) -> Option<RawFrame> {
        loop {
            if self.buf.len() < HEADER_LEN {
                return None;
            }
            let mut h = [0u8; HEADER_LEN];
            h.copy_from_slice(&self.buf[..HEADER_LEN]);
            match FrameHeader::parse(&h) {
                Ok(header) => {
                    let start = usize::from(header.header_len);
                    let end = start + header.payload_len as usize;
                    if self.buf.len() < end {
                        return None;
                    }
                    let pixels = self.buf[start..end].to_vec();
                    self.buf.drain(..end);
                    return Some(RawFrame { header, pixels });
                }
                Err(e) => {
                    self.errors += 1;
                    if self.recent_errors.len() == RECENT_ERRORS {
                        self.recent_errors.pop_front();
                    }
                    self.recent_errors.push_back(e);
                    // Resynchronise on the next magic after this position.
                    let next = self.buf[1..]
                        .windows(4)
                        .position(|w| w == MAGIC)
                        .map(|p| p + 1);
                    match next {
                        Some(p) => {
                            self.buf.drain(..p);
                        }
                        None => {
                            let keep = self.buf.len().min(3);
                            let cut = self.buf.len() - keep;
                            self.buf.drain(..cut);
                            return None;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(seq: u32, w: u16, h: u16) -> FrameHeader {
        FrameHeader {
            timestamp_us: 100_000_000 + u64::from(seq) * 50_000,
            seq,
            width: w,
            height: h,
            format: PixelFormat::Gray8,
            header_len: 64,
            payload_len: u32::from(w) * u32::from(h),
            intrinsics_px: [320.0, 320.0, 319.5, 239.5],
            k1_k2: [0.0, 0.0],
            exposure_us: 5000,
        }
    }

    fn frame_bytes(seq: u32) -> Vec<u8> {
        let h = header(seq, 8, 4);
        let mut b = h.encode().to_vec();
        b.extend((0..32u8).map(|i| i.wrapping_add(seq as u8)));
        b
    }

    #[test]
    fn python_reference_header_decodes() {
        // struct.pack("<4sHHQIHHBBHIffffffII", b"HWCF", 1, 64, 100600000, 12, 640, 480, 1, 0,
        //             640, 307200, 320.0, 320.0, 319.5, 239.5, 0.0, 0.0, 5000, 0)
        let mut b = Vec::new();
        b.extend_from_slice(b"HWCF");
        b.extend_from_slice(&1u16.to_le_bytes());
        b.extend_from_slice(&64u16.to_le_bytes());
        b.extend_from_slice(&100_600_000u64.to_le_bytes());
        b.extend_from_slice(&12u32.to_le_bytes());
        b.extend_from_slice(&640u16.to_le_bytes());
        b.extend_from_slice(&480u16.to_le_bytes());
        b.extend_from_slice(&[1, 0]);
        b.extend_from_slice(&640u16.to_le_bytes());
        b.extend_from_slice(&307_200u32.to_le_bytes());
        for f in [320.0f32, 320.0, 319.5, 239.5, 0.0, 0.0] {
            b.extend_from_slice(&f.to_le_bytes());
        }
        b.extend_from_slice(&5000u32.to_le_bytes());
        b.extend_from_slice(&0u32.to_le_bytes());
        let h = FrameHeader::parse(b.as_slice().try_into().unwrap()).unwrap();
        assert_eq!(h.timestamp_us, 100_600_000);
        assert_eq!(h.seq, 12);
        assert_eq!(
            (h.width, h.height, h.format),
            (640, 480, PixelFormat::Gray8)
        );
        assert_eq!(h.intrinsics_px, [320.0, 320.0, 319.5, 239.5]);
        assert_eq!(h.exposure_us, 5000);
        assert_eq!(h.encode().as_slice(), b.as_slice());
    }

    #[test]
    fn bad_headers_are_refused_by_field() {
        let good = header(1, 8, 4).encode();
        let mut b = good;
        b[0] = b'X';
        assert!(matches!(
            FrameHeader::parse(&b),
            Err(ProtocolError::BadMagic { .. })
        ));
        let mut b = good;
        b[4] = 2;
        assert_eq!(
            FrameHeader::parse(&b),
            Err(ProtocolError::Version { version: 2 })
        );
        let mut b = good;
        b[24] = 7;
        assert_eq!(
            FrameHeader::parse(&b),
            Err(ProtocolError::Format { format: 7 })
        );
        let mut b = good;
        b[28] = 33;
        assert!(matches!(
            FrameHeader::parse(&b),
            Err(ProtocolError::Inconsistent { .. })
        ));
    }

    #[test]
    fn every_chunk_size_gives_the_same_frames_and_a_frame_behind_garbage_is_found() {
        let mut stream = Vec::new();
        stream.extend(frame_bytes(0));
        stream.extend(b"garbage HW no magic here");
        stream.extend(frame_bytes(1));
        // A longer header (future fields) must be skipped.
        let mut h = header(2, 8, 4);
        h.header_len = 72;
        stream.extend(h.encode());
        stream.extend([0xEEu8; 8]);
        stream.extend((0..32u8).map(|i| i.wrapping_add(2)));
        for chunk in 1..=stream.len() {
            let mut d = StreamDecoder::new();
            let mut got = Vec::new();
            for c in stream.chunks(chunk) {
                d.push(c);
                while let Some(f) = d.next_frame() {
                    got.push(f);
                }
            }
            let seqs: Vec<u32> = got.iter().map(|f| f.header.seq).collect();
            assert_eq!(seqs, vec![0, 1, 2], "chunk {chunk}");
            for f in &got {
                let s = f.header.seq as u8;
                assert_eq!(
                    f.pixels,
                    (0..32u8).map(|i| i.wrapping_add(s)).collect::<Vec<_>>()
                );
            }
            assert!(d.errors > 0, "chunk {chunk}: the garbage was not noticed");
            assert_eq!(d.pending(), 0);
        }
    }

    #[test]
    fn a_stream_of_garbage_keeps_the_decoder_small() {
        // Before, every bad header was kept: a garbage stream grew the error list forever.
        let mut d = StreamDecoder::new();
        let mut junk = Vec::new();
        for i in 0..20_000u32 {
            junk.extend_from_slice(&MAGIC);
            junk.extend_from_slice(&i.to_le_bytes());
            junk.extend_from_slice(&[0xff; 24]);
        }
        for chunk in junk.chunks(4096) {
            d.push(chunk);
            while d.next_frame().is_some() {}
        }
        assert!(d.errors >= 10_000, "{}", d.errors);
        assert!(d.recent_errors.len() <= RECENT_ERRORS);
        assert!(d.pending() < 4096 + HEADER_LEN, "{}", d.pending());
    }
}
