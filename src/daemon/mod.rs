//! The daemon's pure parts (no IO, no clock of their own): the configuration, the GPS-loss
//! detector and the flight state machine. The MAVLink link and the leg executor that wire
//! them to an autopilot come next (issue 4).
//!
//! # Layout
//! * [`config`]: `config/homeward.toml`, parsed and validated.
//! * [`detector`]: GPS-loss detection from GPS_RAW_INT.
//! * [`fsm`]: when to take control, keep it, and give it back.
//! * [`link`]: `homeward run`: the MAVLink link and the monitor (no commands to the vehicle yet).

pub mod config;
pub mod detector;
pub mod fsm;
pub mod link;
