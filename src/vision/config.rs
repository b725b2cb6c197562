//! Camera and vision settings: parsed with `deny_unknown_fields` (a typo must not fall back
//! to a default), then checked by [`VisionConfig::validate`], which collects every error.

use serde::{Deserialize, Serialize};

/// Pinhole intrinsics, radial-tangential distortion (OpenCV model) and the camera mount.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Image width, px (frames of another size are refused).
    pub width_px: u32,
    /// Image height, px.
    pub height_px: u32,
    /// Focal length along columns, px.
    pub fx_px: f64,
    /// Focal length along rows, px.
    pub fy_px: f64,
    /// Principal point column, px (pixel centres at integer coordinates).
    pub cx_px: f64,
    /// Principal point row, px.
    pub cy_px: f64,
    /// OpenCV distortion `[k1, k2, p1, p2, k3]` on normalised coordinates (zeros: none).
    #[serde(default)]
    pub distortion: [f64; 5],
    /// Camera mount relative to the nadir mount (optical axis = body down, image top =
    /// nose), FRD Euler roll, pitch, yaw, degrees; `[0, 0, 0]` is the nadir mount.
    #[serde(default)]
    pub mount_rpy_deg: [f64; 3],
    /// Delivery latency of a live camera (`device:`, `gst:`), ms: from the exposure's middle
    /// to the frame's arrival in the daemon. Subtracted from the host time a live frame is
    /// stamped with, so that the attitude and position looked up for it are the exposure's.
    /// 0 (the default) for the SITL stream and replays, which carry their exposure time.
    /// Measure it: `homeward camera-latency` (docs/vision.md, "A real camera device").
    #[serde(default)]
    pub latency_ms: f64,
}

impl CameraConfig {
    /// The SITL renderer's default camera: 640 x 480, 90 degree HFOV, no distortion, nadir.
    pub fn sitl_default() -> Self {
        Self {
            width_px: 640,
            height_px: 480,
            fx_px: 320.0,
            fy_px: 320.0,
            cx_px: 319.5,
            cy_px: 239.5,
            distortion: [0.0; 5],
            mount_rpy_deg: [0.0; 3],
            latency_ms: 0.0,
        }
    }

    /// Whether any distortion coefficient is non-zero.
    pub fn has_distortion(&self) -> bool {
        self.distortion.iter().any(|&d| d != 0.0)
    }

    fn check(&self, errors: &mut Vec<String>) {
        if !(self.latency_ms.is_finite() && (0.0..=1000.0).contains(&self.latency_ms)) {
            errors.push(format!(
                "camera.latency_ms = {}: must be within 0-1000 ms",
                self.latency_ms
            ));
        }
        if !(16..=8192).contains(&self.width_px) {
            errors.push(format!(
                "camera.width_px = {}: must be 16..=8192",
                self.width_px
            ));
        }
        if !(16..=8192).contains(&self.height_px) {
            errors.push(format!(
                "camera.height_px = {}: must be 16..=8192",
                self.height_px
            ));
        }
        for (name, v) in [("fx_px", self.fx_px), ("fy_px", self.fy_px)] {
            if !(v.is_finite() && v > 1.0) {
                errors.push(format!(
                    "camera.{name} = {v}: must be a focal length > 1 px"
                ));
            }
        }
        if !(self.cx_px.is_finite() && self.cx_px >= 0.0 && self.cx_px < f64::from(self.width_px)) {
            errors.push(format!(
                "camera.cx_px = {}: must lie inside the image width",
                self.cx_px
            ));
        }
        if !(self.cy_px.is_finite() && self.cy_px >= 0.0 && self.cy_px < f64::from(self.height_px))
        {
            errors.push(format!(
                "camera.cy_px = {}: must lie inside the image height",
                self.cy_px
            ));
        }
        if self
            .distortion
            .iter()
            .any(|d| !d.is_finite() || d.abs() > 10.0)
        {
            errors.push(format!(
                "camera.distortion = {:?}: coefficients must be finite and |k| <= 10",
                self.distortion
            ));
        }
        if self
            .mount_rpy_deg
            .iter()
            .any(|a| !a.is_finite() || a.abs() > 45.0)
        {
            errors.push(format!(
                "camera.mount_rpy_deg = {:?}: a downward camera is mounted within 45 degrees of nadir",
                self.mount_rpy_deg
            ));
        }
    }
}

/// Visual odometry settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VoConfig {
    /// Corners detected when a tracking reference is (re)started.
    pub max_corners: i32,
    /// Minimum distance between corners, px.
    pub min_corner_distance_px: f64,
    /// KLT window, px (square).
    pub klt_window_px: i32,
    /// KLT pyramid levels above the base.
    pub klt_levels: i32,
    /// The frame is reduced this many times (1, 2 or 4; Gaussian pyramid) before corners are
    /// found and tracked: tracking cost falls with the pixels, and the median over the
    /// tracked points keeps the metric accuracy (docs/vision.md, "CPU").
    pub downscale: u32,
    /// KLT iterations per point and level, at most.
    pub klt_iterations: i32,
    /// KLT stops iterating a point when its update is below this, px.
    pub klt_epsilon_px: f64,
    /// A new reference frame is started when fewer points than this still track.
    pub min_tracked: usize,
    /// ... or when the ground moved more than this fraction of the footprint width.
    pub max_reference_shift: f64,
    /// Inlier threshold of the translation consensus, metres on the ground.
    pub inlier_m: f64,
    /// One-sigma uncertainty growth with distance flown (0.02 = 2 cm per metre).
    pub sigma_per_m: f64,
    /// During a GPS outage, turn image motion into the world with the autopilot's yaw at
    /// the last good GPS plus the integral of its yaw rate (ATTITUDE's body rates), not with
    /// its yaw estimate: without GPS, PX4's EKF pulled its yaw 14 deg off the truth within
    /// 20 s of the cut (towards its compass) while the rates held the heading.
    pub gyro_heading: bool,
    /// A frame whose motion from the previous one implies more than this speed (plus
    /// `inlier_m` of noise) is not believed: it coasts as a lost frame and restarts the
    /// reference. Measured on PX4 SIH (2026-12-22): at the L's corner the odometry moved 14 m
    /// in 0.4 s (a vehicle at 8 m/s), the homing's estimate was 13 m off from then on and its
    /// shortcut broke the drift bound.
    pub max_speed_m_s: f64,
}

impl Default for VoConfig {
    fn default() -> Self {
        Self {
            // Measured (scripts/bench-vision, docs/benchmarks.md "Vision CPU"): 100 corners
            // tracked in a half-size image with a 15 px window cost a sixth of 300 corners at
            // full size with 21 px, for the same drift with the autopilot's attitude errors.
            max_corners: 100,
            min_corner_distance_px: 15.0,
            klt_window_px: 15,
            klt_levels: 2,
            downscale: 2,
            klt_iterations: 30,
            klt_epsilon_px: 0.01,
            min_tracked: 20,
            max_reference_shift: 0.35,
            inlier_m: 0.5,
            sigma_per_m: 0.02,
            gyro_heading: true,
            max_speed_m_s: 20.0,
        }
    }
}

/// Keyframe map settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// A keyframe is stored when the ground overlap with the last one drops below this
    /// fraction of the footprint (0.6 = 40 % of the footprint is new ground).
    pub min_overlap: f64,
    /// ORB features per keyframe (and per relocalization query).
    pub features: i32,
    /// Keyframes kept at most; beyond it the map is culled to 90 %, keeping the way home
    /// (bounded memory).
    pub max_keyframes: usize,
    /// A keyframe needs the lens at least this high above the ground, metres. The climb out
    /// of home is mapped from here so that the landing over home, below the homing height,
    /// has keyframes of its own scale (`reloc.max_scale_ratio` keeps them from queries at
    /// the homing height: when a query at 30 m could use one, a take-off keyframe gave PX4
    /// SIH fixes 6.5 m off, and this was 10 m from 2026-12-17 to 2026-12-25).
    pub min_height_m: f64,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            min_overlap: 0.6,
            features: 500,
            max_keyframes: 20_000,
            min_height_m: 3.0,
        }
    }
}

/// Relocalization settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RelocConfig {
    /// Drift bound: the true position is within `alpha x distance since the last fix`
    /// (plus `gate_floor_m`) of the odometry; candidates outside are rejected.
    pub alpha: f64,
    /// Gate radius at zero distance flown, metres (the fix noise).
    pub gate_floor_m: f64,
    /// Lowe ratio test for descriptor matches.
    pub ratio: f64,
    /// Hamming distance a match must not exceed (of 256 bits).
    pub max_hamming: u32,
    /// RANSAC inlier threshold on the ground, metres.
    pub inlier_m: f64,
    /// Inliers a fix needs at least.
    pub min_inliers: usize,
    /// Inliers / ratio-test matches a fix needs at least.
    pub min_inlier_ratio: f64,
    /// The verified rotation must be within this of the attitude's, degrees.
    pub max_rotation_deg: f64,
    /// Guided matching ([`super::reloc`], step 3): a candidate whose ratio-test matches fit
    /// with at least half of `min_inliers` inliers is matched again, each query feature
    /// against the keyframe's points within this distance of where that fit puts it, and
    /// verified on those matches if they give more inliers; metres, 0 turns it off.
    pub guided_radius_m: f64,
    /// A verified candidate is refused when the ratio-test matches its fit does not explain
    /// hold a consensus of at least this fraction of those it does, elsewhere (a moved
    /// shadow, a repeated pattern: `Rejection::Ambiguous`), and when another keyframe
    /// verifies more than 2 x `inlier_m` away with this fraction of the best's inliers;
    /// 0 turns both checks off.
    pub ambiguity_ratio: f64,
    /// Keyframes compared per query at most (nearest to the estimate first).
    pub max_candidates: usize,
    /// A keyframe is compared only when its footprint is within this factor of the query's
    /// (larger or smaller): ORB's pyramid spans 1.2^7 = 3.6, and the climb out of home maps
    /// footprints of a few metres that a query at the homing height must not use (a take-off
    /// keyframe once gave PX4 SIH fixes 6.5 m off).
    pub max_scale_ratio: f64,
    /// One-sigma error (per axis) of the keyframes' georeferencing, metres: the error of the
    /// GPS-corrected position the autopilot reported while mapping. Added to the fit's own
    /// variance in a fix's covariance. Measured in SITL: the fake's estimate is 0.43 m
    /// (median) from its truth while mapping, fixes 0.32-0.57 m median from the truth where
    /// the fit alone claimed 0.12 m. Default 0.5 m: a little above SITL, for a real receiver.
    pub map_sigma_m: f64,
    /// RANSAC iterations.
    pub ransac_iters: usize,
    /// Re-estimate a fix's camera pose (position, height, attitude corrections) on the image
    /// instead of trusting the autopilot's attitude and height (docs/vision.md).
    pub refine_pose: bool,
}

impl Default for RelocConfig {
    fn default() -> Self {
        Self {
            alpha: 0.05,
            gate_floor_m: 3.0,
            ratio: 0.8,
            max_hamming: 64,
            inlier_m: 1.0,
            min_inliers: 20,
            min_inlier_ratio: 0.25,
            max_rotation_deg: 5.0,
            guided_radius_m: 2.0,
            ambiguity_ratio: 0.5,
            max_candidates: 8,
            max_scale_ratio: 3.0,
            ransac_iters: 300,
            map_sigma_m: 0.5,
            refine_pose: true,
        }
    }
}

/// At and above this height the reloc ground tolerances (`inlier_m`, `guided_radius_m`)
/// apply as configured (they were measured at 10-90 m); below it they shrink in proportion
/// to the height, as the ground a pixel covers does: the climb out of home is mapped from
/// `map.min_height_m` (3 m, a 4.5 m footprint) so that the landing over home gets fixes, and
/// a 1 m tolerance there would be a quarter of the footprint.
pub const FULL_TOLERANCE_HEIGHT_M: f64 = 10.0;

impl RelocConfig {
    /// These settings for a query with the lens `height_m` above the ground (see
    /// [`FULL_TOLERANCE_HEIGHT_M`]); a height that is not finite and positive leaves them.
    pub fn at_height(&self, height_m: f64) -> Self {
        let k = (height_m / FULL_TOLERANCE_HEIGHT_M).min(1.0);
        let mut c = self.clone();
        if k.is_finite() && k > 0.0 {
            c.inlier_m *= k;
            c.guided_radius_m *= k;
        }
        c
    }
}

/// Everything vision needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    /// The camera.
    pub camera: CameraConfig,
    /// Odometry.
    #[serde(default)]
    pub vo: VoConfig,
    /// Keyframe map.
    #[serde(default)]
    pub map: MapConfig,
    /// Relocalization.
    #[serde(default)]
    pub reloc: RelocConfig,
    /// The vision thread's nice value (-20..=19; lower runs first). Below 0 the thread needs
    /// CAP_SYS_NICE (root, or the systemd unit's `AmbientCapabilities`); without it the
    /// thread keeps the process's and says so once ([`apply_thread_nice`]).
    #[serde(default = "default_thread_nice")]
    pub thread_nice: i32,
}

/// `vision.thread_nice` by default: ahead of ordinary processes (nice 0), behind nothing
/// the system needs. Measured on the fake with two CPU hogs beside the daemon
/// (docs/benchmarks.md, issue 10 item 5).
pub const DEFAULT_THREAD_NICE: i32 = -5;

fn default_thread_nice() -> i32 {
    DEFAULT_THREAD_NICE
}

/// Sets the calling thread's nice value (Linux: per thread) unless it already runs at
/// `nice` or ahead (the systemd unit's `Nice=` gives the whole process -5, and its system
/// call filter refuses `setpriority` with EPERM); the error says why not.
pub fn apply_thread_nice(nice: i32) -> Result<(), String> {
    // SAFETY: gettid, getpriority and setpriority take plain integers and touch no memory
    // of ours.
    let rc = unsafe {
        let tid = libc::gettid() as libc::id_t;
        if libc::getpriority(libc::PRIO_PROCESS, tid) <= nice {
            return Ok(());
        }
        libc::setpriority(libc::PRIO_PROCESS, tid, nice)
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(format!(
            "vision.thread_nice = {nice}: {}",
            std::io::Error::last_os_error()
        ))
    }
}

impl VisionConfig {
    /// The SITL renderer's camera with default settings.
    pub fn sitl_default() -> Self {
        Self {
            camera: CameraConfig::sitl_default(),
            vo: VoConfig::default(),
            map: MapConfig::default(),
            reloc: RelocConfig::default(),
            thread_nice: DEFAULT_THREAD_NICE,
        }
    }

    /// Parses TOML and validates; the error lists every problem found.
    pub fn from_toml(text: &str) -> Result<Self, super::VisionError> {
        let cfg: Self = toml::from_str(text).map_err(|e| super::VisionError::Config {
            problems: vec![e.to_string()],
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Pure checks, every error collected.
    pub fn validate(&self) -> Result<(), super::VisionError> {
        let mut errors = Vec::new();
        self.camera.check(&mut errors);
        if !(-20..=19).contains(&self.thread_nice) {
            errors.push(format!("thread_nice = {}: -20..=19", self.thread_nice));
        }
        let v = &self.vo;
        if v.max_corners < 20 {
            errors.push(format!("vo.max_corners = {}: at least 20", v.max_corners));
        }
        if !(v.klt_window_px >= 5 && v.klt_window_px % 2 == 1) {
            errors.push(format!(
                "vo.klt_window_px = {}: an odd size >= 5",
                v.klt_window_px
            ));
        }
        if !(0..=6).contains(&v.klt_levels) {
            errors.push(format!("vo.klt_levels = {}: 0..=6", v.klt_levels));
        }
        if ![1, 2, 4].contains(&v.downscale) {
            errors.push(format!("vo.downscale = {}: 1, 2 or 4", v.downscale));
        }
        if !(1..=100).contains(&v.klt_iterations) {
            errors.push(format!("vo.klt_iterations = {}: 1..=100", v.klt_iterations));
        }
        if !(v.klt_epsilon_px.is_finite() && v.klt_epsilon_px > 0.0 && v.klt_epsilon_px <= 1.0) {
            errors.push(format!(
                "vo.klt_epsilon_px = {}: above 0, at most 1",
                v.klt_epsilon_px
            ));
        }
        if v.min_tracked < 8 || v.min_tracked as i64 >= i64::from(v.max_corners) {
            errors.push(format!(
                "vo.min_tracked = {}: at least 8 and below vo.max_corners",
                v.min_tracked
            ));
        }
        if !(v.max_reference_shift > 0.0 && v.max_reference_shift < 0.9) {
            errors.push(format!(
                "vo.max_reference_shift = {}: in (0, 0.9)",
                v.max_reference_shift
            ));
        }
        if !(v.max_speed_m_s.is_finite() && (1.0..=100.0).contains(&v.max_speed_m_s)) {
            errors.push(format!("vo.max_speed_m_s = {}: 1..=100", v.max_speed_m_s));
        }
        if !(v.inlier_m > 0.0 && v.sigma_per_m >= 0.0) {
            errors.push(format!(
                "vo.inlier_m = {} / vo.sigma_per_m = {}: positive",
                v.inlier_m, v.sigma_per_m
            ));
        }
        let m = &self.map;
        if !(m.min_overlap > 0.0 && m.min_overlap < 1.0) {
            errors.push(format!("map.min_overlap = {}: in (0, 1)", m.min_overlap));
        }
        if !(50..=5000).contains(&m.features) {
            errors.push(format!("map.features = {}: 50..=5000", m.features));
        }
        if m.max_keyframes < 10 {
            errors.push(format!(
                "map.max_keyframes = {}: at least 10",
                m.max_keyframes
            ));
        }
        if !(m.min_height_m.is_finite() && (0.0..=1000.0).contains(&m.min_height_m)) {
            errors.push(format!("map.min_height_m = {}: 0..=1000", m.min_height_m));
        }
        let r = &self.reloc;
        if !(r.alpha > 0.0 && r.alpha < 1.0) {
            errors.push(format!("reloc.alpha = {}: in (0, 1)", r.alpha));
        }
        if !(r.gate_floor_m >= 0.0 && r.gate_floor_m.is_finite()) {
            errors.push(format!("reloc.gate_floor_m = {}: >= 0", r.gate_floor_m));
        }
        if !(r.ratio > 0.0 && r.ratio <= 1.0) {
            errors.push(format!("reloc.ratio = {}: in (0, 1]", r.ratio));
        }
        if r.max_hamming == 0 || r.max_hamming > 256 {
            errors.push(format!("reloc.max_hamming = {}: 1..=256", r.max_hamming));
        }
        if r.min_inliers < 6 {
            errors.push(format!("reloc.min_inliers = {}: at least 6", r.min_inliers));
        }
        if !(r.min_inlier_ratio > 0.0 && r.min_inlier_ratio <= 1.0) {
            errors.push(format!(
                "reloc.min_inlier_ratio = {}: in (0, 1]",
                r.min_inlier_ratio
            ));
        }
        if !(r.inlier_m > 0.0 && r.max_rotation_deg > 0.0) {
            errors.push(format!(
                "reloc.inlier_m = {} / reloc.max_rotation_deg = {}: positive",
                r.inlier_m, r.max_rotation_deg
            ));
        }
        if !(r.guided_radius_m.is_finite() && (0.0..=20.0).contains(&r.guided_radius_m)) {
            errors.push(format!(
                "reloc.guided_radius_m = {}: 0..=20 (0: off)",
                r.guided_radius_m
            ));
        }
        if !(r.ambiguity_ratio.is_finite() && (0.0..=1.0).contains(&r.ambiguity_ratio)) {
            errors.push(format!(
                "reloc.ambiguity_ratio = {}: 0..=1 (0: off)",
                r.ambiguity_ratio
            ));
        }
        if !(r.max_scale_ratio.is_finite() && (1.0..=100.0).contains(&r.max_scale_ratio)) {
            errors.push(format!(
                "reloc.max_scale_ratio = {}: 1..=100",
                r.max_scale_ratio
            ));
        }
        if !(r.map_sigma_m.is_finite() && (0.0..=100.0).contains(&r.map_sigma_m)) {
            errors.push(format!("reloc.map_sigma_m = {}: 0..=100", r.map_sigma_m));
        }
        if r.max_candidates == 0 || r.ransac_iters < 10 {
            errors.push(format!(
                "reloc.max_candidates = {} / reloc.ransac_iters = {}: >= 1 / >= 10",
                r.max_candidates, r.ransac_iters
            ));
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(super::VisionError::Config { problems: errors })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const VALID: &str = r#"
[camera]
width_px = 640
height_px = 480
fx_px = 320.0
fy_px = 320.0
cx_px = 319.5
cy_px = 239.5
distortion = [-0.05, 0.01, 0.0, 0.0, 0.0]

[reloc]
alpha = 0.04
gate_floor_m = 3.0
ratio = 0.8
max_hamming = 64
inlier_m = 1.0
min_inliers = 20
min_inlier_ratio = 0.25
max_rotation_deg = 5.0
max_candidates = 8
ransac_iters = 300
"#;

    #[test]
    fn valid_config_parses_with_defaults() {
        let c = VisionConfig::from_toml(VALID).unwrap();
        assert_eq!(c.reloc.alpha, 0.04);
        assert_eq!(c.vo, VoConfig::default());
        assert!(c.camera.has_distortion());
        VisionConfig::sitl_default().validate().unwrap();
    }

    #[test]
    fn unknown_field_is_refused_by_name() {
        let text = VALID.replace("fx_px = 320.0", "fx_px = 320.0\nfocal = 3.0");
        let e = VisionConfig::from_toml(&text).unwrap_err().to_string();
        assert!(e.contains("focal"), "{e}");
    }

    #[test]
    fn every_bad_value_is_named() {
        let text = VALID
            .replace("cx_px = 319.5", "cx_px = 700.0")
            .replace("alpha = 0.04", "alpha = 1.5");
        let e = VisionConfig::from_toml(&text).unwrap_err().to_string();
        assert!(e.contains("camera.cx_px = 700"), "{e}");
        assert!(e.contains("reloc.alpha = 1.5"), "{e}");
    }
}
