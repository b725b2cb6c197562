//! `homeward run`: the daemon. One task owns the state; it merges every input (MAVLink
//! messages from the link's reader, the control tick, a slow housekeeping tick, the
//! heartbeat, signals) into one `select!` and reacts in plain methods.
//!
//! What it does, in order of a flight:
//! 1. Links to the autopilot, sends HEARTBEAT as an onboard controller, requests the streams
//!    it needs, learns the flavour, tracks armed / airborne / mode / home.
//! 2. While GPS is good and the vehicle flies: keyframes of the geometric map, on disk.
//! 3. GPS lost (the detector): the outage starts; the position source takes over from the
//!    last good position; its estimate is fed to the autopilot (VISION_POSITION_ESTIMATE; on
//!    ArduPilot also MAV_CMD_SET_EKF_SOURCE_SET 2, and the feed runs from boot because
//!    ArduPilot's VisOdom pre-arm check wants it).
//! 4. The flight state machine ([`Fsm`]) decides about control; the leg executor
//!    ([`Executor`]) flies the planner's legs as velocity setpoints.
//!
//! Every event is a JSON line on stdout and in `STATE_DIR/events.jsonl` (the flight record).
//!
//! The state and the loop are here; its reactions are split by concern: `run/control.rs` (the
//! state machine's commands, the flight file a restarted daemon reads, readiness),
//! `run/homing.rs` (the executor, plans off the loop, the setpoint stream), `run/outage.rs` (a GPS
//! outage and the estimator feed) and `run/telemetry.rs` (what the autopilot sends, home and
//! the map, poses for the vision thread).

use super::config::{AtHome, Config, EstimatorSource, OnGpsRecovery};
use super::detector::{Detector, GpsHealth, GpsSample};
use super::estimator::{Estimate, Output, PositionSource, SitlOdometryConfig, SitlOdometryUdp};
use super::executor::{
    ActiveLeg, Executor, ExecutorConfig, PlanAnswer, PlanJob, Progress, Setpoint,
};
use super::fsm::{Command, Event, Fsm, FsmConfig, Phase};
use super::link::{Incoming, Link};
use super::map::KeyframeMap;
use super::mav::{self, Target, VisionFeed, Wanted};
use super::record::{self, RecordSettings, Recorder};
use super::timing::LoopTiming;
use super::vehicle::{Flavour, NedM, VehicleState};
use super::writer::{AppendWriter, Push, Sink};
use crate::planner::{DriftBound, EnuM, Strategy};
use crate::vision::geometry::AttitudeRad;
use crate::vision::position_source::{Opener, PoseFeed, PoseSample, VisionSource};
use crate::vision::source::FrameAddress;
use anyhow::{Context, Result};
use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{MavCmd, MavMessage, MavResult, MavSeverity};
use serde_json::{Value, json};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
// The daemon's clock: tokio's, so that a test with a paused clock drives it (the same
// monotonic clock as std's otherwise).
use tokio::time::Instant;

mod control;
mod homing;
mod outage;
mod telemetry;

/// Messages requested from the autopilot: (id, rate or `None` for the telemetry rate, name).
const STREAMS: [(u32, Option<f32>, &str); 7] = [
    (24, Some(5.0), "GPS_RAW_INT"),
    (33, None, "GLOBAL_POSITION_INT"),
    (32, None, "LOCAL_POSITION_NED"),
    (30, None, "ATTITUDE"),
    (245, Some(2.0), "EXTENDED_SYS_STATE"),
    (242, Some(0.5), "HOME_POSITION"),
    // The downward rangefinder, if one is configured: the vision's height (super::ground).
    (132, Some(10.0), "DISTANCE_SENSOR"),
];

fn wall_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn health_name(h: &GpsHealth) -> &'static str {
    match h {
        GpsHealth::Acquiring => "acquiring",
        GpsHealth::Healthy => "healthy",
        GpsHealth::Suspect { .. } => "suspect",
        GpsHealth::Lost { .. } => "lost",
        GpsHealth::Recovering { .. } => "recovering",
    }
}

/// The outage in progress.
#[derive(Debug, Clone, Copy)]
struct Outage {
    /// Daemon time the GPS was declared lost.
    lost_s: f64,
}

/// ArduPilot's EKF source set, as the daemon wants it and as acknowledged.
#[derive(Debug, Clone, Copy)]
struct SourceSet {
    wanted: u8,
    acked: bool,
    sent_s: f64,
    attempts: u32,
}

/// The start-up parameter check (both flavours: `mav::param_rules`).
#[derive(Debug, Default)]
struct ParamCheck {
    asked_s: Option<f64>,
    answered: Vec<String>,
    reported: bool,
    /// A required parameter is wrong: the autopilot would ignore the estimates (why).
    blocking: Option<String>,
}

/// What has gone to the autopilot's estimator: only new estimates are sent, never one twice.
#[derive(Debug, Clone)]
struct FeedState {
    /// Time of the last estimate sent (daemon s).
    last_estimate_s: f64,
    /// Time of the last LOCAL_POSITION_NED echoed (ArduPilot, GPS good).
    last_local_s: f64,
    /// Relocalizations so far (VISION_POSITION_ESTIMATE `reset_counter`).
    resets: u8,
    /// The daemon gave up on this outage (why): nothing more is fed, so the autopilot's own
    /// failsafe acts on its own estimate.
    stopped: Option<String>,
}

impl Default for FeedState {
    fn default() -> Self {
        Self {
            last_estimate_s: f64::NEG_INFINITY,
            last_local_s: f64::NEG_INFINITY,
            resets: 0,
            stopped: None,
        }
    }
}

/// Figures of a homing, for the summary.
#[derive(Debug, Default, Clone, Copy)]
struct HomingStats {
    lost_s: Option<f64>,
    control_s: Option<f64>,
    legs: usize,
    fixes: usize,
}

/// The homing in progress: the executor, its plans off the loop, braking and settling over
/// home, and its figures.
struct HomingState {
    /// Flies the planner's legs while homing.
    executor: Option<Executor>,
    /// Braking on a quiet position source (see [`ESTIMATE_BRAKE_S`]).
    braking: bool,
    /// When the executor reported the vehicle over home (it is settling there), and its
    /// height above home then.
    arrived_s: Option<f64>,
    arrived_up_m: Option<f64>,
    /// The position setpoint held over home (autopilot local NED), once there.
    hold_at: Option<NedM>,
    /// The planner runs off the control loop (a blocking thread); its answers come back here.
    plans_tx: tokio::sync::mpsc::Sender<Box<Planned>>,
    plans_rx: tokio::sync::mpsc::Receiver<Box<Planned>>,
    /// Counts homings started: an answer for an earlier one is dropped.
    homing_seq: u64,
    /// Figures of this outage's homing, for the summary.
    stats: HomingStats,
    /// When the executor last reported progress (daemon s).
    last_progress_s: f64,
    /// When the last setpoint went into the flight record.
    last_setpoint_log_s: f64,
}

/// Event output: the writers off the loop (stdout, `events.jsonl`) and what they dropped.
struct EventSinks {
    /// `STATE_DIR/events.jsonl`, written off the loop.
    records: Option<AppendWriter>,
    /// Standard output, written off the loop (a slow or closed journal never stalls it).
    console: Option<AppendWriter>,
    /// Event lines dropped because a writer's queue was full (policy: drop and count).
    events_dropped: u64,
    /// Events dropped as last reported.
    events_dropped_reported: u64,
}

/// What was refused or went wrong: counted, and reported once or at a bounded rate.
struct Reported {
    /// Foreign datagrams (another sender than the pinned autopilot) already warned about.
    foreign_reported: u64,
    /// When they were last warned about (daemon s).
    foreign_warned_s: f64,
    /// The map file's write error as last reported.
    map_disk_error: Option<String>,
    /// Estimates refused for a non-finite number in them.
    rejected_estimates: u64,
    /// Messages refused so far, by message name (bounded by the dialect's names).
    rejected_kinds: std::collections::HashMap<String, u64>,
}

/// The daemon's state, owned by the one task that runs the loop ([`run_with`]).
struct Daemon {
    cfg: Config,
    link: Link,
    target: Target,
    started: Instant,
    vehicle: VehicleState,
    detector: Detector,
    health: GpsHealth,
    fsm: Fsm,
    phase: Phase,
    map: Option<KeyframeMap>,
    /// Armed state at the previous HEARTBEAT (`None` before the first).
    was_armed: Option<bool>,
    source: Option<Box<dyn PositionSource>>,
    outage: Option<Outage>,
    estimate: Option<Estimate>,
    /// Last position while GPS was healthy (home frame) and when.
    last_good: Option<(EnuM, f64)>,
    hold: bool,
    /// The autopilot's recent local positions: an estimate is carried forward by them.
    local_track: super::vehicle::LocalTrack,
    /// The autopilot's local NED minus our home-frame NED (EKF origin vs home), metres.
    ned_offset: Option<(f64, f64)>,
    source_set: Option<SourceSet>,
    params: ParamCheck,
    streams_requested_s: Option<f64>,
    last_gps_s: Option<f64>,
    last_heard_s: Option<f64>,
    link_up: bool,
    last_reconnect_s: f64,
    ready: bool,
    control_requested: bool,
    last_watchdog_s: f64,
    /// The flight record folder (`STATE_DIR/flights/`; inert when `mapping.record_flights`
    /// is off).
    recorder: Recorder,
    /// Loop-timing counters (iterations, setpoint gaps).
    timing: LoopTiming,
    /// When they were last put in the flight record.
    last_timing_s: f64,
    /// Events for the state machine posted while handling another.
    fsm_queue: Vec<Event>,
    /// The outage started off the mapped path (why): no takeover from there.
    off_map: Option<String>,
    /// Poses for the vision thread (with the `vision` source).
    pose_feed: Option<PoseFeed>,
    /// The vision's heading during an outage ([`Self::vision_yaw`]).
    gyro_yaw: super::vehicle::GyroYaw,
    /// The ground height learnt while mapping, for the vision's height above the ground.
    ground: super::ground::GroundHeights,
    /// When to report where the vision's height comes from.
    height_source: super::ground::SourceReport,
    /// Why there is no position source although one is configured.
    no_source: Option<String>,
    /// The position source's last answer to "why can you not carry an outage?".
    source_unavailable: Option<String>,
    /// When its counters were last put in the flight record.
    last_source_stats_s: f64,
    /// The estimator feed.
    feed: FeedState,
    /// TIMESYNC with the autopilot.
    timesync: super::timesync::TimeSync,
    /// The homing in progress: the executor, its plans, braking, settling over home.
    homing: HomingState,
    /// Event output: the writers off the loop and what they dropped.
    sinks: EventSinks,
    /// What was refused or went wrong, counted and reported at a bounded rate.
    reported: Reported,
}

/// An answer of the planner, run off the control loop.
enum Planned {
    /// The first leg (the executor itself) for homing number `seq`.
    Start {
        seq: u64,
        executor: Result<(Executor, Vec<Progress>), crate::planner::PlanError>,
        took_s: f64,
    },
    /// A later leg.
    Step(PlanAnswer),
}

/// Over home, the vehicle counts as stopped below this horizontal speed, m/s ...
const SETTLE_SPEED_M_S: f64 = 0.5;
/// ... within this distance of home by the estimate, metres;
const SETTLE_RADIUS_M: f64 = 1.5;
/// the hand-over waits at most this long, seconds, plus the descent to
/// `homing.descend_to_m` at [`DESCENT_MIN_M_S`];
const SETTLE_MAX_S: f64 = 15.0;
/// the slowest descent waited for, m/s (PX4's MPC_Z_VEL_MAX_DN is 1.5 by default, ArduPilot's
/// WPNAV_SPEED_DN 1.5);
const DESCENT_MIN_M_S: f64 = 0.5;
/// and the descent counts as done within this of `homing.descend_to_m`, metres.
const DESCENT_DONE_M: f64 = 0.7;
/// Over home, an estimate the odometry alone has carried farther than this since the last
/// camera fix (metres) is first confirmed by a fix there (the take-off area is mapped) ...
const CONFIRM_FLOWN_M: f64 = 10.0;
/// ... waiting at most this long for it (seconds; then the hand-over goes on unconfirmed).
/// Measured in stop 23's CI over 20 m relief (PX4 fake, 2026-12-24): the last fix 32 m out, the
/// estimate 5 m off at the hand-over and the touchdown 5.6 m from home; the fix that showed
/// it came 1.8 s after the hand-over.
const CONFIRM_MAX_S: f64 = 8.0;

/// While homing, a setpoint goes into the flight record this often, seconds.
const SETPOINT_LOG_S: f64 = 0.5;

/// Event lines each event writer may hold queued (stdout, events.jsonl).
const EVENT_QUEUE: usize = 4096;

/// Below this height above the ground (metres) no pose goes to the vision thread while the
/// GPS is good: the footprint is too small to map or track, and the vehicle is taking off or
/// landing.
const MIN_VISION_HEIGHT_M: f64 = 2.0;

/// The same during an outage: the vision feed is the autopilot's only position aid down to
/// the touchdown. With the 2 m floor the feed stopped in a PX4 SIH landing over home at 2 m;
/// EKF2 dead-reckoned the last 2 m (about 6 s; its tilt is 2-3 deg off on vision alone), the
/// vehicle slid 10 m sideways and touched down 13 m from home (2026-12-22); with 1 m it
/// still slid 5-8 m in the last metre (PX4 SIH takes 2-6 s for it). The odometry itself
/// needs more than 0.5 m.
const MIN_VISION_HEIGHT_OUTAGE_M: f64 = 0.6;

/// ATTITUDE rate asked for at least when the vision pipeline runs, Hz.
const VISION_ATTITUDE_HZ: f32 = 50.0;

/// During homing, an estimate older than this (seconds) means the position source stopped:
/// flying on would be flying blind.
const ESTIMATE_STALE_S: f64 = 2.0;

/// While homing, an estimate older than this (seconds: twelve frames at 12 Hz) makes the
/// daemon brake (zero-velocity setpoints) instead of flying on at cruise speed, until a new
/// estimate comes or the source is declared silent. Measured on PX4 SIH with the camera
/// killed mid-homing: flying on for the whole 2 s silence carried the vehicle 10 m farther,
/// and the touchdown 18-39 m from where the camera died. Until this age the estimate is
/// carried forward by the autopilot's inertial navigation (`Daemon::position`). It was
/// 0.5 s with the estimate not carried: with two CPU hogs beside the daemon the estimates
/// came 0.3-0.7 s apart, the vehicle braked and went again every few tenths of a second, and
/// 2 of 12 bench flights ran out of time (docs/benchmarks.md, issue 10 item 5).
const ESTIMATE_BRAKE_S: f64 = 1.0;

/// An estimate is carried forward by at most this much (metres): more than
/// [`ESTIMATE_BRAKE_S`] at 15 m/s is the autopilot's local position jumping (a reset on a
/// vision fix), not the vehicle moving.
const MAX_CARRY_M: f64 = 15.0;

/// ArduPilot stays on the vision source set only while estimates younger than this
/// (seconds) flow: with source set 2 and no vision data its EKF dead-reckons and, measured on
/// ArduCopter SITL, LAND ran off at 10-13 m/s. Source set 1 (GPS, gone) makes its own EKF
/// failsafe land in place, as with no companion.
const FEED_FRESH_S: f64 = 1.0;

/// A fix that moves the estimate farther than this (metres) counts as a reset
/// (VISION_POSITION_ESTIMATE `reset_counter`). PX4's EKF2 gates vision positions at 3
/// sigma of the innovation (`EKF2_EVP_GATE`), about 1.7 m with the 0.5 m sigma a fix carries:
/// measured on PX4 SIH, fix corrections of 2-3.5 m sent without a reset were refused, its
/// estimate lagged the vehicle by 2-4 m and the hover over home swung 6 m for 15 s (it was
/// 3 m). A reset makes it take the new position at once.
const RESET_JUMP_M: f64 = 1.5;

/// One-sigma velocity uncertainty reported with the vision velocity, m/s.
const VISION_VEL_SIGMA_M_S: f64 = 0.3;

/// Runs the daemon until SIGTERM or Ctrl-C.
pub async fn run(cfg: Config) -> Result<()> {
    let header = MavHeader {
        system_id: u32::from(cfg.link.source_system),
        component_id: cfg.link.source_component,
        sequence: 0,
    };
    let signing = match &cfg.link.signing_key_file {
        Some(path) => {
            let key = super::config::read_signing_key(path)
                .map_err(|e| anyhow::anyhow!("link.signing_key_file: {e}"))?;
            tracing::info!(key_file = %path.display(), accept_unsigned = cfg.link.accept_unsigned, "MAVLink 2 signing on");
            Some(mavlink::SigningConfig::new(
                key,
                cfg.link.signing_link_id,
                true,
                cfg.link.accept_unsigned,
            ))
        }
        None => None,
    };
    let link = loop {
        let target = (cfg.link.target_system, cfg.link.target_component);
        match Link::connect(&cfg.link.connection, header, target, signing.clone()).await {
            Ok(l) => break l,
            Err(e) => {
                tracing::warn!(error = %e, connection = %cfg.link.connection, "cannot open the link; retrying in 1 s");
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                    _ = tokio::signal::ctrl_c() => return Ok(()),
                }
            }
        }
    };
    run_with(cfg, link, None, shutdown_signal()).await
}

/// Resolves at SIGTERM or Ctrl-C (never, if the SIGTERM handler cannot be installed: then
/// Ctrl-C only, said in the log).
async fn shutdown_signal() {
    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(mut sigterm) => {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = sigterm.recv() => {}
            }
        }
        Err(e) => {
            tracing::warn!(error = %e, "no SIGTERM handler: stop with Ctrl-C");
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// Runs the daemon on an open `link` until `shutdown` resolves, then hands back (LAND if in
/// control) and saves. `source` replaces the position source `cfg` names (a test's scripted
/// source); `None` builds the configured one. What [`run`] does with the configured link and
/// the process's signals; tests pass an in-memory link ([`Link::in_memory`]) and run it on a
/// paused tokio clock.
pub async fn run_with(
    cfg: Config,
    link: Link,
    source: Option<Box<dyn PositionSource>>,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<()> {
    let mut d = Daemon::new(cfg, link, source).context("daemon set-up")?;
    d.main_loop(shutdown).await
}

enum Wake {
    Stop,
    Heartbeat,
    Control,
    Slow,
    Link(Option<Incoming>),
    Planned(Option<Box<Planned>>),
}

impl Daemon {
    fn new(cfg: Config, link: Link, given: Option<Box<dyn PositionSource>>) -> Result<Self> {
        let started = Instant::now();
        // One question is out at a time; a few slots so that a late answer never waits.
        let (plans_tx, plans_rx) = tokio::sync::mpsc::channel(4);
        let mut pose_feed = None;
        let no_source = match cfg.estimator.source {
            _ if given.is_some() => None,
            EstimatorSource::Vision => cfg.vision.uncalibrated(),
            EstimatorSource::SitlOdometry => None,
        };
        let source: Option<Box<dyn PositionSource>> = match cfg.estimator.source {
            _ if given.is_some() => given,
            EstimatorSource::Vision if no_source.is_some() => None,
            EstimatorSource::Vision => {
                let address = FrameAddress::parse(&cfg.vision.frames)
                    .with_context(|| format!("vision.frames {:?}", cfg.vision.frames))?;
                let reopen = address.reopens();
                let epoch = started.into_std();
                let vision = cfg.vision_config();
                let size_px = (vision.camera.width_px, vision.camera.height_px);
                let latency = std::time::Duration::from_secs_f64(vision.camera.latency_ms / 1000.0);
                let opener: Opener = Box::new(move || address.open(epoch, size_px, latency));
                let (src, feed) =
                    VisionSource::start_with(vision, opener, reopen).context("vision pipeline")?;
                pose_feed = Some(feed);
                Some(Box::new(src))
            }
            EstimatorSource::SitlOdometry => {
                let s = &cfg.estimator.sitl;
                let src = SitlOdometryUdp::bind(
                    &s.truth_udp,
                    SitlOdometryConfig {
                        heading_error_rad: s.heading_error_deg.to_radians(),
                        scale_error: s.scale_error,
                        reloc_radius_m: s.reloc_radius_m,
                        fix_noise_m: s.fix_noise_m,
                        fix_interval_s: 1.0,
                        seed: s.seed,
                    },
                )
                .with_context(|| format!("estimator.sitl.truth_udp {:?}", s.truth_udp))?;
                Some(Box::new(src))
            }
        };
        let records = std::fs::create_dir_all(&cfg.mapping.state_dir)
            .and_then(|()| {
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(cfg.mapping.state_dir.join("events.jsonl"))
            })
            .and_then(|file| {
                AppendWriter::spawn(
                    "events.jsonl",
                    Sink::File {
                        file,
                        durable: false,
                    },
                    EVENT_QUEUE,
                )
            })
            .map_err(|e| {
                tracing::warn!(error = %e, dir = ?cfg.mapping.state_dir, "no flight record");
            })
            .ok();
        let console = AppendWriter::spawn("stdout", Sink::Stdout, EVENT_QUEUE)
            .map_err(|e| tracing::warn!(error = %e, "no event output on stdout"))
            .ok();
        let mut recorder = Recorder::new(
            &cfg.mapping.state_dir,
            cfg.mapping.keep_archives,
            RecordSettings {
                alpha_deg: cfg.homing.alpha_deg,
                strategy: cfg.homing.strategy.clone(),
                keyframe_spacing_m: cfg.mapping.keyframe_spacing_m,
                setpoint_hz: cfg.homing.setpoint_hz,
                speed_m_s: cfg.homing.speed_m_s,
                estimator: source.as_ref().map_or("none", |s| s.name()).to_string(),
            },
            link.tap(),
        );
        if cfg.mapping.record_flights {
            recorder.start_flight(wall_s());
        }
        let fsm = Fsm::new(FsmConfig {
            enabled: cfg.homing.enabled,
            at_home: cfg.homing.at_home,
            on_gps_recovery: cfg.homing.on_gps_recovery,
            ..FsmConfig::default()
        });
        Ok(Self {
            target: Target {
                system: cfg.link.target_system,
                component: cfg.link.target_component,
            },
            detector: Detector::new(cfg.gps_loss),
            health: GpsHealth::Acquiring,
            phase: fsm.phase(),
            fsm,
            cfg,
            link,
            started,
            vehicle: VehicleState::default(),
            map: None,
            was_armed: None,
            source,
            outage: None,
            estimate: None,
            last_good: None,
            hold: false,
            local_track: super::vehicle::LocalTrack::default(),
            ned_offset: None,
            source_set: None,
            params: ParamCheck::default(),
            streams_requested_s: None,
            last_gps_s: None,
            last_heard_s: None,
            link_up: false,
            last_reconnect_s: 0.0,
            ready: false,
            control_requested: false,
            last_watchdog_s: f64::NEG_INFINITY,
            recorder,
            timing: LoopTiming::default(),
            last_timing_s: 0.0,
            fsm_queue: Vec::new(),
            off_map: None,
            pose_feed,
            gyro_yaw: super::vehicle::GyroYaw::default(),
            ground: Default::default(),
            height_source: Default::default(),
            no_source,
            source_unavailable: None,
            last_source_stats_s: f64::NEG_INFINITY,
            feed: FeedState::default(),
            timesync: Default::default(),
            homing: HomingState {
                executor: None,
                braking: false,
                arrived_s: None,
                arrived_up_m: None,
                hold_at: None,
                plans_tx,
                plans_rx,
                homing_seq: 0,
                stats: HomingStats::default(),
                last_progress_s: f64::NEG_INFINITY,
                last_setpoint_log_s: f64::NEG_INFINITY,
            },
            sinks: EventSinks {
                records,
                console,
                events_dropped: 0,
                events_dropped_reported: 0,
            },
            reported: Reported {
                foreign_reported: 0,
                foreign_warned_s: f64::NEG_INFINITY,
                map_disk_error: None,
                rejected_estimates: 0,
                rejected_kinds: std::collections::HashMap::new(),
            },
        })
    }

    fn now(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    fn emit(&mut self, mut v: Value) {
        v["t_s"] = json!(self.now());
        v["wall_s"] = json!(wall_s());
        // Never println!: it panics when stdout is closed (a journal restart, `| head`),
        // and a panic mid-homing would skip the land-on-stop path; and never a blocking write
        // on the loop that streams the setpoints. Queue full: dropped and counted.
        let mut line = v.to_string().into_bytes();
        line.push(b'\n');
        self.recorder.event_line(&line);
        for w in [&self.sinks.console, &self.sinks.records]
            .into_iter()
            .flatten()
        {
            if !matches!(w.push(line.clone()), Push::Queued) {
                self.sinks.events_dropped += 1;
            }
        }
    }

    async fn say(&mut self, severity: MavSeverity, text: &str) {
        self.link.send(&mav::statustext(severity, text)).await;
    }

    async fn main_loop(&mut self, shutdown: impl std::future::Future<Output = ()>) -> Result<()> {
        let mut heartbeat =
            tokio::time::interval(Duration::from_secs_f64(1.0 / self.cfg.link.heartbeat_hz));
        let mut control =
            tokio::time::interval(Duration::from_secs_f64(1.0 / self.cfg.homing.setpoint_hz));
        control.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let mut slow = tokio::time::interval(Duration::from_secs(1));
        let shutdown = std::pin::pin!(shutdown);
        let mut shutdown = shutdown;
        let source = self.source.as_ref().map(|s| s.name());
        self.emit(json!({
            "event": "started", "connection": self.cfg.link.connection,
            "signing": self.cfg.link.signing_key_file.is_some(), "accept_unsigned": self.cfg.link.accept_unsigned,
            "estimator": source, "homing_enabled": self.cfg.homing.enabled,
        }));
        if source.is_none() && self.cfg.homing.enabled {
            let why = self.no_source.clone().unwrap_or_default();
            self.emit(json!({"event": "warning", "text": "no position source for GPS outages: mapping and monitoring only, control will not be taken", "why": why}));
        }
        self.emit_record(Vec::new());
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
        loop {
            let wake = tokio::select! {
                () = &mut shutdown => Wake::Stop,
                _ = heartbeat.tick() => Wake::Heartbeat,
                _ = control.tick() => Wake::Control,
                _ = slow.tick() => Wake::Slow,
                m = self.link.recv() => Wake::Link(m),
                p = self.homing.plans_rx.recv() => Wake::Planned(p),
            };
            let woke = Instant::now();
            match wake {
                Wake::Stop => break,
                Wake::Heartbeat => {
                    let active = matches!(self.phase, Phase::Homing { .. });
                    self.link.send(&mav::heartbeat(active)).await;
                }
                Wake::Control => self.on_control_tick().await,
                Wake::Slow => self.on_slow_tick().await,
                Wake::Link(Some(Incoming::Message(h, m))) => {
                    if h.system_id == u32::from(self.target.system)
                        && h.component_id == self.target.component
                    {
                        self.on_message(*m).await;
                    }
                }
                Wake::Link(Some(Incoming::Closed(why))) => {
                    // Reopened by the slow tick, at most every link_timeout_s.
                    self.emit(json!({"event": "link_closed", "reason": why}));
                    self.link.close().await;
                }
                Wake::Link(None) => {
                    self.emit(json!({"event": "link_closed", "reason": "reader stopped"}));
                    self.link.close().await;
                }
                Wake::Planned(Some(p)) => self.on_planned(*p).await,
                // The daemon holds a sender: never closed.
                Wake::Planned(None) => {}
            }
            self.drain_fsm().await;
            self.timing.iteration.add(woke.elapsed().as_secs_f64());
        }
        self.shutdown().await;
        Ok(())
    }

    async fn reconnect(&mut self) {
        self.last_reconnect_s = self.now();
        match self.link.reconnect().await {
            Ok(()) => self.emit(json!({"event": "reconnected"})),
            Err(e) => {
                let text = e.to_string();
                self.emit(json!({"event": "reconnect_failed", "error": text}));
                // Keep the loop alive with a link that reads nothing: a fresh attempt follows
                // on the slow tick.
            }
        }
    }

    async fn shutdown(&mut self) {
        if matches!(self.phase, Phase::Homing { .. } | Phase::Requesting { .. })
            && let Some(f) = self.vehicle.flavour
        {
            // Stopped while in control (systemd stop, Ctrl-C): without GPS, landing where it
            // is beats leaving the vehicle to an offboard-loss failsafe. Nothing more is fed
            // and ArduPilot goes back to a source set that does not wait for vision.
            self.feed.stopped = Some("daemon stopped".into());
            self.hand_back_land(f).await;
            self.say(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "Homeward stopped while homing: LAND",
            )
            .await;
            let acked = self.await_mode_ack(Duration::from_millis(1500)).await;
            self.emit(json!({"event": "stopped_while_homing", "handed_back": "land", "land_acked": acked}));
        }
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
        let map_saved = self
            .map
            .as_mut()
            .is_none_or(|m| m.flush(Duration::from_secs(2)));
        // The vision thread ends between frames (a keyframe being appended is finished).
        let source_stopped = self
            .source
            .as_mut()
            .is_none_or(|s| s.shutdown(Duration::from_millis(1500)));
        let timing = self.timing.report();
        let timesync = self.timesync.report();
        self.emit(json!({"event": "stopped", "map_saved": map_saved, "source_stopped": source_stopped, "timing": timing, "timesync": timesync}));
        if self.recorder.dir().is_some() {
            let summary = self.recorder.summary();
            self.emit(json!({"event": "record", "closing": true, "summary": summary}));
            self.recorder.close(Duration::from_secs(1));
        }
        for w in [&mut self.sinks.console, &mut self.sinks.records]
            .into_iter()
            .flatten()
        {
            w.close(Duration::from_secs(1));
        }
    }

    /// The map's file and the event writers: hand over waiting keyframes, say when writing
    /// fails and when it recovers (once each), and how many event lines were dropped.
    fn check_writers(&mut self) {
        let disk = self.map.as_mut().map(|m| {
            m.pump();
            m.disk()
        });
        if let Some(d) = disk
            && d.writer.error != self.reported.map_disk_error
        {
            self.reported.map_disk_error.clone_from(&d.writer.error);
            match &d.writer.error {
                Some(e) => self.emit(json!({"event": "error", "text": format!("map.jsonl: {e}: keyframes kept in memory, writing retried every second"), "unsaved": d.unsaved, "pending": d.pending})),
                None => self.emit(json!({"event": "map_disk_ok", "unsaved": d.unsaved, "pending": d.pending})),
            }
        }
        if self.sinks.events_dropped != self.sinks.events_dropped_reported {
            self.sinks.events_dropped_reported = self.sinks.events_dropped;
            let n = self.sinks.events_dropped;
            self.emit(json!({"event": "warning", "text": "event lines dropped: an output queue was full", "dropped": n}));
        }
    }

    async fn on_slow_tick(&mut self) {
        let t = self.now();
        self.check_writers();
        let foreign = self.link.foreign_datagrams();
        // At most one warning per 10 s while a flood lasts.
        if foreign > self.reported.foreign_reported && t - self.reported.foreign_warned_s >= 10.0 {
            self.reported.foreign_warned_s = t;
            let new = foreign - self.reported.foreign_reported;
            self.reported.foreign_reported = foreign;
            self.emit(json!({"event": "warning", "text": "udpin: datagrams from another address than the autopilot's dropped (the link is pinned to the autopilot)", "dropped": new, "dropped_total": foreign}));
        }
        if t - self.last_timing_s >= 10.0 {
            self.last_timing_s = t;
            let timing = self.timing.report();
            let timesync = self.timesync.report();
            self.emit(json!({"event": "loop_timing", "timing": timing, "timesync": timesync}));
        }
        if self.link_up {
            let ts1 = self.timesync.request(self.clock_ns());
            self.link.send(&mav::timesync(0, ts1, self.target)).await;
        }
        self.update_ready().await;
        let notes = self.source.as_mut().map(|s| s.notes()).unwrap_or_default();
        for n in notes {
            self.emit(json!({"event": "position_source_note", "note": n}));
        }
        if t - self.last_source_stats_s >= 10.0
            && let Some(st) = self.source.as_ref().and_then(|s| s.stats())
        {
            self.last_source_stats_s = t;
            self.emit(json!({"event": "position_source_stats", "stats": st}));
        }
        // Link loss and reconnect.
        if self.link_up
            && self
                .last_heard_s
                .is_some_and(|s| t - s > self.cfg.link.link_timeout_s)
        {
            self.link_up = false;
            self.emit(json!({"event": "link_lost"}));
        }
        if (!self.link.is_open() || (!self.link_up && self.last_heard_s.is_some()))
            && t - self.last_reconnect_s >= self.cfg.link.link_timeout_s
        {
            self.reconnect().await;
        }
        // Streams: (re)request until GPS_RAW_INT flows.
        if self.vehicle.flavour.is_some()
            && self.last_gps_s.is_none_or(|s| t - s > 3.0)
            && self.streams_requested_s.is_none_or(|s| t - s > 3.0)
        {
            self.streams_requested_s = Some(t);
            let telemetry = self.cfg.link.telemetry_hz as f32;
            for (id, hz, _) in STREAMS {
                let mut hz = hz.unwrap_or(telemetry);
                if id == 30 && self.pose_feed.is_some() {
                    // Each camera frame's attitude is interpolated between ATTITUDE samples:
                    // at 30 m height 0.01 rad is 0.3 m on the ground (docs/vision.md).
                    hz = hz.max(VISION_ATTITUDE_HZ);
                }
                self.link
                    .send(&mav::message_interval(self.target, id, hz))
                    .await;
            }
            self.emit(json!({"event": "streams_requested", "messages": STREAMS.iter().map(|s| s.2).collect::<Vec<_>>()}));
        }
        if self.vehicle.home.is_none() && self.vehicle.flavour.is_some() {
            self.link
                .send(&mav::message_interval(self.target, 242, 0.5))
                .await;
        }
        // ArduPilot's source set: retry until acknowledged.
        if let Some(ss) = self.source_set
            && !ss.acked
            && t - ss.sent_s >= 1.0
        {
            if ss.attempts < 5 {
                self.source_set = Some(SourceSet {
                    sent_s: t,
                    attempts: ss.attempts + 1,
                    ..ss
                });
                self.link
                    .send(&mav::ekf_source_set(self.target, ss.wanted))
                    .await;
            } else {
                self.source_set = Some(SourceSet { acked: true, ..ss });
                self.emit(json!({"event": "warning", "text": format!("MAV_CMD_SET_EKF_SOURCE_SET {} not acknowledged", ss.wanted)}));
            }
        }
        // The autopilot's parameters for the vision hand-over.
        if let Some(f) = self.vehicle.flavour
            && self.source.is_some()
        {
            let rules = mav::param_rules(f);
            match self.params.asked_s {
                None => {
                    self.params.asked_s = Some(t);
                    for r in rules {
                        self.link
                            .send(&mav::param_request(self.target, r.name))
                            .await;
                    }
                }
                Some(a) if t - a > 5.0 && !self.params.reported => {
                    self.params.reported = true;
                    let missing: Vec<&str> = rules
                        .iter()
                        .map(|p| p.name)
                        .filter(|n| !self.params.answered.iter().any(|a| a == n))
                        .collect();
                    if !missing.is_empty() {
                        self.emit(json!({"event": "warning", "text": format!("parameters not readable (check them by hand): {}", missing.join(", "))}));
                    }
                }
                _ => {}
            }
        }
        self.update_ready().await;
    }
}
