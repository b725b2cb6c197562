//! Homeward: brings a drone home when GPS fails, on drift-bounded shortcuts over the map it
//! built while GPS was good.
//!
//! # Layout
//! * [`planner`]: pure geometry: the mapped path, drift areas, the paper's shortcut planner
//!   and the baselines. No IO, no clock, no async.
//! * [`study`]: the Monte-Carlo study of the paper's section 5.1 (Table 1), parallel and
//!   deterministic for a seed.
//! * [`plan_service`]: `homeward plan`, the JSON-lines planning service.
//! * [`geo`]: WGS84 positions and the local ENU frame anchored at home.
//! * [`inspect`]: flight records read back: `homeward inspect` (summary, JSON, HTML,
//!   GeoJSON, KML).
//! * [`daemon`]: the daemon's pure parts: configuration, GPS-loss detection.

pub mod daemon;
pub mod geo;
pub mod inspect;
pub mod plan_service;
pub mod planner;
pub mod position;
pub mod study;
pub mod vision;
