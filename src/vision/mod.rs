//! Vision: the downward camera, visual odometry, the descriptor keyframe map and
//! relocalization against it (issue 3).
//!
//! # Layout
//! * [`config`]: camera intrinsics, distortion and mount, and the vision settings (TOML,
//!   `deny_unknown_fields`, staged validation).
//! * [`protocol`]: the SITL camera stream, wire format v1; bytes in, frames out, no IO.
//! * [`source`]: camera sources behind [`source::FrameSource`]: image directory (replay),
//!   SITL TCP stream, OpenCV `VideoCapture`.
//! * [`heading`]: the odometry's heading and scale, calibrated against GPS while it is good.
//! * [`geometry`]: pixel -> ground on flat ground for a camera at a known attitude and height.
//! * [`camera`]: K and distortion as OpenCV matrices, undistortion.
//! * [`vo`]: visual odometry (KLT on Shi-Tomasi corners, attitude-compensated, metric by
//!   height).
//! * [`keyframes`]: georeferenced ORB keyframes, selected by ground overlap, in an R-tree.
//! * [`store`]: the keyframe map on disk, crash-safe (length + CRC-32 records, appended and
//!   synced one by one; a cut or corrupt tail is truncated on open).
//! * [`reloc`]: relocalization gated to the drift bound, RANSAC-verified.
//! * [`latency`]: a live camera's delivery latency, measured against the SITL time strip.
//! * [`eval`]: scoring against the SITL renderer's ground truth (benchmarks, tests).
//! * [`ransac`]: the 2-D rigid RANSAC used by relocalization (seeded, deterministic).
//! * [`position_source`]: [`position_source::VisionSource`], the daemon's `PositionSource`.
//!
//! Everything here is synchronous: the daemon runs it on its own thread.

pub mod calibrate;
pub mod camera;
pub mod config;
pub mod eval;
pub mod geometry;
pub mod heading;
pub mod keyframes;
pub mod latency;
pub mod position_source;
pub mod protocol;
pub mod ransac;
pub mod reloc;
pub mod source;
pub mod store;
pub mod vo;

use std::time::Duration;
use thiserror::Error;

/// What can go wrong in vision.
#[derive(Debug, Error)]
pub enum VisionError {
    /// The configuration is invalid; every problem is listed, each naming its field.
    #[error("vision config: {}", problems.join("; "))]
    Config {
        /// One message per bad field.
        problems: Vec<String>,
    },
    /// An OpenCV call failed.
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    /// File or socket IO.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A frame or frame list that cannot be used.
    #[error("frame: {reason}")]
    Frame {
        /// Why.
        reason: String,
    },
    /// Nothing arrived in time.
    #[error("timeout waiting for {what} after {after:?}")]
    Timeout {
        /// What was awaited.
        what: String,
        /// How long.
        after: Duration,
    },
}
