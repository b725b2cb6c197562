//! The daemon, `homeward run`: pure parts (configuration, detector, state machine, executor,
//! map, message builders) and the IO that wires them to an autopilot.
//!
//! # Layout
//! * [`config`]: `config/homeward.toml`, parsed and validated.
//! * [`detector`]: GPS-loss detection from GPS_RAW_INT.
//! * [`fsm`]: when to take control, keep it, and give it back (pure step function).
//! * [`vehicle`]: the vehicle's state folded from its messages (pure).
//! * [`ground`]: the camera's height above the ground for the vision (rangefinder, learnt
//!   ground height, home height; pure).
//! * [`map`]: the keyframe map's geometry, persisted crash-safely.
//! * [`estimator`]: the position-source interface for outages, and the SITL-only source.
//! * [`executor`]: planner legs to velocity setpoints (pure).
//! * [`mav`]: the messages sent, per flavour (pure builders).
//! * [`record`]: the flight record folder (tlog and logs), written off the loop.
//! * [`link`]: the MAVLink connection, its reader task, reconnecting.
//! * [`udp_pinned`]: `udpin` talking to the autopilot's address only, once it is heard.
//! * [`timesync`]: MAVLink TIMESYNC, both ways (pure).
//! * [`run`]: the event loop that ties them together.

pub mod config;
pub mod detector;
pub mod estimator;
pub mod executor;
pub mod fsm;
pub mod ground;
pub mod link;
pub mod map;
pub mod mav;
pub mod record;
pub mod run;
pub mod timesync;
pub mod timing;
pub mod udp_pinned;
pub mod vehicle;
pub mod writer;
