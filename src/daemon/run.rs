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

use super::config::{Config, EstimatorSource, OnGpsRecovery};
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
    executor: Option<Executor>,
    hold: bool,
    /// Braking on a quiet position source (see [`ESTIMATE_BRAKE_S`]).
    braking: bool,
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
    stats: HomingStats,
    last_progress_s: f64,
    last_watchdog_s: f64,
    /// `STATE_DIR/events.jsonl`, written off the loop.
    records: Option<AppendWriter>,
    /// The flight record folder (`STATE_DIR/flights/`; inert when `mapping.record_flights`
    /// is off).
    recorder: Recorder,
    /// Standard output, written off the loop (a slow or closed journal never stalls it).
    console: Option<AppendWriter>,
    /// Event lines dropped because a writer's queue was full (policy: drop and count).
    events_dropped: u64,
    /// Events dropped as last reported.
    events_dropped_reported: u64,
    /// Foreign datagrams (another sender than the pinned autopilot) already warned about.
    foreign_reported: u64,
    foreign_warned_s: f64,
    /// The map file's write error as last reported.
    map_disk_error: Option<String>,
    /// Loop-timing counters (iterations, setpoint gaps).
    timing: LoopTiming,
    /// When they were last put in the flight record.
    last_timing_s: f64,
    /// When the last setpoint went into the flight record.
    last_setpoint_log_s: f64,
    /// Events for the state machine posted while handling another.
    fsm_queue: Vec<Event>,
    /// The outage started off the mapped path (why): no takeover from there.
    off_map: Option<String>,
    /// Poses for the vision thread (with the `vision` source).
    pose_feed: Option<PoseFeed>,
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
    /// Estimates refused for a non-finite number in them.
    rejected_estimates: u64,
    /// When the executor reported the vehicle over home (it is settling there).
    arrived_s: Option<f64>,
    /// The position setpoint held over home (autopilot local NED), once there.
    hold_at: Option<NedM>,
    /// Messages refused so far, by message name (bounded by the dialect's names).
    rejected_kinds: std::collections::HashMap<String, u64>,
    /// The planner runs off the control loop (a blocking thread); its answers come back here.
    plans_tx: tokio::sync::mpsc::Sender<Box<Planned>>,
    plans_rx: tokio::sync::mpsc::Receiver<Box<Planned>>,
    /// Counts homings started: an answer for an earlier one is dropped.
    homing_seq: u64,
    /// TIMESYNC with the autopilot.
    timesync: super::timesync::TimeSync,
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
/// the hand-over waits at most this long, seconds.
const SETTLE_MAX_S: f64 = 15.0;

/// While homing, a setpoint goes into the flight record this often, seconds.
const SETPOINT_LOG_S: f64 = 0.5;

/// Event lines each event writer may hold queued (stdout, events.jsonl).
const EVENT_QUEUE: usize = 4096;

/// Below this height above home (metres) no pose goes to the vision thread: the footprint
/// is too small to map or track, and the vehicle is taking off or landing.
const MIN_VISION_HEIGHT_M: f64 = 2.0;

/// ATTITUDE rate asked for at least when the vision pipeline runs, Hz.
const VISION_ATTITUDE_HZ: f32 = 50.0;

/// During homing, an estimate older than this (seconds) means the position source stopped:
/// flying on would be flying blind.
const ESTIMATE_STALE_S: f64 = 2.0;

/// While homing, an estimate older than this (seconds: six frames at 12 Hz) makes the daemon
/// brake (zero-velocity setpoints) instead of flying on at cruise speed towards where its last
/// estimate pointed, until a new estimate comes or the source is declared silent. Measured on
/// PX4 SIH with the camera killed mid-homing: flying on for the whole 2 s silence carried the
/// vehicle 10 m farther, and the touchdown 18-39 m from where the camera died.
const ESTIMATE_BRAKE_S: f64 = 0.5;

/// ArduPilot stays on the vision source set only while estimates younger than this
/// (seconds) flow: with source set 2 and no vision data its EKF dead-reckons and, measured on
/// ArduCopter SITL, LAND ran off at 10-13 m/s. Source set 1 (GPS, gone) makes its own EKF
/// failsafe land in place, as with no companion.
const FEED_FRESH_S: f64 = 1.0;

/// A fix that moves the estimate farther than this (metres) counts as a reset
/// (VISION_POSITION_ESTIMATE `reset_counter`).
const RESET_JUMP_M: f64 = 3.0;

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
                let opener: Opener = Box::new(move || address.open(epoch, size_px));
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
            health: GpsHealth::Healthy,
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
            executor: None,
            hold: false,
            braking: false,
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
            stats: HomingStats::default(),
            last_progress_s: f64::NEG_INFINITY,
            last_watchdog_s: f64::NEG_INFINITY,
            records,
            recorder,
            console,
            events_dropped: 0,
            events_dropped_reported: 0,
            foreign_reported: 0,
            foreign_warned_s: f64::NEG_INFINITY,
            map_disk_error: None,
            timing: LoopTiming::default(),
            last_timing_s: 0.0,
            last_setpoint_log_s: f64::NEG_INFINITY,
            fsm_queue: Vec::new(),
            off_map: None,
            pose_feed,
            ground: Default::default(),
            height_source: Default::default(),
            no_source,
            source_unavailable: None,
            last_source_stats_s: f64::NEG_INFINITY,
            feed: FeedState::default(),
            rejected_estimates: 0,
            arrived_s: None,
            hold_at: None,
            rejected_kinds: std::collections::HashMap::new(),
            plans_tx,
            plans_rx,
            homing_seq: 0,
            timesync: Default::default(),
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
        for w in [&self.console, &self.records].into_iter().flatten() {
            if !matches!(w.push(line.clone()), Push::Queued) {
                self.events_dropped += 1;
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
                p = self.plans_rx.recv() => Wake::Planned(p),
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
        for w in [&mut self.console, &mut self.records].into_iter().flatten() {
            w.close(Duration::from_secs(1));
        }
    }

    /// LAND, after (ArduPilot) MAV_CMD_SET_EKF_SOURCE_SET 1 when the vision set is in use.
    async fn hand_back_land(&mut self, f: Flavour) {
        if f == Flavour::ArduPilot && self.source_set.is_some_and(|s| s.wanted != 1) {
            self.want_source_set(1).await;
        }
        self.link
            .send(&mav::set_mode(
                f,
                self.target,
                Wanted::HandBack(super::fsm::HandBackMode::Land),
            ))
            .await;
    }

    /// Waits (bounded) for the autopilot to acknowledge a DO_SET_MODE, re-sending LAND every
    /// 0.5 s; on the way out only (the control loop is not running).
    async fn await_mode_ack(&mut self, limit: Duration) -> bool {
        let Some(f) = self.vehicle.flavour else {
            return false;
        };
        let until = tokio::time::Instant::now() + limit;
        let mut resend = tokio::time::interval(Duration::from_millis(500));
        resend.tick().await;
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(until) => return false,
                _ = resend.tick() => self.hand_back_land(f).await,
                m = self.link.recv() => match m {
                    Some(Incoming::Message(h, m)) if h.system_id == u32::from(self.target.system) => {
                        if let MavMessage::COMMAND_ACK(a) = *m
                            && a.command == MavCmd::MAV_CMD_DO_SET_MODE
                        {
                            return a.result == MavResult::MAV_RESULT_ACCEPTED;
                        }
                    }
                    Some(_) => {}
                    None => return false,
                },
            }
        }
    }

    /// Queues an event for the state machine (handled by the next [`Self::fsm_event`] or
    /// [`Self::drain_fsm`]; commands may post further events, so this cannot recurse).
    fn post(&mut self, e: Event) {
        self.fsm_queue.push(e);
    }

    /// Feeds the state machine and carries out its commands.
    async fn fsm_event(&mut self, e: Event) {
        self.post(e);
        self.drain_fsm().await;
    }

    async fn drain_fsm(&mut self) {
        while !self.fsm_queue.is_empty() {
            let e = self.fsm_queue.remove(0);
            self.fsm_step(e).await;
        }
    }

    async fn fsm_step(&mut self, e: Event) {
        let t = self.now();
        let cmds = self.fsm.step(e, t);
        for c in cmds {
            self.execute(c).await;
        }
        let p = self.fsm.phase();
        if p.to_string() != self.phase.to_string() {
            self.phase = p;
            self.record_flight();
            let status = format!("phase: {p}");
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Status(&status)]);
            self.emit(json!({
                "event": "phase", "phase": p.to_string(), "armed": self.vehicle.armed,
                "airborne": self.vehicle.airborne, "custom_mode": self.vehicle.custom_mode,
            }));
        }
    }

    async fn execute(&mut self, c: Command) {
        let t = self.now();
        match c {
            Command::HoldSetpoints(on) => {
                self.hold = on;
                self.emit(json!({"event": "hold_stream", "on": on}));
            }
            Command::RequestControl => {
                if let Some(f) = self.vehicle.flavour {
                    self.control_requested = true;
                    self.link
                        .send(&mav::set_mode(f, self.target, Wanted::Control))
                        .await;
                    self.emit(
                        json!({"event": "command", "command": "RequestControl", "executed": true}),
                    );
                }
            }
            Command::StartHoming => {
                self.control_requested = false;
                self.stats.control_s = Some(t);
                self.start_homing().await;
            }
            Command::StopHoming => {
                self.arrived_s = None;
                self.homing_seq += 1; // a first plan still being made is not used
                if let Some(ex) = self.executor.take() {
                    let flown = ex.flown_m;
                    let plans = ex.plans;
                    let legs = self.stats.legs;
                    self.emit(json!({"event": "homing_stopped", "flown_m": flown, "plans": plans, "legs": legs}));
                }
            }
            Command::HandBack(mode) => {
                if let Some(f) = self.vehicle.flavour {
                    if mode == super::fsm::HandBackMode::Land && self.feed.stopped.is_some() {
                        // Given up: the autopilot's own failsafe lands on its own estimate.
                        self.hand_back_land(f).await;
                    } else {
                        self.link
                            .send(&mav::set_mode(f, self.target, Wanted::HandBack(mode)))
                            .await;
                    }
                    self.emit(json!({"event": "command", "command": format!("HandBack({mode:?})"), "executed": true}));
                }
            }
            Command::Say(text) => {
                self.say(MavSeverity::MAV_SEVERITY_NOTICE, &text).await;
                self.emit(json!({"event": "say", "text": text}));
            }
        }
    }

    fn flight_file(&self) -> std::path::PathBuf {
        self.cfg.mapping.state_dir.join("flight.json")
    }

    /// Keeps `STATE_DIR/flight.json` saying whether the pilot took over in this flight (a
    /// restarted daemon does not take control again) and whether the daemon is in control
    /// (a restarted one hands back at once: see [`Self::resume_flight`]). Written atomically
    /// (tmp + rename) at phase changes.
    fn record_flight(&mut self) {
        let path = self.flight_file();
        let write = |body: Value| {
            let tmp = path.with_extension("json.tmp");
            std::fs::write(&tmp, body.to_string()).and_then(|()| std::fs::rename(&tmp, &path))
        };
        let result = match self.phase {
            Phase::Yielded => write(json!({"yielded": true, "wall_s": wall_s()})),
            Phase::Requesting { .. } | Phase::Homing { .. } => {
                write(json!({"in_control": true, "wall_s": wall_s()}))
            }
            Phase::Monitoring if !self.vehicle.armed => match std::fs::remove_file(&path) {
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
                other => other,
            },
            _ => write(json!({"in_control": false, "wall_s": wall_s()})),
        };
        if let Err(e) = result {
            let text = format!("flight record {path:?}: {e}");
            self.emit(json!({"event": "error", "text": text}));
        }
    }

    /// At the first HEARTBEAT: armed means the daemon restarted mid-flight; a yield recorded
    /// for that flight still holds. If the daemon was in control when it stopped (a crash,
    /// `kill -9`, an OOM kill) and the autopilot is still in the control mode, nobody flies
    /// the vehicle: it is handed back at once as on a failed homing, LAND on the autopilot's
    /// own estimate (ArduPilot first back on source set 1: set 2 without vision data
    /// dead-reckons and, measured on ArduCopter SITL, runs off). Resuming the homing itself
    /// after a restart is not done yet (docs/daemon.md).
    async fn resume_flight(&mut self) {
        let record = std::fs::read_to_string(self.flight_file())
            .ok()
            .and_then(|t| serde_json::from_str::<Value>(&t).ok());
        let flag = |k: &str| {
            record
                .as_ref()
                .and_then(|v| v.get(k).and_then(Value::as_bool))
                .unwrap_or(false)
        };
        let (yielded, in_control) = (flag("yielded"), flag("in_control"));
        if !self.vehicle.armed {
            let _ = std::fs::remove_file(self.flight_file()); // a finished flight's record
        } else if yielded {
            self.fsm.resume_yielded();
            self.phase = self.fsm.phase();
            self.emit(json!({"event": "phase", "phase": self.phase.to_string(), "resumed": true}));
        } else if in_control
            && self.vehicle.mode() == Some(super::fsm::Mode::Control)
            && let Some(f) = self.vehicle.flavour
        {
            self.emit(json!({"event": "restarted_in_control", "action": "LAND", "custom_mode": self.vehicle.custom_mode}));
            if f == Flavour::ArduPilot {
                self.want_source_set(1).await;
            }
            self.hand_back_land(f).await;
            self.say(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "Homeward: restarted while in control, LAND",
            )
            .await;
            self.fsm.resume_handed_back();
            self.phase = self.fsm.phase();
            self.record_flight();
            self.emit(json!({"event": "phase", "phase": self.phase.to_string(), "resumed": true}));
        }
    }

    fn executor_config(&self) -> Option<ExecutorConfig> {
        let h = &self.cfg.homing;
        Some(ExecutorConfig {
            speed_m_s: h.speed_m_s,
            altitude_m: h.altitude_m,
            strategy: h.strategy.parse::<Strategy>().ok()?,
            drift: DriftBound::from_deg(h.alpha_deg).ok()?,
            waypoint_accept_m: (0.5 * h.speed_m_s).max(2.0),
            arrive_m: 1.0,
            leave_m: (3.0 * self.cfg.estimator.sitl.reloc_radius_m).max(5.0),
            alt_gain_1_s: 0.5,
            line_gain_1_s: 0.5,
            max_vz_m_s: 1.5,
        })
    }

    async fn start_homing(&mut self) {
        let points = self.map.as_ref().and_then(KeyframeMap::planner_points);
        let at = self.estimate.map(|e| e.position);
        let (Some(points), Some(at), Some(cfg)) = (points, at, self.executor_config()) else {
            self.emit(
                json!({"event": "homing_failed", "reason": "no map or no estimate at takeover"}),
            );
            self.post(Event::HomingFailed);
            return;
        };
        let lost = self.stats.lost_s;
        let takeover_s = lost.map(|l| self.now() - l);
        self.emit(json!({
            "event": "homing_started", "from": [at.x, at.y], "keyframes": points.len(),
            "control_after_loss_s": takeover_s, "strategy": self.cfg.homing.strategy,
        }));
        // The map and the first plan are built off the loop (a huge map takes long); the
        // hold stream goes on meanwhile.
        self.homing_seq += 1;
        let seq = self.homing_seq;
        let tx = self.plans_tx.clone();
        tokio::task::spawn_blocking(move || {
            let t = std::time::Instant::now(); // CPU time taken, whatever the daemon's clock
            let executor = Executor::start(cfg, points, at).map(|(mut ex, p)| {
                ex.offload_plans();
                (ex, p)
            });
            let took_s = t.elapsed().as_secs_f64();
            let _ = tx.blocking_send(Box::new(Planned::Start {
                seq,
                executor,
                took_s,
            }));
        });
    }

    /// Hands the executor's planner question, if it asked one, to a blocking thread.
    fn dispatch_plan(&mut self) {
        let Some(job): Option<PlanJob> = self.executor.as_mut().and_then(Executor::take_plan_job)
        else {
            return;
        };
        let tx = self.plans_tx.clone();
        tokio::task::spawn_blocking(move || {
            let _ = tx.blocking_send(Box::new(Planned::Step(job.run())));
        });
    }

    async fn on_planned(&mut self, p: Planned) {
        match p {
            Planned::Start {
                seq,
                executor,
                took_s,
            } => {
                if seq != self.homing_seq || !matches!(self.phase, Phase::Homing { .. }) {
                    // Stopped or started again meanwhile.
                    self.emit(
                        json!({"event": "plan", "first": true, "took_s": took_s, "used": false}),
                    );
                    return;
                }
                match executor {
                    Ok((ex, progress)) => {
                        self.emit(
                            json!({"event": "plan", "first": true, "took_s": took_s, "used": true}),
                        );
                        self.executor = Some(ex);
                        self.on_progress(progress).await;
                    }
                    Err(e) => {
                        self.emit(
                            json!({"event": "homing_failed", "reason": format!("planner: {e}")}),
                        );
                        self.post(Event::HomingFailed);
                    }
                }
            }
            Planned::Step(answer) => {
                let took_s = answer.took_s;
                let Some(ex) = self.executor.as_mut() else {
                    return;
                };
                let progress = ex.planned(answer);
                self.emit(json!({"event": "plan", "first": false, "took_s": took_s, "used": !progress.is_empty()}));
                self.on_progress(progress).await;
                self.dispatch_plan();
            }
        }
    }

    async fn on_progress(&mut self, progress: Vec<Progress>) {
        for p in progress {
            match p {
                Progress::Leg {
                    kind,
                    case,
                    direction,
                    from,
                } => {
                    self.stats.legs += 1;
                    let dist_home = from.norm();
                    let heading_deg =
                        direction.map(|d| d.x.atan2(d.y).to_degrees().rem_euclid(360.0));
                    // What the executor flies now: follow waypoints, or a shortcut's line.
                    let (waypoints, max_m) = match self.executor.as_ref().map(Executor::leg) {
                        Some(ActiveLeg::Follow { waypoints, .. }) => (
                            waypoints.iter().map(|w| [w.x, w.y]).collect::<Vec<_>>(),
                            None,
                        ),
                        Some(ActiveLeg::Shortcut { max_m, .. }) => (Vec::new(), Some(*max_m)),
                        _ => (Vec::new(), None),
                    };
                    let leg = json!({
                        "event": "leg", "kind": kind, "case": case, "from": [from.x, from.y],
                        "heading_deg": heading_deg, "home_m": dist_home,
                        "waypoints": waypoints, "max_m": max_m,
                        "direction": direction.map(|d| [d.x, d.y]),
                    });
                    if let Some(ex) = &self.executor {
                        let h = &self.cfg.homing;
                        let req = record::plan_request(ex.map(), from, h.alpha_deg, &h.strategy);
                        self.recorder
                            .plan(self.started.elapsed().as_secs_f64(), req, leg.clone());
                    }
                    self.emit(leg);
                    let text = match heading_deg {
                        Some(h) => format!("Homeward: {kind} {h:.0} deg, home {dist_home:.0} m"),
                        None => format!("Homeward: {kind}, home {dist_home:.0} m"),
                    };
                    self.say(MavSeverity::MAV_SEVERITY_INFO, &text).await;
                }
                Progress::Arrived => {
                    // Over home by the estimate; the hand-over waits until the vehicle has
                    // stopped there (see `settle_at_home`).
                    self.arrived_s = Some(self.now());
                    self.emit(json!({"event": "over_home", "estimate": self.estimate.map(|e| [e.position.x, e.position.y])}));
                }
                Progress::Fault(why) => {
                    self.arrived_s = None;
                    self.emit(json!({"event": "homing_failed", "reason": why}));
                    if self.outage.is_some() {
                        self.feed.stopped = Some(why.clone());
                        self.emit(json!({"event": "feed_stopped", "reason": why}));
                    }
                    self.say(
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        "Homeward: homing failed, LAND",
                    )
                    .await;
                    self.post(Event::HomingFailed);
                }
            }
        }
    }

    /// The position to fly by: the outage estimate, or the autopilot's (GPS) position.
    fn position(&self) -> Option<EnuM> {
        match (self.outage, self.estimate) {
            (Some(_), Some(e)) => Some(e.position),
            _ => self.vehicle.enu().map(|p| p.horizontal()),
        }
    }

    /// A zero-velocity setpoint (a hold before a takeover, a brake on a quiet source), timed
    /// and recorded as `kind`.
    async fn send_zero_velocity(&mut self, t: f64, time_boot_ms: u32, kind: &str) {
        let stop = Setpoint {
            vel_m_s: EnuM::new(0.0, 0.0),
            up_m_s: 0.0,
        };
        self.link
            .send(&mav::velocity_setpoint(self.target, time_boot_ms, stop))
            .await;
        self.timing.setpoint_sent(t);
        self.recorder.setpoint(t, kind, None, &stop, None);
    }

    fn height_up_m(&self) -> Option<f64> {
        match self.vehicle.local {
            Some(l) => Some(-l.position.down_m),
            None => self.vehicle.global.map(|g| g.rel_alt_m),
        }
    }

    /// Hold setpoints go out only where they cannot disturb the flight: PX4 stores them
    /// outside OFFBOARD (its entry needs the stream), but ArduPilot acts on them at once in
    /// GUIDED (a zero velocity would cancel a takeover or a companion's own GUIDED flight),
    /// so there they wait for our mode request.
    fn hold_allowed(&self) -> bool {
        match self.vehicle.flavour {
            Some(Flavour::Px4) => true,
            Some(Flavour::ArduPilot) => !matches!(self.phase, Phase::Monitoring),
            None => false,
        }
    }

    /// The daemon's clock (since start) in nanoseconds: the time base of every `usec` and
    /// `time_boot_ms` it sends, and of its TIMESYNC.
    fn clock_ns(&self) -> i64 {
        i64::try_from(self.started.elapsed().as_nanos()).unwrap_or(i64::MAX)
    }

    fn time_boot_ms(&self) -> u32 {
        (self.started.elapsed().as_millis() % u128::from(u32::MAX)) as u32
    }

    /// Over home: the autopilot gets the vehicle (LAND, or the hand-back mode) only once it
    /// has stopped there, by its own velocity (aided by the daemon's estimate): measured on
    /// ArduCopter SITL, a LAND switched at 5 m/s over home (a copter brakes seconds after its
    /// setpoint does) touched down 16 m away. At most [`SETTLE_MAX_S`] of waiting.
    async fn settle_at_home(&mut self) {
        let Some(since) = self.arrived_s else {
            return;
        };
        let t = self.now();
        let speed = self
            .vehicle
            .global
            .map(|g| g.vel_ned_m_s[0].hypot(g.vel_ned_m_s[1]));
        let near = self
            .estimate
            .map(|e| e.position)
            .or_else(|| self.position())
            .is_some_and(|p| p.norm() <= SETTLE_RADIUS_M);
        let still = near && speed.is_some_and(|v| v <= SETTLE_SPEED_M_S);
        if !(still || t - since >= SETTLE_MAX_S) {
            return;
        }
        self.arrived_s = None;
        let flown = self.executor.as_ref().map_or(0.0, |e| e.flown_m);
        let est = self.estimate.map(|e| [e.position.x, e.position.y]);
        let stats = self.stats;
        let source = self.source.as_ref().and_then(|s| s.stats());
        self.emit(json!({
            "event": "arrived", "flown_m": flown, "estimate": est,
            "legs": stats.legs, "fixes": stats.fixes, "source": source,
            "control_after_loss_s": stats.control_s.zip(stats.lost_s).map(|(c, l)| c - l),
            "settled": still, "settle_s": t - since, "speed_m_s": speed,
        }));
        self.post(Event::ArrivedHome);
    }

    async fn on_control_tick(&mut self) {
        let t = self.now();
        // GPS_RAW_INT missing counts against the GPS only while the rest of the link talks:
        // a silent link is a link problem (handled as such), not a GPS failure.
        if self.last_heard_s.is_some_and(|s| t - s < 0.5) {
            let h = self.detector.on_tick(t);
            self.on_health(h).await;
        }
        // Position source.
        let outputs = match (&mut self.source, self.outage) {
            (Some(s), Some(_)) => s.poll(t),
            (Some(s), None) => {
                s.poll(t); // keep its input drained
                Vec::new()
            }
            _ => Vec::new(),
        };
        for o in outputs {
            let (Output::Estimate(e) | Output::Fix(e)) = o;
            if !e.is_finite() {
                self.rejected_estimates += 1;
                if self.rejected_estimates.is_power_of_two() {
                    self.emit(json!({"event": "rejected", "reason": format!("position source: non-finite estimate {e:?}"), "count": self.rejected_estimates}));
                }
                continue;
            }
            match o {
                Output::Estimate(e) => {
                    let ap = self.vehicle.enu().map(|p| p.horizontal());
                    self.recorder.estimate(t, &e, ap);
                    self.estimate = Some(e);
                }
                Output::Fix(e) => {
                    let kfs = self.map.as_ref().map_or(&[][..], |m| m.keyframes());
                    self.recorder.fix(t, &e, self.estimate.as_ref(), kfs);
                    // A jump is a reset for the autopilot's estimator (it re-initialises its
                    // position on it); the usual fix moves the estimate by well under a metre
                    // and is fused as any other measurement.
                    let jump_m = self.estimate.map_or(0.0, |p| p.position.dist(e.position));
                    if jump_m > RESET_JUMP_M {
                        self.feed.resets = self.feed.resets.wrapping_add(1);
                    }
                    self.estimate = Some(e);
                    self.stats.fixes += 1;
                    let (p, asked) = match &mut self.executor {
                        Some(ex) => {
                            let was = ex.plans;
                            (ex.on_fix(e.position), ex.plans > was)
                        }
                        None => (Vec::new(), false),
                    };
                    self.dispatch_plan();
                    self.emit(json!({"event": "fix", "position": [e.position.x, e.position.y], "sigma_m": e.sigma_m, "autopilot_t_s": e.autopilot_t_s, "replanned": asked || !p.is_empty()}));
                    self.on_progress(p).await;
                }
            }
        }
        if self.executor.is_some()
            && self.outage.is_some()
            && self
                .estimate
                .is_some_and(|e| t - e.time_s > ESTIMATE_STALE_S)
        {
            let age = self.estimate.map_or(0.0, |e| t - e.time_s);
            let why = format!(
                "position source silent for {age:.1} s ({})",
                self.source_unavailable.as_deref().unwrap_or("no estimate")
            );
            self.executor = None;
            self.on_progress(vec![Progress::Fault(why)]).await;
        }
        // Setpoints.
        let alt = self.height_up_m().unwrap_or(self.cfg.homing.altitude_m);
        let ms = self.time_boot_ms();
        let quiet_s = match (self.outage, self.estimate) {
            (Some(_), Some(e)) if self.executor.is_some() => Some(t - e.time_s),
            _ => None,
        }
        .filter(|age| *age > ESTIMATE_BRAKE_S);
        if quiet_s.is_some() != self.braking {
            self.braking = quiet_s.is_some();
            self.emit(json!({"event": "braking", "on": self.braking, "estimate_age_s": quiet_s}));
        }
        if quiet_s.is_some() {
            // No estimate for a while: stop where the vehicle is (its own velocity estimate
            // still holds for seconds on the IMU) rather than fly on blind.
            self.send_zero_velocity(t, ms, "brake").await;
        } else if let (Some(pos), Some(ex)) = (self.position(), &mut self.executor) {
            let (sp, progress) = ex.step(pos, alt);
            let target = match ex.leg() {
                ActiveLeg::Follow {
                    waypoints, next, ..
                } => waypoints.get(*next).map(|w| [w.x, w.y]),
                _ => None,
            };
            // Over home: a position setpoint there, at the height flown now, in the
            // autopilot's local frame (home frame + the measured EKF-origin offset).
            let hold_at = match (ex.leg(), self.vehicle.local, self.ned_offset) {
                (ActiveLeg::Home, Some(l), Some((dn, de))) => {
                    Some(*self.hold_at.get_or_insert(NedM {
                        north_m: ex.map().goal().y + dn,
                        east_m: ex.map().goal().x + de,
                        down_m: l.position.down_m,
                    }))
                }
                _ => {
                    self.hold_at = None;
                    None
                }
            };
            let msg = match hold_at {
                Some(ned) => mav::position_setpoint(self.target, ms, ned),
                None => mav::velocity_setpoint(self.target, ms, sp),
            };
            self.link.send(&msg).await;
            self.timing.setpoint_sent(t);
            let kind = if hold_at.is_some() {
                "position"
            } else {
                "velocity"
            };
            let ned = hold_at.map(|n| [n.north_m, n.east_m, n.down_m]);
            self.recorder.setpoint(t, kind, Some(pos), &sp, ned);
            if t - self.last_setpoint_log_s >= SETPOINT_LOG_S {
                // The flight record's trace of the homing: where the daemon believed the
                // vehicle was, what it asked for, and towards what.
                self.last_setpoint_log_s = t;
                self.emit(json!({
                    "event": "setpoint", "position": [pos.x, pos.y],
                    "vel_m_s": [sp.vel_m_s.x, sp.vel_m_s.y], "up_m_s": sp.up_m_s,
                    "target": target, "hold_ned": hold_at.map(|n| [n.north_m, n.east_m, n.down_m]),
                }));
            }
            self.on_progress(progress).await;
            self.dispatch_plan();
            if t - self.last_progress_s >= 10.0 {
                self.last_progress_s = t;
                let text = format!("Homeward: homing, {:.0} m to home", pos.norm());
                self.say(MavSeverity::MAV_SEVERITY_INFO, &text).await;
            }
        } else if self.hold && self.hold_allowed() {
            let ms = self.time_boot_ms();
            self.send_zero_velocity(t, ms, "hold").await;
        } else {
            self.timing.setpoints_paused();
        }
        self.settle_at_home().await;
        self.feed_vision().await;
        self.update_source_set().await;
        self.fsm_event(Event::Tick).await;
        if t - self.last_watchdog_s >= 1.0 {
            self.last_watchdog_s = t;
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
        }
    }

    /// VISION_POSITION_ESTIMATE (+ VISION_SPEED_ESTIMATE on ArduPilot): during an outage
    /// each new estimate once, in the autopilot's local frame; on ArduPilot before it too,
    /// each new LOCAL_POSITION_NED echoed (its VisOdom pre-arm check and the source switch
    /// want the stream running; source set 1 ignores it). Nothing is ever sent twice: when
    /// the source stops producing, the feed stops, and the autopilot's own no-aid failsafe
    /// can act (a frozen position re-sent as new would keep its position "valid").
    async fn feed_vision(&mut self) {
        let Some(flavour) = self.vehicle.flavour else {
            return;
        };
        if self.source.is_none() || !self.cfg.homing.enabled {
            return;
        }
        let Some(local) = self.vehicle.local else {
            return;
        };
        let now_us = self.started.elapsed().as_micros() as u64;
        let vel_down_m_s = self.vehicle.global.map_or(0.0, |g| g.vel_ned_m_s[2]);
        let attitude_rad = self
            .vehicle
            .attitude
            .map_or([0.0; 3], |a| [a.roll_rad, a.pitch_rad, a.yaw_rad]);
        // Stamped with the instant the estimate is for (its camera frame's, on the daemon's
        // clock), not the send time: the autopilot's jitter correction learns the link's
        // offset from the least-delayed messages, and the pipeline's latency then shows as
        // the lag it is (VISO_DELAY_MS on ArduPilot).
        let feed = match (self.outage, self.estimate) {
            (Some(_), Some(e)) => {
                if self.feed.stopped.is_some() || e.time_s <= self.feed.last_estimate_s {
                    return;
                }
                self.feed.last_estimate_s = e.time_s;
                let (dn, de) = self.ned_offset.unwrap_or((0.0, 0.0));
                let at_us = (e.time_s.max(0.0) * 1e6) as u64;
                VisionFeed {
                    usec: at_us.min(now_us),
                    position: NedM {
                        north_m: e.position.y + dn,
                        east_m: e.position.x + de,
                        down_m: local.position.down_m,
                    },
                    attitude_rad,
                    vel_ned_m_s: [e.vel_m_s.y, e.vel_m_s.x, vel_down_m_s],
                    sigma_m: e.sigma_m.max(0.1),
                    vel_sigma_m_s: VISION_VEL_SIGMA_M_S,
                    reset_counter: self.feed.resets,
                }
            }
            (None, _) if flavour == Flavour::ArduPilot => {
                if local.time_s <= self.feed.last_local_s {
                    return;
                }
                self.feed.last_local_s = local.time_s;
                let v = self.vehicle.global.map_or([0.0; 3], |g| g.vel_ned_m_s);
                VisionFeed {
                    usec: (local.time_s.max(0.0) * 1e6) as u64,
                    position: local.position,
                    attitude_rad,
                    vel_ned_m_s: v,
                    sigma_m: 0.5,
                    vel_sigma_m_s: VISION_VEL_SIGMA_M_S,
                    reset_counter: self.feed.resets,
                }
            }
            _ => return,
        };
        self.link.send(&mav::vision_estimate(&feed)).await;
        if flavour == Flavour::ArduPilot && self.cfg.estimator.feed_velocity {
            self.link.send(&mav::vision_speed(&feed)).await;
        }
    }

    async fn on_health(&mut self, h: GpsHealth) {
        let was_lost = self.health.is_lost();
        let changed = health_name(&h) != health_name(&self.health);
        self.health = h;
        if changed {
            self.emit(
                json!({"event": "gps", "health": health_name(&h), "detail": format!("{h:?}")}),
            );
            let (sev, text) = match h {
                GpsHealth::Lost { reason, .. } => (
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("Homeward: GPS lost ({reason})"),
                ),
                GpsHealth::Healthy => (
                    MavSeverity::MAV_SEVERITY_INFO,
                    "Homeward: GPS healthy".to_string(),
                ),
                _ => (MavSeverity::MAV_SEVERITY_DEBUG, String::new()),
            };
            if !text.is_empty() {
                self.say(sev, &text).await;
            }
        }
        if h.is_lost() != was_lost {
            if h.is_lost() {
                self.begin_outage().await;
            } else {
                self.end_outage().await;
            }
            self.fsm_event(Event::GpsLost(h.is_lost())).await;
        }
    }

    async fn begin_outage(&mut self) {
        let t = self.now();
        self.stats = HomingStats {
            lost_s: Some(t),
            ..HomingStats::default()
        };
        self.outage = Some(Outage { lost_s: t });
        let start = self
            .last_good
            .or_else(|| self.vehicle.enu().map(|p| (p.horizontal(), t)));
        let (Some(src), Some((at, at_s))) = (&mut self.source, start) else {
            self.emit(json!({"event": "outage", "estimator": null}));
            if self.source.is_some() {
                // Lost before the daemon knew where the vehicle was (started mid-outage):
                // there is nothing to fly home from.
                let why = "outage began with no known position: not on the map";
                self.off_map = Some(why.into());
                self.emit(json!({"event": "no_takeover", "reason": why}));
                self.say(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    "Homeward: no position, no takeover",
                )
                .await;
                self.update_ready().await;
            }
            return;
        };
        if let Some(pts) = self.map.as_ref().and_then(KeyframeMap::planner_points) {
            src.set_map(&pts);
        }
        src.begin_outage(at, at_s, t);
        let vel_m_s = self.vehicle.global.map_or(EnuM::new(0.0, 0.0), |g| {
            EnuM::new(g.vel_ned_m_s[1], g.vel_ned_m_s[0])
        });
        // The last good position is from before the debounce (0.5 s at 8 m/s: 4 m behind):
        // carried to now on its velocity, so the first estimate the autopilot gets does not
        // step back (measured on ArduCopter SITL: a 4-5 m step, then an EKF failsafe).
        let ahead_s = (t - at_s).clamp(0.0, 2.0);
        self.feed.resets = self.feed.resets.wrapping_add(1);
        self.estimate = Some(Estimate {
            time_s: t,
            position: at + vel_m_s * ahead_s,
            vel_m_s,
            sigma_m: 0.5,
            autopilot_t_s: None,
            since_fix_m: 0.0,
            matched_keyframe: None,
        });
        let name = src.name();
        self.emit(
            json!({"event": "outage", "estimator": name, "from": [at.x, at.y], "good_at_s": at_s}),
        );
        // The planner joins the start to the last keyframe as a mapped segment: that holds
        // for the few metres flown since the GPS was last good, not for a start elsewhere
        // (a restart during homing, a map stopped long ago).
        let limit_m = (4.0 * self.cfg.mapping.keyframe_spacing_m).max(30.0);
        let last = self
            .map
            .as_ref()
            .and_then(|m| m.keyframes().last())
            .map(|k| k.enu.horizontal());
        if let Some(k) = last
            && k.dist(at) > limit_m
        {
            self.off_map = Some(format!(
                "outage starts {:.0} m from the last keyframe (limit {limit_m:.0} m): not on the map",
                k.dist(at)
            ));
            let why = self.off_map.clone();
            self.emit(json!({"event": "no_takeover", "reason": why}));
            self.say(
                MavSeverity::MAV_SEVERITY_WARNING,
                "Homeward: not on the map, no takeover",
            )
            .await;
        }
        self.update_ready().await;
        self.update_source_set().await;
    }

    async fn end_outage(&mut self) {
        let lasted = self.outage.map(|o| self.now() - o.lost_s);
        self.outage = None;
        self.off_map = None;
        if let Some(s) = &mut self.source {
            s.end_outage();
        }
        self.estimate = None;
        self.feed.stopped = None;
        self.emit(json!({"event": "outage_over", "lasted_s": lasted}));
        self.update_source_set().await;
        if self.cfg.homing.on_gps_recovery == OnGpsRecovery::Finish
            && let Some(ex) = &mut self.executor
        {
            let p = ex.gps_back();
            self.on_progress(p).await;
        }
    }

    /// ArduPilot's EKF source set follows one rule: set 2 (vision) while the daemon feeds
    /// fresh estimates in an outage to a vehicle in the air, set 1 otherwise (only once it
    /// ever left set 1). So a camera that dies, or a daemon that gives up, leaves ArduPilot
    /// on a set whose failsafe lands in place, not on one that waits for vision data that
    /// never comes; and a vehicle on the ground keeps the set its pilot armed it with (found
    /// by the in-process tests: a GPS loss on the ground switched it to set 2).
    async fn update_source_set(&mut self) {
        if self.vehicle.flavour != Some(Flavour::ArduPilot) {
            return;
        }
        let t = self.now();
        let vision = self.outage.is_some()
            && self.vehicle.airborne
            && self.cfg.homing.enabled
            && self.feed.stopped.is_none()
            && self.params.blocking.is_none()
            && self.estimate.is_some_and(|e| t - e.time_s < FEED_FRESH_S);
        let wanted = if vision { 2 } else { 1 };
        match self.source_set {
            Some(s) if s.wanted == wanted => {}
            None if wanted == 1 => {}
            _ => self.want_source_set(wanted).await,
        }
    }

    async fn want_source_set(&mut self, set: u8) {
        let t = self.now();
        self.source_set = Some(SourceSet {
            wanted: set,
            acked: false,
            sent_s: t,
            attempts: 1,
        });
        self.link.send(&mav::ekf_source_set(self.target, set)).await;
        self.emit(json!({"event": "ekf_source_set", "set": set}));
    }

    /// The map's file and the event writers: hand over waiting keyframes, say when writing
    /// fails and when it recovers (once each), and how many event lines were dropped.
    fn check_writers(&mut self) {
        let disk = self.map.as_mut().map(|m| {
            m.pump();
            m.disk()
        });
        if let Some(d) = disk
            && d.writer.error != self.map_disk_error
        {
            self.map_disk_error.clone_from(&d.writer.error);
            match &d.writer.error {
                Some(e) => self.emit(json!({"event": "error", "text": format!("map.jsonl: {e}: keyframes kept in memory, writing retried every second"), "unsaved": d.unsaved, "pending": d.pending})),
                None => self.emit(json!({"event": "map_disk_ok", "unsaved": d.unsaved, "pending": d.pending})),
            }
        }
        if self.events_dropped != self.events_dropped_reported {
            self.events_dropped_reported = self.events_dropped;
            let n = self.events_dropped;
            self.emit(json!({"event": "warning", "text": "event lines dropped: an output queue was full", "dropped": n}));
        }
    }

    async fn on_slow_tick(&mut self) {
        let t = self.now();
        self.check_writers();
        let foreign = self.link.foreign_datagrams();
        // At most one warning per 10 s while a flood lasts.
        if foreign > self.foreign_reported && t - self.foreign_warned_s >= 10.0 {
            self.foreign_warned_s = t;
            let new = foreign - self.foreign_reported;
            self.foreign_reported = foreign;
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

    async fn update_ready(&mut self) {
        let t = self.now();
        let map_ok = self.map.as_ref().is_some_and(KeyframeMap::has_way_home);
        let unavailable = self.source.as_mut().and_then(|s| s.unavailable(t));
        if unavailable != self.source_unavailable {
            self.emit(json!({"event": "position_source", "ready": unavailable.is_none(), "why_not": unavailable}));
            self.source_unavailable.clone_from(&unavailable);
        }
        let ready = map_ok
            && self.source.is_some()
            && unavailable.is_none()
            && self.executor_config().is_some()
            && self.off_map.is_none()
            && self.params.blocking.is_none();
        if ready != self.ready {
            self.ready = ready;
            let why = self
                .params
                .blocking
                .clone()
                .or_else(|| self.off_map.clone())
                .or_else(|| self.map.as_ref().and_then(KeyframeMap::unusable_reason))
                .or(unavailable)
                .unwrap_or_default();
            self.emit(json!({"event": "ready", "ready": ready, "why_not": why}));
            self.fsm_event(Event::Ready(ready)).await;
        }
    }

    async fn on_message(&mut self, m: MavMessage) {
        let t = self.now();
        self.last_heard_s = Some(t);
        if !self.link_up {
            self.link_up = true;
            let (s, c) = (self.target.system, self.target.component);
            self.emit(json!({"event": "link_up", "system": s, "component": c}));
        }
        let ch = self.vehicle.on_message(&m, t);
        if let Some(why) = self.vehicle.rejected.pop() {
            // At a falling rate per message (ArduPilot sends lat/lon 0 at 50 Hz for its
            // first seconds): the 1st, 2nd, 4th, 8th, ... of each kind.
            let kind = why.split(':').next().unwrap_or_default().to_string();
            let n = {
                let n = self.rejected_kinds.entry(kind).or_insert(0);
                *n += 1;
                *n
            };
            if n.is_power_of_two() {
                self.emit(json!({"event": "rejected", "reason": why, "count": n}));
            }
        }
        if ch.flavour
            && let Some(f) = self.vehicle.flavour
        {
            self.emit(json!({"event": "autopilot", "flavour": format!("{f:?}")}));
        }
        if ch.home {
            self.on_home().await;
        }
        match &m {
            MavMessage::HEARTBEAT(_) => {
                let armed = self.vehicle.armed;
                if let Some(deleted) = self.recorder.vehicle_armed(armed, wall_s()) {
                    self.emit_record(deleted);
                }
                if self.was_armed == Some(false) && armed {
                    self.on_new_flight();
                }
                if self.was_armed.is_none() {
                    self.resume_flight().await;
                }
                self.was_armed = Some(armed);
                if let Some(mode) = self.vehicle.mode() {
                    let e = Event::Vehicle {
                        armed,
                        airborne: self.vehicle.airborne,
                        mode,
                    };
                    self.fsm_event(e).await;
                }
            }
            MavMessage::EXTENDED_SYS_STATE(_) if ch.vehicle => {
                if let Some(mode) = self.vehicle.mode() {
                    let e = Event::Vehicle {
                        armed: self.vehicle.armed,
                        airborne: self.vehicle.airborne,
                        mode,
                    };
                    self.fsm_event(e).await;
                }
            }
            MavMessage::GPS_RAW_INT(g) => {
                self.last_gps_s = Some(t);
                let h = self.detector.on_sample(&GpsSample::from_gps_raw(g, t));
                self.on_health(h).await;
            }
            MavMessage::GLOBAL_POSITION_INT(_) if ch.global => self.on_global(t).await,
            MavMessage::ATTITUDE(a) => self.feed_pose(a.time_boot_ms, t),
            MavMessage::COMMAND_ACK(a) => {
                let accepted = a.result == MavResult::MAV_RESULT_ACCEPTED;
                match a.command {
                    MavCmd::MAV_CMD_DO_SET_MODE => {
                        self.emit(json!({"event": "ack", "command": "DO_SET_MODE", "result": format!("{:?}", a.result)}));
                        if self.control_requested {
                            self.fsm_event(Event::ModeAck { accepted }).await;
                        }
                    }
                    MavCmd::MAV_CMD_SET_EKF_SOURCE_SET => {
                        self.emit(json!({"event": "ack", "command": "SET_EKF_SOURCE_SET", "result": format!("{:?}", a.result)}));
                        if let Some(ss) = &mut self.source_set {
                            ss.acked = true;
                        }
                    }
                    _ => {}
                }
            }
            MavMessage::PARAM_VALUE(p) => {
                let name = p
                    .param_id
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string();
                let Some(f) = self.vehicle.flavour else {
                    return;
                };
                if let Some(rule) = mav::param_rules(f).iter().find(|r| r.name == name)
                    && !self.params.answered.contains(&name)
                {
                    let value = mav::param_number(f, p);
                    let ok = (rule.ok)(value);
                    self.emit(json!({"event": "param", "name": name, "value": value, "expected": rule.want, "ok": ok, "required": rule.required}));
                    if !ok && rule.required {
                        let why = format!(
                            "{name} = {value}: the autopilot ignores the daemon's estimates (want {}); no takeover",
                            rule.want
                        );
                        self.emit(json!({"event": "no_takeover", "reason": why}));
                        self.params.blocking = Some(why);
                        let text = format!("Homeward: {name}={value}, no vision takeover");
                        self.say(MavSeverity::MAV_SEVERITY_CRITICAL, &text).await;
                        self.update_ready().await;
                    } else if !ok {
                        let text = format!("Homeward: {name} is {value} (want {})", rule.want);
                        self.say(MavSeverity::MAV_SEVERITY_WARNING, &text).await;
                    }
                    self.params.answered.push(name);
                }
            }
            MavMessage::TIMESYNC(ts) => {
                let now_ns = self.clock_ns();
                if ts.tc1 == 0 {
                    // A request: our time, on the clock our `usec` stamps are on.
                    self.link
                        .send(&mav::timesync(now_ns, ts.ts1, self.target))
                        .await;
                } else {
                    self.timesync.on_answer(ts.tc1, ts.ts1, now_ns);
                }
            }
            MavMessage::STATUSTEXT(s) => {
                let text = s
                    .text
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string();
                self.emit(json!({"event": "autopilot_text", "severity": format!("{:?}", s.severity), "text": text}));
            }
            _ => {}
        }
    }

    async fn on_home(&mut self) {
        let Some(frame) = &self.vehicle.home else {
            return;
        };
        let home = frame.origin();
        let result = match &mut self.map {
            Some(m) => m.new_flight(home, wall_s()),
            None => KeyframeMap::open(
                &self.cfg.mapping.state_dir,
                home,
                self.cfg.mapping.keyframe_spacing_m,
                wall_s(),
            )
            .map(|(m, r)| {
                self.map = Some(m);
                r
            }),
        };
        match result {
            Ok(r) => {
                if let Some(s) = &mut self.source {
                    let reuse = r.archived.is_none();
                    s.open_map(&self.cfg.mapping.state_dir, home, reuse, wall_s());
                }
                let n = self.map.as_ref().map_or(0, |m| m.keyframes().len());
                // A map loaded from disk (a daemon restarted mid-flight) goes into the flight
                // record first, so its folder holds the whole map the homing uses.
                let t = self.now();
                if r.loaded > 0
                    && let Some(m) = &self.map
                {
                    for (i, k) in m.keyframes().iter().enumerate() {
                        self.recorder.keyframe(t, i + 1, k);
                    }
                }
                self.emit(json!({
                    "event": "map", "home": [home.lat_deg, home.lon_deg, home.alt_m],
                    "loaded": r.loaded, "skipped_lines": r.skipped_lines,
                    "archived": r.archived.map(|p| p.display().to_string()),
                    "archived_why": r.archived_why, "keyframes": n,
                }));
                self.prune_archives();
            }
            Err(e) => {
                let text = format!("map in {:?}: {e}", self.cfg.mapping.state_dir);
                self.emit(json!({"event": "error", "text": text}));
            }
        }
        self.update_ready().await;
    }

    /// Keeps `mapping.keep_archives` archived maps of each kind (at a new flight: on the
    /// ground, so the few deletes do not matter to the control loop).
    fn prune_archives(&mut self) {
        match super::map::prune_archives(
            &self.cfg.mapping.state_dir,
            self.cfg.mapping.keep_archives,
        ) {
            Ok(d) if d.is_empty() => {}
            Ok(d) => {
                let files: Vec<String> = d.iter().map(|p| p.display().to_string()).collect();
                self.emit(json!({"event": "archives_pruned", "deleted": files}));
            }
            Err(e) => {
                let text = format!("pruning archived maps: {e}");
                self.emit(json!({"event": "error", "text": text}));
            }
        }
    }

    /// Says where the flight record goes (and what the retention limit deleted), or why it
    /// cannot be written.
    fn emit_record(&mut self, deleted: Vec<std::path::PathBuf>) {
        if let Some(e) = self.recorder.error.take() {
            self.emit(json!({"event": "error", "text": e}));
        }
        if let Some(dir) = self.recorder.dir() {
            let dir = dir.display().to_string();
            let deleted: Vec<String> = deleted.iter().map(|p| p.display().to_string()).collect();
            let v = record::RECORD_VERSION;
            self.emit(
                json!({"event": "record", "dir": dir, "homeward_record": v, "deleted": deleted}),
            );
        }
    }

    fn on_new_flight(&mut self) {
        let _ = std::fs::remove_file(self.flight_file());
        if let (Some(s), Some(home)) = (&mut self.source, &self.vehicle.home) {
            s.open_map(&self.cfg.mapping.state_dir, home.origin(), false, wall_s());
        }
        let Some(home) = self.vehicle.home.as_ref().map(|f| f.origin()) else {
            return;
        };
        if let Some(m) = &mut self.map {
            match m.new_flight(home, wall_s()) {
                Ok(r) => {
                    let archived = r.archived.map(|p| p.display().to_string());
                    self.emit(json!({"event": "map", "new_flight": true, "archived": archived, "archived_why": r.archived_why, "keyframes": 0}));
                    self.prune_archives();
                }
                Err(e) => {
                    let text = format!("new flight map: {e}");
                    self.emit(json!({"event": "error", "text": text}));
                }
            }
        }
    }

    /// Whether the autopilot's position is GPS-corrected now: healthy *and* vouched for by a
    /// recent GPS_RAW_INT (the detector starts healthy before its first sample, and a
    /// restarted daemon must not map, or start an outage from, positions the GPS never
    /// confirmed).
    fn gps_confirmed(&self, t: f64) -> bool {
        self.health == GpsHealth::Healthy
            && self.outage.is_none()
            && self
                .last_gps_s
                .is_some_and(|s| t - s <= self.cfg.gps_loss.timeout_s)
    }

    /// One pose for the vision thread, at an ATTITUDE's `time_boot_ms`: that attitude, the
    /// height above the ground ([`Self::height_above_ground_m`]), and (while the GPS is
    /// confirmed and the vehicle flies) the position, moved by the reported velocity from the
    /// GLOBAL_POSITION_INT's time to this one (at most 200 ms apart).
    fn feed_pose(&mut self, time_boot_ms: u32, t: f64) {
        let Some(a) = self.vehicle.attitude.filter(|_| self.pose_feed.is_some()) else {
            return;
        };
        if a.time_s != t {
            return; // this ATTITUDE was refused (not finite): no pose from a stale one
        }
        let flying = self.vehicle.armed && self.vehicle.airborne;
        let Some(height_m) = self.height_above_ground_m(t, flying) else {
            return;
        };
        let Some(feed) = &self.pose_feed else {
            return;
        };
        let gps_m = match (self.vehicle.global, &self.vehicle.home) {
            (Some(g), Some(home)) if flying && self.gps_confirmed(t) => {
                let dt_s = (f64::from(time_boot_ms) - f64::from(g.time_boot_ms)) / 1000.0;
                let p = home.to_enu(&g.position).horizontal();
                (dt_s.abs() <= 0.2).then(|| {
                    EnuM::new(p.x + g.vel_ned_m_s[1] * dt_s, p.y + g.vel_ned_m_s[0] * dt_s)
                })
            }
            _ => None,
        };
        feed.send(PoseSample {
            t_us: u64::from(time_boot_ms) * 1000,
            daemon_s: t,
            attitude: AttitudeRad {
                roll: a.roll_rad,
                pitch: a.pitch_rad,
                yaw: a.yaw_rad,
            },
            height_m,
            gps_m,
        });
    }

    /// The camera's height above the ground (docs/vision.md, "Height above the ground"):
    /// the downward rangefinder, else the ground height learnt while mapping, else the
    /// altitude above home. `None` below [`MIN_VISION_HEIGHT_M`].
    fn height_above_ground_m(&mut self, t: f64, flying: bool) -> Option<f64> {
        let up_m = self.height_up_m()?;
        let a = self.vehicle.attitude?;
        let gps = self.gps_confirmed(t);
        let at = if gps {
            self.vehicle.enu().map(|e| e.horizontal())
        } else {
            self.estimate.map(|e| e.position)
        };
        let range = super::ground::rangefinder_height_m(
            self.vehicle.range.as_ref(),
            a.roll_rad,
            a.pitch_rad,
            t,
        );
        let h = self.ground.select(up_m, at, range, gps && flying);
        if self.height_source.due(h.source, t) {
            let why = range.err().map(|r| format!("rangefinder: {r:?}"));
            self.emit(json!({"event": "height_source", "source": h.source.name(),
                "height_m": h.height_m, "up_m": up_m, "cells": self.ground.len(), "why": why}));
        }
        Some(h.height_m).filter(|h| h.is_finite() && *h >= MIN_VISION_HEIGHT_M)
    }

    async fn on_global(&mut self, t: f64) {
        let Some(enu) = self.vehicle.enu() else {
            return;
        };
        if !self.gps_confirmed(t) {
            return;
        }
        self.last_good = Some((enu.horizontal(), t));
        if let Some(l) = self.vehicle.local
            && (t - l.time_s).abs() < 0.2
        {
            let (dn, de) = (
                l.position.north_m - enu.north_m,
                l.position.east_m - enu.east_m,
            );
            self.ned_offset = Some(match self.ned_offset {
                None => (dn, de),
                Some((n0, e0)) => (n0 + 0.05 * (dn - n0), e0 + 0.05 * (de - e0)),
            });
        }
        if !(self.vehicle.armed && self.vehicle.airborne) {
            return;
        }
        let (Some(map), Some(g)) = (&mut self.map, self.vehicle.global) else {
            return;
        };
        let att = self
            .vehicle
            .attitude
            .map_or([0.0; 3], |a| [a.roll_rad, a.pitch_rad, a.yaw_rad]);
        match map.offer(g.position, att, wall_s()) {
            Ok(Some(k)) => {
                let n = map.keyframes().len();
                self.recorder.keyframe(t, n, &k);
                if n == 1 || n % 20 == 0 {
                    self.emit(json!({"event": "keyframe", "n": n, "enu": [k.enu.east_m, k.enu.north_m, k.enu.up_m]}));
                }
                if n <= 2 {
                    self.update_ready().await;
                }
            }
            Ok(None) => {}
            Err(e) => {
                let text = format!("keyframe not stored: {e}");
                self.emit(json!({"event": "error", "text": text}));
            }
        }
    }
}
