//! The daemon's configuration (`config/homeward.toml`): parsed with serde, unknown keys
//! refused (a typo must not fall back to a default in flight), then validated as a whole,
//! every error naming its key and the bad value.

use super::detector::DetectorConfig;
use crate::planner::{DriftBound, Strategy};
use crate::vision::VisionError;
use crate::vision::config::{CameraConfig, MapConfig, RelocConfig, VisionConfig, VoConfig};
use crate::vision::source::FrameAddress;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The whole configuration. Every section and key has a default; see `config/homeward.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// `[link]`: the MAVLink connection.
    pub link: LinkConfig,
    /// `[gps_loss]`: when the GPS counts as lost.
    pub gps_loss: DetectorConfig,
    /// `[homing]`: whether and how the daemon flies home.
    pub homing: HomingConfig,
    /// `[mapping]`: the keyframe map.
    pub mapping: MappingConfig,
    /// `[estimator]`: where the position comes from during the outage.
    pub estimator: EstimatorConfig,
    /// `[vision]`: the camera and the vision pipeline (`estimator.source = "vision"`).
    pub vision: VisionSection,
}

/// `[link]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcpout:HOST:PORT` or `serial:DEVICE:BAUD`.
    pub connection: String,
    /// Our MAVLink system id (normally the vehicle's).
    pub source_system: u8,
    /// Our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).
    pub source_component: u8,
    /// The autopilot's system id.
    pub target_system: u8,
    /// The autopilot's component id (1 = MAV_COMP_ID_AUTOPILOT1).
    pub target_component: u8,
    /// Our HEARTBEAT rate, Hz.
    pub heartbeat_hz: f64,
    /// Nothing from the autopilot for this long: the link is lost and is reopened, seconds.
    pub link_timeout_s: f64,
    /// Rate requested for GLOBAL_POSITION_INT, LOCAL_POSITION_NED and ATTITUDE, Hz.
    pub telemetry_hz: f64,
    /// MAVLink 2 message signing: a file holding the 32-byte secret key as 64 hex digits, or
    /// a passphrase whose SHA-256 is the key (as MAVProxy's `signing setup` and
    /// QGroundControl make it). Readable by its owner only. Unset: no signing.
    pub signing_key_file: Option<std::path::PathBuf>,
    /// With signing: the link id in our signatures (0-255).
    pub signing_link_id: u8,
    /// With signing: accept unsigned messages too (for a migration only: a forged unsigned
    /// message then counts as the autopilot's).
    pub accept_unsigned: bool,
}

/// Reads a signing key file (see [`LinkConfig::signing_key_file`]).
pub fn read_signing_key(path: &std::path::Path) -> Result<[u8; 32], String> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(path)
            .map_err(|e| format!("{}: {e}", path.display()))?
            .permissions()
            .mode();
        if mode & 0o077 != 0 {
            return Err(format!(
                "{}: readable by others (mode {:o}): chmod 600 it",
                path.display(),
                mode & 0o777
            ));
        }
    }
    let text = read_file(path)?;
    let text = text.trim();
    if text.is_empty() {
        return Err(format!("{}: empty", path.display()));
    }
    let hex: Option<Vec<u8>> = (text.len() == 64)
        .then(|| {
            (0..32)
                .map(|i| u8::from_str_radix(text.get(2 * i..2 * i + 2)?, 16).ok())
                .collect()
        })
        .flatten();
    Ok(match hex {
        Some(bytes) => {
            let mut key = [0u8; 32];
            key.copy_from_slice(&bytes);
            key
        }
        None => {
            use sha2::Digest;
            sha2::Sha256::digest(text.as_bytes()).into()
        }
    })
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            connection: "udpin:0.0.0.0:14540".into(),
            source_system: 1,
            source_component: 191,
            target_system: 1,
            target_component: 1,
            heartbeat_hz: 1.0,
            link_timeout_s: 3.0,
            telemetry_hz: 20.0,
            signing_key_file: None,
            signing_link_id: 1,
            accept_unsigned: false,
        }
    }
}

/// What to do on reaching home.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AtHome {
    /// Land (PX4 AUTO.LAND, ArduPilot LAND).
    Land,
    /// Hold position over home.
    Loiter,
    /// Give control back to the autopilot's own mode (position hold).
    HandBack,
}

/// What to do when GPS comes back during homing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OnGpsRecovery {
    /// Keep flying the homing to the end.
    Finish,
    /// Hand back to the autopilot's return-to-launch.
    Rtl,
}

/// `[homing]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HomingConfig {
    /// Take control on GPS loss at all (still only when armed and airborne).
    pub enabled: bool,
    /// Maximal angular drift of the estimator, degrees (the planner's alpha).
    pub alpha_deg: f64,
    /// Planner strategy (`homeward`, `paper`, `retrace`, `retrace-pruned`).
    pub strategy: String,
    /// Homing altitude above home, metres.
    pub altitude_m: f64,
    /// Horizontal speed while homing, m/s.
    pub speed_m_s: f64,
    /// Setpoint stream rate, Hz (PX4 needs >= 2 Hz; 10 Hz or more recommended).
    pub setpoint_hz: f64,
    /// At home: `land`, `loiter` or `hand-back`.
    pub at_home: AtHome,
    /// With `at_home = land`: over home the daemon keeps control and descends on its
    /// position setpoint (home, in the autopilot's local frame) to this height above home,
    /// metres, before it hands the touchdown to the autopilot's LAND; 0 hands over at the
    /// homing height. The autopilot's LAND holds the position it believes it is at when it
    /// starts: handed over at the homing height, a descent whose estimate the camera's fixes
    /// corrected on the way down moved the vehicle by the correction (docs/daemon.md).
    pub descend_to_m: f64,
    /// GPS back mid-homing: `finish` or `rtl`.
    pub on_gps_recovery: OnGpsRecovery,
}

impl Default for HomingConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            alpha_deg: 10.0,
            strategy: Strategy::DEFAULT.name().into(),
            altitude_m: 30.0,
            speed_m_s: 5.0,
            setpoint_hz: 20.0,
            at_home: AtHome::Land,
            descend_to_m: 3.0,
            on_gps_recovery: OnGpsRecovery::Finish,
        }
    }
}

/// `[mapping]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingConfig {
    /// Distance between keyframes of the geometric map, metres.
    pub keyframe_spacing_m: f64,
    /// Where the map and flight records are kept.
    pub state_dir: PathBuf,
    /// Archived maps kept (of each kind, the newest), and finished flight records
    /// (`STATE_DIR/flights/`); older ones are deleted.
    pub keep_archives: usize,
    /// Write a flight record folder per flight (`docs/flight-record.md`).
    pub record_flights: bool,
    /// Keyframes of the geometric map kept in memory at most (0 = no limit); beyond it the
    /// map is culled to 90 % keeping the way home (`src/daemon/map.rs`, "Culling"). The
    /// default, 50,000 (250 km of path at 5 m), keeps the planner's network near 15 MiB.
    pub max_keyframes: usize,
}

impl Default for MappingConfig {
    fn default() -> Self {
        Self {
            keyframe_spacing_m: 5.0,
            state_dir: PathBuf::from("/var/lib/homeward"),
            keep_archives: 20,
            record_flights: true,
            max_keyframes: 50_000,
        }
    }
}

/// Position source during the outage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EstimatorSource {
    /// Visual odometry and relocalization against the keyframe map.
    Vision,
    /// SIMULATION ONLY: odometry computed by the SITL fake from its ground truth. Accepted
    /// only together with `simulation = true`.
    SitlOdometry,
}

/// `[estimator]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// `vision`, or (simulation only) `sitl-odometry`.
    pub source: EstimatorSource,
    /// This configuration drives a simulation; required for simulation-only sources.
    pub simulation: bool,
    /// Also send the source's velocity (VISION_SPEED_ESTIMATE, ArduPilot only). Off by
    /// default: measured on ArduCopter SITL the visual-odometry velocity lagged by about
    /// 0.5 s and was off by 1-6 m/s in turns, and the EKF that trusted it drifted.
    pub feed_velocity: bool,
    /// `[estimator.sitl]`: settings of the simulation-only source (inert otherwise).
    pub sitl: SitlOdometrySettings,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            source: EstimatorSource::Vision,
            simulation: false,
            feed_velocity: false,
            sitl: SitlOdometrySettings::default(),
        }
    }
}

/// `[estimator.sitl]`: the SIMULATION-ONLY odometry source.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SitlOdometrySettings {
    /// Where the fake autopilot's `--truth-udp` datagrams arrive (HOST:PORT).
    pub truth_udp: String,
    /// Constant heading error of the simulated odometry, degrees (within +-alpha to respect
    /// the drift bound; beyond it to test the daemon's fault handling).
    pub heading_error_deg: f64,
    /// Scale error of the simulated odometry (0.02: 2 % long).
    pub scale_error: f64,
    /// A fix happens within this distance of the mapped path, metres.
    pub reloc_radius_m: f64,
    /// Noise of a fix (one sigma), metres.
    pub fix_noise_m: f64,
    /// Noise seed.
    pub seed: u64,
}

impl Default for SitlOdometrySettings {
    fn default() -> Self {
        Self {
            truth_udp: "127.0.0.1:14601".into(),
            heading_error_deg: 8.0,
            scale_error: 0.0,
            reloc_radius_m: 2.0,
            fix_noise_m: 0.3,
            seed: 0,
        }
    }
}

/// `[vision]`: the camera and the vision pipeline, used when `estimator.source = "vision"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VisionSection {
    /// Where frames come from: `sitl:HOST:PORT` (the SITL renderer), `device:N` (V4L2),
    /// `gst:PIPELINE` (GStreamer, ending in appsink), `file:PATH` or `dir:PATH` (replays).
    pub frames: String,
    /// `[vision.camera]`: intrinsics, distortion, mount (all of width_px, height_px, fx_px,
    /// fy_px, cx_px, cy_px when given). Absent: the SITL renderer's camera, which is
    /// accepted only for `sitl:` and `dir:` frames; a real camera (`device:`, `gst:`,
    /// `file:`) without its calibration gives no position source (mapping and monitoring
    /// only, and the daemon says why).
    pub camera: Option<CameraConfig>,
    /// `[vision.vo]`: visual odometry.
    pub vo: VoConfig,
    /// `[vision.map]`: the descriptor keyframe map.
    pub map: MapConfig,
    /// `[vision.reloc]`: relocalization. Its `alpha` (the drift gate) is raised to the
    /// planner's bound, `2 sin(homing.alpha_deg / 2)`, when smaller: a gate tighter than the
    /// drift the planner allows would refuse the very fixes its shortcuts count on.
    pub reloc: RelocConfig,
    /// The vision thread's nice value (-20..=19, default -5: ahead of ordinary processes, so
    /// that a busy companion computer does not starve the position source).
    pub thread_nice: i32,
}

impl Default for VisionSection {
    fn default() -> Self {
        Self {
            frames: "device:0".into(),
            camera: None,
            vo: VoConfig::default(),
            map: MapConfig::default(),
            reloc: RelocConfig::default(),
            thread_nice: crate::vision::config::DEFAULT_THREAD_NICE,
        }
    }
}

impl VisionSection {
    /// Why these frames cannot be used as configured (a real camera without its
    /// calibration), if so.
    pub fn uncalibrated(&self) -> Option<String> {
        let real = matches!(
            FrameAddress::parse(&self.frames),
            Ok(FrameAddress::Capture(_))
        );
        (real && self.camera.is_none()).then(|| {
            format!(
                "vision.frames = {:?} is a real camera but [vision.camera] is not set: calibrate \
                 it and give its intrinsics (the odometry's scale comes from fx_px / fy_px)",
                self.frames
            )
        })
    }
}

impl Config {
    /// The vision pipeline's settings, with the drift gate no tighter than the planner's
    /// drift bound (see [`VisionSection::reloc`]).
    pub fn vision_config(&self) -> VisionConfig {
        let v = &self.vision;
        let mut reloc = v.reloc.clone();
        let planner = 2.0 * (self.homing.alpha_deg.to_radians() / 2.0).sin();
        if planner.is_finite() && reloc.alpha < planner {
            reloc.alpha = planner;
        }
        // The planner assumes the heading is off by up to alpha: a fix must be accepted at
        // that rotation too (on PX4 SIH the yaw estimate moved 4-10 degrees after the GPS cut,
        // and a 5-degree limit refused every fix).
        let alpha_deg = self.homing.alpha_deg;
        if alpha_deg.is_finite() && reloc.max_rotation_deg < alpha_deg {
            reloc.max_rotation_deg = alpha_deg;
        }
        VisionConfig {
            camera: v.camera.clone().unwrap_or_else(CameraConfig::sitl_default),
            vo: v.vo.clone(),
            map: v.map.clone(),
            reloc,
            thread_nice: v.thread_nice,
        }
    }
}

/// One problem of a configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key} = {value}: {problem}")]
pub struct ConfigError {
    /// Dotted key, e.g. `homing.alpha_deg`.
    pub key: String,
    /// The value found.
    pub value: String,
    /// What is wrong with it.
    pub problem: String,
}

/// Parses TOML text: syntax and types first (unknown keys are errors), then [`Config::validate`].
pub fn parse(text: &str) -> Result<Config, Vec<ConfigError>> {
    let cfg: Config = toml::from_str(text).map_err(|e| {
        vec![ConfigError {
            key: "(file)".into(),
            value: String::new(),
            problem: e.to_string(),
        }]
    })?;
    let errors = cfg.validate();
    if errors.is_empty() {
        Ok(cfg)
    } else {
        Err(errors)
    }
}

/// `serial:DEV:BAUD` or `KIND:HOST:PORT` with a known kind and a port number.
fn connection_problem(c: &str) -> Option<String> {
    let parts: Vec<&str> = c.split(':').collect();
    match parts.as_slice() {
        ["serial", dev, baud] if !dev.is_empty() => match baud.parse::<u32>() {
            Ok(b) if b > 0 => None,
            _ => Some(format!("baud rate {baud:?} is not a positive number")),
        },
        [kind @ ("udpin" | "udpout" | "tcpout" | "tcpin"), host, port] if !host.is_empty() => {
            match port.parse::<u16>() {
                Ok(_) => None,
                Err(_) => Some(format!("port {port:?} of {kind} is not a number 0-65535")),
            }
        }
        _ => Some(
            "expected udpin:HOST:PORT, udpout:HOST:PORT, tcpout:HOST:PORT or serial:DEVICE:BAUD"
                .into(),
        ),
    }
}

impl Config {
    /// Every problem of the configuration (empty: valid).
    pub fn validate(&self) -> Vec<ConfigError> {
        let mut errors = Vec::new();
        let mut check = |ok: bool, key: &str, value: String, problem: &str| {
            if !ok {
                errors.push(ConfigError {
                    key: key.into(),
                    value,
                    problem: problem.into(),
                });
            }
        };
        let l = &self.link;
        if let Some(p) = connection_problem(&l.connection) {
            check(false, "link.connection", format!("{:?}", l.connection), &p);
        }
        check(
            l.source_system >= 1,
            "link.source_system",
            l.source_system.to_string(),
            "must be 1-255",
        );
        check(
            l.target_system >= 1,
            "link.target_system",
            l.target_system.to_string(),
            "must be 1-255",
        );
        check(
            l.heartbeat_hz.is_finite() && (0.2..=10.0).contains(&l.heartbeat_hz),
            "link.heartbeat_hz",
            l.heartbeat_hz.to_string(),
            "must be within 0.2-10 Hz",
        );
        check(
            l.link_timeout_s.is_finite() && (0.5..=60.0).contains(&l.link_timeout_s),
            "link.link_timeout_s",
            l.link_timeout_s.to_string(),
            "must be within 0.5-60 s",
        );
        check(
            l.telemetry_hz.is_finite() && (1.0..=100.0).contains(&l.telemetry_hz),
            "link.telemetry_hz",
            l.telemetry_hz.to_string(),
            "must be within 1-100 Hz",
        );
        check(
            l.source_component != 0,
            "link.source_component",
            l.source_component.to_string(),
            "must be 1-255 (0 is MAV_COMP_ID_ALL, a broadcast)",
        );
        check(
            !(l.source_system == l.target_system && l.source_component == l.target_component),
            "link.source_component",
            l.source_component.to_string(),
            "must differ from link.target_component on the same system id (the daemon would answer for the autopilot)",
        );
        let g = &self.gps_loss;
        check(
            g.min_satellites <= 40,
            "gps_loss.min_satellites",
            g.min_satellites.to_string(),
            "must be 0-40 (a receiver sees about 30 at most: more would never map)",
        );
        check(
            (2..=6).contains(&g.min_fix_type),
            "gps_loss.min_fix_type",
            g.min_fix_type.to_string(),
            "must be 2 (2D) to 6 (RTK fixed)",
        );
        for (key, v, lo, hi) in [
            ("gps_loss.debounce_s", g.debounce_s, 0.0, 10.0),
            ("gps_loss.timeout_s", g.timeout_s, 0.1, 10.0),
            ("gps_loss.max_eph_m", g.max_eph_m, 0.1, 100.0),
            ("gps_loss.max_speed_m_s", g.max_speed_m_s, 0.5, 100.0),
            ("gps_loss.jump_margin_m", g.jump_margin_m, 0.0, 1000.0),
            ("gps_loss.recovery_s", g.recovery_s, 0.0, 600.0),
        ] {
            check(
                v.is_finite() && v >= lo && v <= hi,
                key,
                v.to_string(),
                &format!("must be within {lo}-{hi}"),
            );
        }
        let h = &self.homing;
        if let Err(e) = DriftBound::from_deg(h.alpha_deg) {
            check(
                false,
                "homing.alpha_deg",
                h.alpha_deg.to_string(),
                &e.to_string(),
            );
        }
        if let Err(e) = h.strategy.parse::<Strategy>() {
            check(
                false,
                "homing.strategy",
                format!("{:?}", h.strategy),
                &e.to_string(),
            );
        }
        check(
            h.altitude_m.is_finite() && (2.0..=500.0).contains(&h.altitude_m),
            "homing.altitude_m",
            h.altitude_m.to_string(),
            "must be within 2-500 m",
        );
        check(
            h.descend_to_m.is_finite() && (0.0..=h.altitude_m.max(0.0)).contains(&h.descend_to_m),
            "homing.descend_to_m",
            h.descend_to_m.to_string(),
            "must be within 0 (hand over at the homing height) and homing.altitude_m",
        );
        check(
            h.speed_m_s.is_finite() && h.speed_m_s > 0.0 && h.speed_m_s <= 30.0,
            "homing.speed_m_s",
            h.speed_m_s.to_string(),
            "must be within (0, 30] m/s",
        );
        check(
            h.setpoint_hz.is_finite() && (2.0..=100.0).contains(&h.setpoint_hz),
            "homing.setpoint_hz",
            h.setpoint_hz.to_string(),
            "must be within 2-100 Hz (PX4 leaves OFFBOARD below 2 Hz)",
        );
        let m = &self.mapping;
        check(
            m.keyframe_spacing_m.is_finite() && (0.1..=500.0).contains(&m.keyframe_spacing_m),
            "mapping.keyframe_spacing_m",
            m.keyframe_spacing_m.to_string(),
            "must be within 0.1-500 m",
        );
        check(
            m.max_keyframes == 0 || (100..=10_000_000).contains(&m.max_keyframes),
            "mapping.max_keyframes",
            m.max_keyframes.to_string(),
            "must be 0 (no limit) or 100-10,000,000",
        );
        check(
            m.keep_archives <= 1000,
            "mapping.keep_archives",
            m.keep_archives.to_string(),
            "must be 0-1000",
        );
        check(
            !m.state_dir.as_os_str().is_empty(),
            "mapping.state_dir",
            format!("{:?}", m.state_dir),
            "must name a directory",
        );
        let e = &self.estimator;
        check(
            e.source != EstimatorSource::SitlOdometry || e.simulation,
            "estimator.source",
            "\"sitl-odometry\"".into(),
            "is a simulation-only source: it needs estimator.simulation = true and must never fly",
        );
        let s = &e.sitl;
        check(
            s.heading_error_deg.is_finite() && s.heading_error_deg.abs() < 90.0,
            "estimator.sitl.heading_error_deg",
            s.heading_error_deg.to_string(),
            "must be within (-90, 90) degrees",
        );
        check(
            s.scale_error.is_finite() && s.scale_error.abs() < 0.5,
            "estimator.sitl.scale_error",
            s.scale_error.to_string(),
            "must be within (-0.5, 0.5)",
        );
        for (key, v) in [
            ("estimator.sitl.reloc_radius_m", s.reloc_radius_m),
            ("estimator.sitl.fix_noise_m", s.fix_noise_m),
        ] {
            check(
                v.is_finite() && (0.0..=100.0).contains(&v),
                key,
                v.to_string(),
                "must be within 0-100 m",
            );
        }
        if e.source == EstimatorSource::Vision {
            if let Err(err) = FrameAddress::parse(&self.vision.frames) {
                check(
                    false,
                    "vision.frames",
                    format!("{:?}", self.vision.frames),
                    &err.to_string(),
                );
            }
            if let Err(VisionError::Config { problems }) = self.vision_config().validate() {
                for p in problems {
                    // Vision's own messages read "camera.fx_px = 0: must be ...".
                    let (key, rest) = p.split_once(" = ").unwrap_or(("", &p));
                    let (value, problem) = rest.split_once(": ").unwrap_or(("", rest));
                    check(false, &format!("vision.{key}"), value.into(), problem);
                }
            }
        }
        if e.source == EstimatorSource::SitlOdometry
            && s.truth_udp.parse::<std::net::SocketAddr>().is_err()
        {
            check(
                false,
                "estimator.sitl.truth_udp",
                format!("{:?}", s.truth_udp),
                "must be HOST:PORT with a numeric address, e.g. 127.0.0.1:14601",
            );
        }
        errors
    }

    /// Checks against this machine (the last stage of `check-config`, after the parse and
    /// [`Self::validate`]): the state directory can be created and written (not on a
    /// read-only filesystem, not under a file), the link's host resolves, a serial device
    /// exists. Writes and removes one probe file in the state directory.
    pub fn check_machine(&self) -> Vec<ConfigError> {
        let mut errors = Vec::new();
        let dir = &self.mapping.state_dir;
        let probe = dir.join(".homeward-check-config");
        let r = std::fs::create_dir_all(dir)
            .and_then(|()| std::fs::write(&probe, b"probe"))
            .and_then(|()| std::fs::remove_file(&probe));
        if let Err(e) = r {
            errors.push(ConfigError {
                key: "mapping.state_dir".into(),
                value: format!("{dir:?}"),
                problem: format!("cannot create and write files there: {e}"),
            });
        }
        if let Some(key) = &self.link.signing_key_file
            && let Err(problem) = read_signing_key(key)
        {
            errors.push(ConfigError {
                key: "link.signing_key_file".into(),
                value: format!("{key:?}"),
                problem,
            });
        }
        let c = &self.link.connection;
        let parts: Vec<&str> = c.split(':').collect();
        let problem = match parts.as_slice() {
            ["serial", dev, _] => (!std::path::Path::new(dev).exists())
                .then(|| format!("serial device {dev} does not exist")),
            [_, host, port] => {
                use std::net::ToSocketAddrs;
                format!("{host}:{port}")
                    .to_socket_addrs()
                    .err()
                    .map(|e| format!("host {host:?} does not resolve: {e}"))
            }
            _ => None,
        };
        if let Some(problem) = problem {
            errors.push(ConfigError {
                key: "link.connection".into(),
                value: format!("{c:?}"),
                problem,
            });
        }
        errors
    }
}

/// The largest configuration file read, bytes.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Reads a configuration file: a regular file (a FIFO or a device would block the reader
/// forever) of at most [`MAX_CONFIG_BYTES`].
pub fn read_file(path: &std::path::Path) -> Result<String, String> {
    let meta = std::fs::metadata(path).map_err(|e| format!("{}: {e}", path.display()))?;
    if !meta.is_file() {
        return Err(format!(
            "{}: not a regular file (a FIFO, device or directory is refused)",
            path.display()
        ));
    }
    if meta.len() > MAX_CONFIG_BYTES {
        return Err(format!(
            "{}: {} bytes, more than the {MAX_CONFIG_BYTES} a configuration may have",
            path.display(),
            meta.len()
        ));
    }
    std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(errors: &[ConfigError]) -> Vec<String> {
        errors.iter().map(|e| e.key.clone()).collect()
    }

    #[test]
    fn a_signing_key_is_64_hex_digits_or_a_passphrase_and_private_to_its_owner() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("homeward-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, text: &str, mode: u32| {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
            p
        };
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF";
        let k = read_signing_key(&write("hex", &format!("{hex}\n"), 0o600)).unwrap();
        assert_eq!(k[..4], [0x00, 0x11, 0x22, 0x33]);
        assert_eq!(k[31], 0xff);
        // MAVProxy's `signing setup abc`: the key is SHA-256("abc").
        let k = read_signing_key(&write("pass", "abc\n", 0o600)).unwrap();
        assert_eq!(k[..4], [0xba, 0x78, 0x16, 0xbf]);
        let e = read_signing_key(&write("open", "abc", 0o644)).unwrap_err();
        assert!(e.contains("readable by others"), "{e}");
        let e = read_signing_key(&write("empty", " \n", 0o600)).unwrap_err();
        assert!(e.contains("empty"), "{e}");
        let e = read_signing_key(&dir.join("missing")).unwrap_err();
        assert!(e.contains("missing"), "{e}");
        // And check-config names the key.
        let mut cfg = Config::default();
        cfg.mapping.state_dir = dir.join("state");
        cfg.link.connection = "udpin:127.0.0.1:14540".into();
        cfg.link.signing_key_file = Some(dir.join("open"));
        let errors = cfg.check_machine();
        assert_eq!(keys(&errors), ["link.signing_key_file"], "{errors:?}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn ids_and_satellites_that_can_never_work_are_refused_by_name() {
        for (toml, key) in [
            (
                "[gps_loss]\nmin_satellites = 255\n",
                "gps_loss.min_satellites",
            ),
            ("[link]\nsource_component = 0\n", "link.source_component"),
            (
                "[link]\nsource_system = 1\ntarget_system = 1\nsource_component = 1\ntarget_component = 1\n",
                "link.source_component",
            ),
        ] {
            let errors = parse(toml).expect_err(toml);
            assert!(keys(&errors).iter().any(|k| k == key), "{toml}: {errors:?}");
        }
    }

    #[test]
    fn the_machine_stage_finds_unwritable_state_dirs_and_unresolvable_hosts() {
        let base = std::env::temp_dir().join(format!("homeward-cfg-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        std::fs::create_dir_all(&base).unwrap();
        let file = base.join("a-file");
        std::fs::write(&file, b"x").unwrap();
        let mut cfg = Config::default();
        cfg.link.connection = "udpin:127.0.0.1:14540".into();
        cfg.mapping.state_dir = base.join("state");
        assert_eq!(cfg.check_machine(), vec![], "a good machine");
        for dir in [
            file.join("under"),
            std::path::PathBuf::from("/proc/homeward-state"),
        ] {
            cfg.mapping.state_dir = dir.clone();
            assert_eq!(keys(&cfg.check_machine()), ["mapping.state_dir"], "{dir:?}");
        }
        cfg.mapping.state_dir = base.join("state");
        cfg.link.connection = "tcpout:no-such-host.invalid:5760".into();
        assert_eq!(keys(&cfg.check_machine()), ["link.connection"]);
        cfg.link.connection = "serial:/dev/no-such-tty:57600".into();
        assert_eq!(keys(&cfg.check_machine()), ["link.connection"]);
        let _ = std::fs::remove_dir_all(&base);
    }

    #[test]
    fn a_fifo_or_a_directory_is_not_read_as_a_configuration() {
        let base = std::env::temp_dir().join(format!("homeward-fifo-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        std::fs::create_dir_all(&base).unwrap();
        let fifo = base.join("cfg.toml");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        if made.is_ok_and(|s| s.success()) {
            // Before: read_to_string on a FIFO blocked until a writer came.
            let e = read_file(&fifo).unwrap_err();
            assert!(e.contains("not a regular file"), "{e}");
        }
        assert!(read_file(&base).unwrap_err().contains("not a regular file"));
        assert!(read_file(&base.join("missing.toml")).is_err());
        let _ = std::fs::remove_dir_all(&base);
    }

    #[test]
    fn the_shipped_config_is_valid_and_equals_the_defaults() {
        let text = include_str!("../../config/homeward.toml");
        let cfg = parse(text).unwrap_or_else(|e| panic!("{e:?}"));
        assert_eq!(cfg, Config::default());
        assert_eq!(cfg.estimator.source, EstimatorSource::Vision);
        // The shipped camera is a real one without a calibration: no source until given.
        assert!(
            cfg.vision
                .uncalibrated()
                .is_some_and(|w| w.contains("vision.camera"))
        );
    }

    #[test]
    fn vision_errors_name_the_vision_key() {
        let cases = [
            ("[vision]\nframes = \"/dev/video0\"\n", "vision.frames"),
            ("[vision]\nframes = \"sitl:5610\"\n", "vision.frames"),
            (
                "[vision.camera]\nwidth_px = 640\nheight_px = 480\nfx_px = 0.5\nfy_px = 320.0\ncx_px = 319.5\ncy_px = 239.5\n",
                "vision.camera.fx_px",
            ),
            ("[vision.map]\nfeatures = 10\n", "vision.map.features"),
            ("[vision.reloc]\nratio = 1.5\n", "vision.reloc.ratio"),
        ];
        for (text, key) in cases {
            let errs = parse(text).expect_err(text);
            assert!(errs.iter().any(|e| e.key == key), "{text}: {errs:?}");
        }
        // A partial camera is an error (a real camera needs all its intrinsics); partial
        // tuning tables are not.
        let e = parse("[vision.camera]\nfx_px = 500.0\n").expect_err("partial camera");
        assert!(e[0].problem.contains("missing field"), "{e:?}");
        let cfg = parse("[vision.vo]\nsigma_per_m = 0.05\n").expect("partial vo table");
        assert_eq!(cfg.vision.vo.sigma_per_m, 0.05);
        assert_eq!(cfg.vision.vo.max_corners, VoConfig::default().max_corners);
        // With the sitl-odometry source the vision section is not checked.
        let text = "[estimator]\nsource = \"sitl-odometry\"\nsimulation = true\n[vision]\nframes = \"x\"\n";
        assert!(parse(text).is_ok());
    }

    #[test]
    fn the_drift_gate_is_never_tighter_than_the_planner_bound() {
        let mut cfg = Config::default();
        cfg.homing.alpha_deg = 10.0;
        let a = cfg.vision_config().reloc.alpha;
        assert!((a - 2.0 * (5.0f64).to_radians().sin()).abs() < 1e-12, "{a}");
        cfg.vision.reloc.alpha = 0.5;
        assert_eq!(cfg.vision_config().reloc.alpha, 0.5);
    }

    #[test]
    fn a_fix_is_accepted_at_the_heading_error_the_planner_allows() {
        let mut cfg = Config::default();
        cfg.homing.alpha_deg = 10.0;
        assert_eq!(cfg.vision.reloc.max_rotation_deg, 5.0);
        assert_eq!(cfg.vision_config().reloc.max_rotation_deg, 10.0);
        cfg.vision.reloc.max_rotation_deg = 12.0;
        assert_eq!(cfg.vision_config().reloc.max_rotation_deg, 12.0);
    }

    #[test]
    fn an_empty_file_gives_the_defaults() {
        assert_eq!(parse("").unwrap(), Config::default());
    }

    #[test]
    fn errors_name_the_key_and_the_value() {
        let cases = [
            ("[homing]\nalpha_deg = 95.0\n", "homing.alpha_deg", "95"),
            (
                "[homing]\nstrategy = \"fastest\"\n",
                "homing.strategy",
                "fastest",
            ),
            (
                "[link]\nconnection = \"udp:1.2.3.4\"\n",
                "link.connection",
                "udp:1.2.3.4",
            ),
            (
                "[link]\nconnection = \"serial:/dev/ttyS0:fast\"\n",
                "link.connection",
                "fast",
            ),
            (
                "[gps_loss]\ndebounce_s = -1.0\n",
                "gps_loss.debounce_s",
                "-1",
            ),
            ("[homing]\nsetpoint_hz = 1.0\n", "homing.setpoint_hz", "1"),
            (
                "[estimator]\nsource = \"sitl-odometry\"\n",
                "estimator.source",
                "sitl-odometry",
            ),
        ];
        for (text, key, value) in cases {
            let errs = parse(text).expect_err(text);
            let msg = errs
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join("; ");
            assert!(
                msg.contains(key) && msg.contains(value),
                "{text:?} -> {msg}"
            );
        }
    }

    #[test]
    fn unknown_keys_are_refused_by_name() {
        let errs = parse("[homing]\naltitude = 30.0\n").expect_err("typo");
        assert!(errs[0].problem.contains("altitude"), "{errs:?}");
        let errs = parse("[homig]\n").expect_err("typo");
        assert!(errs[0].problem.contains("homig"), "{errs:?}");
    }

    #[test]
    fn all_errors_are_reported_at_once() {
        let errs = parse("[homing]\nalpha_deg = 0.0\nspeed_m_s = 99.0\n").expect_err("two");
        assert_eq!(errs.len(), 2, "{errs:?}");
    }

    #[test]
    fn the_simulation_source_needs_the_simulation_flag() {
        let cfg =
            parse("[estimator]\nsource = \"sitl-odometry\"\nsimulation = true\n").expect("sitl");
        assert_eq!(cfg.estimator.source, EstimatorSource::SitlOdometry);
    }
}
