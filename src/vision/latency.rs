//! A live camera's delivery latency, measured (`homeward camera-latency`).
//!
//! A live frame (`device:`, `gst:`) is stamped with the host time it was read, less
//! `camera.latency_ms`; the pose looked up for it must be the exposure's. This module
//! measures how far the stamps are from the exposure on a source that writes its exposure
//! time into the image: the **time strip** of the SITL renderer's raw camera stream
//! (`python3 sitl/camera_renderer.py --raw-tcp-port P --raw-stamp`, sitl/README-camera.md):
//!
//! * rows 0-7: the 64 bits of the exposure instant, nanoseconds of the host's
//!   `CLOCK_MONOTONIC` (the clock `std::time::Instant` reads on Linux), most significant
//!   first; bit `i` fills columns `[i w / 64, (i + 1) w / 64)`, white = 1, black = 0;
//! * rows 8-15: the same bits inverted (a frame without a strip is told apart).
//!
//! For a real camera, film a monotonic clock shown on a screen (docs/vision.md, "A real
//! camera device"); this code is for the SITL device path, where the truth is known.

use std::time::Duration;

use opencv::core::{Mat, Rect};
use opencv::prelude::*;

use super::VisionError;
use super::source::FrameSource;

/// Bits in the strip.
const BITS: i32 = 64;
/// Rows of one band (the value, then its inverse).
const BAND_ROWS: i32 = 8;
/// Grey levels by which a bit and its inverse must differ.
const MIN_CONTRAST: f64 = 64.0;

/// The host's `CLOCK_MONOTONIC`, nanoseconds.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec.max(0) as u64) * 1_000_000_000 + ts.tv_nsec.max(0) as u64
}

/// The exposure instant written in a frame's time strip, if it has one (8-bit grey).
pub fn decode_strip(image: &Mat) -> Result<Option<u64>, VisionError> {
    let (w, h) = (image.cols(), image.rows());
    if w < 2 * BITS || h < 2 * BAND_ROWS || image.channels() != 1 {
        return Ok(None);
    }
    let mut value = 0u64;
    for i in 0..BITS {
        let (x0, x1) = (i * w / BITS, (i + 1) * w / BITS);
        // The inner part of the cell: a blurred or scaled edge does not count.
        let inset = ((x1 - x0) / 4).min(2);
        let cell = |row0: i32| -> Result<f64, VisionError> {
            let roi = Mat::roi(
                image,
                Rect::new(x0 + inset, row0 + 2, (x1 - x0 - 2 * inset).max(1), 4),
            )?;
            Ok(opencv::core::mean_def(&roi)?[0])
        };
        let (bit, inverse) = (cell(0)?, cell(BAND_ROWS)?);
        if (bit - inverse).abs() < MIN_CONTRAST {
            return Ok(None);
        }
        value = (value << 1) | u64::from(bit > inverse);
    }
    Ok(Some(value))
}

/// What a measurement found; times in milliseconds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LatencyReport {
    /// Frames measured (with a strip).
    pub frames: usize,
    /// Frames read without a strip (not measured).
    pub frames_without_strip: usize,
    /// Frames the source dropped because a newer one came before they were taken.
    pub frames_skipped: u64,
    /// The latency subtracted from the stamps (`camera.latency_ms` or `--latency-ms`).
    pub latency_ms: f64,
    /// Exposure to read, before any subtraction: median, 95th percentile, largest.
    pub delivery_ms_p50: f64,
    pub delivery_ms_p95: f64,
    pub delivery_ms_max: f64,
    /// Stamp minus exposure after the subtraction: median (signed), 95th percentile and
    /// largest of its size.
    pub stamp_error_ms_p50: f64,
    pub stamp_error_ms_abs_p95: f64,
    pub stamp_error_ms_abs_max: f64,
}

/// Reads `frames` frames from `source` (opened as the daemon opens it, with `latency`, on
/// an epoch read together with `epoch_monotonic_ns`) after the first `warm_up` (a pipeline
/// that starts delivers what queued meanwhile), and compares each stamp with the exposure
/// in its strip. Gives up after `frames` frames without a strip in a row, or at the end of
/// the stream.
pub fn measure(
    source: &mut dyn FrameSource,
    epoch_monotonic_ns: u64,
    latency: Duration,
    frames: usize,
    warm_up: usize,
) -> Result<LatencyReport, VisionError> {
    let latency_ms = latency.as_secs_f64() * 1e3;
    let mut errors_ms = Vec::with_capacity(frames);
    let mut without = 0usize;
    let mut without_in_a_row = 0usize;
    let mut read = 0usize;
    while errors_ms.len() < frames && without_in_a_row < frames.max(1) {
        let Some(frame) = source.next_frame()? else {
            break;
        };
        read += 1;
        if read <= warm_up {
            continue;
        }
        let Some(exposure_ns) = decode_strip(&frame.image)? else {
            without += 1;
            without_in_a_row += 1;
            continue;
        };
        without_in_a_row = 0;
        let stamp_ns = epoch_monotonic_ns + frame.t_us * 1000;
        errors_ms.push((stamp_ns as f64 - exposure_ns as f64) / 1e6);
    }
    if errors_ms.is_empty() {
        return Err(VisionError::Frame {
            reason: format!(
                "no frame with a time strip ({without} read): camera-latency measures a source \
                 that writes its exposure time into the image (the SITL renderer's \
                 --raw-stamp); for a real camera see docs/vision.md"
            ),
        });
    }
    let delivery: Vec<f64> = errors_ms.iter().map(|e| e + latency_ms).collect();
    let abs: Vec<f64> = errors_ms.iter().map(|e| e.abs()).collect();
    Ok(LatencyReport {
        frames: errors_ms.len(),
        frames_without_strip: without,
        frames_skipped: source.skipped(),
        latency_ms,
        delivery_ms_p50: quantile(&delivery, 0.5),
        delivery_ms_p95: quantile(&delivery, 0.95),
        delivery_ms_max: quantile(&delivery, 1.0),
        stamp_error_ms_p50: quantile(&errors_ms, 0.5),
        stamp_error_ms_abs_p95: quantile(&abs, 0.95),
        stamp_error_ms_abs_max: quantile(&abs, 1.0),
    })
}

/// Nearest-rank quantile of a non-empty sample.
fn quantile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::source::Frame;
    use opencv::core::{CV_8UC1, Scalar};

    /// Writes a strip as the renderer does (sitl/camera/timestrip.py).
    fn with_strip(t_ns: u64, w: i32, h: i32) -> Mat {
        let mut img = Mat::new_rows_cols_with_default(h, w, CV_8UC1, Scalar::all(90.0)).unwrap();
        for i in 0..BITS {
            let bit = (t_ns >> (BITS - 1 - i)) & 1 == 1;
            for (row0, on) in [(0, bit), (BAND_ROWS, !bit)] {
                for r in row0..row0 + BAND_ROWS {
                    for c in i * w / BITS..(i + 1) * w / BITS {
                        *img.at_2d_mut::<u8>(r, c).unwrap() = if on { 255 } else { 0 };
                    }
                }
            }
        }
        img
    }

    #[test]
    fn a_strip_reads_back_and_a_plain_frame_has_none() {
        for t in [0u64, 1, 123_456_789_012_345, u64::MAX] {
            assert_eq!(decode_strip(&with_strip(t, 640, 480)).unwrap(), Some(t));
        }
        assert_eq!(decode_strip(&with_strip(77, 200, 40)).unwrap(), Some(77));
        let plain = Mat::new_rows_cols_with_default(480, 640, CV_8UC1, Scalar::all(90.0)).unwrap();
        assert_eq!(decode_strip(&plain).unwrap(), None);
        let small = Mat::new_rows_cols_with_default(10, 100, CV_8UC1, Scalar::all(0.0)).unwrap();
        assert_eq!(decode_strip(&small).unwrap(), None);
    }

    /// Frames whose strips say they were exposed `late_ms` before their stamp.
    struct Late {
        epoch_ns: u64,
        late_ms: Vec<f64>,
        next: usize,
    }

    impl FrameSource for Late {
        fn describe(&self) -> String {
            "late".into()
        }
        fn next_frame(&mut self) -> Result<Option<Frame>, VisionError> {
            let Some(&late) = self.late_ms.get(self.next) else {
                return Ok(None);
            };
            let t_us = 1_000_000 + 50_000 * self.next as u64;
            self.next += 1;
            let exposure = self.epoch_ns + t_us * 1000 - (late * 1e6) as u64;
            Ok(Some(Frame {
                seq: self.next as u64,
                t_us,
                image: with_strip(exposure, 640, 48),
            }))
        }
    }

    #[test]
    fn the_report_says_how_late_the_stamps_are() {
        let epoch_ns = 5_000_000_000;
        let mut src = Late {
            epoch_ns,
            late_ms: vec![40.0, 42.0, 41.0, 60.0, 40.5],
            next: 0,
        };
        let latency = Duration::from_millis(30);
        let r = measure(&mut src, epoch_ns, latency, 10, 0).unwrap();
        assert_eq!(r.frames, 5);
        assert!((r.stamp_error_ms_p50 - 41.0).abs() < 1e-6, "{r:?}");
        assert!((r.delivery_ms_p50 - 71.0).abs() < 1e-6, "{r:?}");
        assert!((r.stamp_error_ms_abs_max - 60.0).abs() < 1e-6, "{r:?}");
        let mut none = Late {
            epoch_ns,
            late_ms: vec![],
            next: 0,
        };
        let e = measure(&mut none, epoch_ns, latency, 10, 0).unwrap_err();
        assert!(e.to_string().contains("time strip"), "{e}");
    }
}
