//! The daemon's pure parts (no IO, no clock of their own): the configuration and the
//! GPS-loss detector. The MAVLink link, the flight state machine and the leg executor come
//! next (issue 4).
//!
//! # Layout
//! * [`config`]: `config/homeward.toml`, parsed and validated.
//! * [`detector`]: GPS-loss detection from GPS_RAW_INT.

pub mod config;
pub mod detector;
