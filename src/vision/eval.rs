//! Evaluation against the SITL renderer's ground truth (`truth.jsonl` beside an image
//! directory): used by `scripts/bench-vision` and the integration tests. The truth supplies
//! what the autopilot would (attitude, height; the GPS position while mapping) and the
//! reference the estimates are scored against; the odometry and relocalization never see a
//! truth position during an outage.

use super::VisionError;
use super::camera::CameraModel;
use super::config::VisionConfig;
use super::geometry::{AttitudeRad, GroundProjector};
use super::keyframes::{KeyframeMap, OrbExtractor};
use super::reloc::{Outcome, Prior, Rejection, Relocalizer};
use super::source::{FrameSource, ImageDirSource};
use super::vo::{FramePose, VisualOdometry};
use serde::Deserialize;
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

/// One line of the renderer's truth file (extra keys ignored).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct TruthRow {
    /// Frame sequence number.
    pub seq: u64,
    /// Frame time, µs.
    pub t_us: u64,
    /// East, m.
    pub x_e_m: f64,
    /// North, m.
    pub y_n_m: f64,
    /// Height above the home datum, m (above the ground on flat ground).
    pub z_u_m: f64,
    /// Height above the terrain under the camera, m: the renderer writes it with relief
    /// (what a downward rangefinder over bare ground reads, tilt aside); `z_u_m` without.
    #[serde(default)]
    pub height_agl_m: Option<f64>,
    /// Roll, rad.
    pub roll_rad: f64,
    /// Pitch, rad.
    pub pitch_rad: f64,
    /// Yaw, rad.
    pub yaw_rad: f64,
}

impl TruthRow {
    /// What the autopilot reports for this frame's instant.
    pub fn pose(&self) -> FramePose {
        FramePose {
            t_us: self.t_us,
            attitude: AttitudeRad {
                roll: self.roll_rad,
                pitch: self.pitch_rad,
                yaw: self.yaw_rad,
            },
            height_m: self.height_agl_m.unwrap_or(self.z_u_m),
            alt_m: self.z_u_m,
        }
    }

    /// True horizontal position.
    pub fn xy(&self) -> [f64; 2] {
        [self.x_e_m, self.y_n_m]
    }
}

/// Reads `truth.jsonl`, keyed by seq.
pub fn load_truth(path: &Path) -> Result<HashMap<u64, TruthRow>, VisionError> {
    let text = std::fs::read_to_string(path).map_err(|e| VisionError::Io {
        what: path.display().to_string(),
        source: e,
    })?;
    let mut m = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let r: TruthRow = serde_json::from_str(line).map_err(|e| VisionError::Frame {
            reason: format!("{}:{}: {e}", path.display(), i + 1),
        })?;
        m.insert(r.seq, r);
    }
    Ok(m)
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The result of odometry over one leg.
#[derive(Debug, Clone, PartialEq)]
pub struct VoRun {
    /// Frames processed.
    pub frames: usize,
    /// True path length, metres.
    pub path_m: f64,
    /// Position error at the end, metres.
    pub final_err_m: f64,
    /// `final_err_m / path_m` in percent.
    pub drift_pct: f64,
    /// Largest error along the leg divided by the distance flown so far (after 100 m), %.
    pub max_drift_pct: f64,
    /// Frames the odometry lost.
    pub lost: usize,
    /// Seconds spent in `VisualOdometry::process` (decoding excluded).
    pub track_s: f64,
}

/// Errors added to the autopilot's inputs (the truth is perfect; an EKF is not).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct InputErrors {
    /// Constant yaw error, degrees.
    pub yaw_bias_deg: f64,
    /// Constant roll and pitch error, degrees (both).
    pub tilt_bias_deg: f64,
    /// Height reads this factor too high (0.01 = 1 %).
    pub height_scale_error: f64,
}

impl InputErrors {
    /// The pose with the errors applied.
    pub fn apply(&self, mut p: FramePose) -> FramePose {
        p.attitude.yaw += self.yaw_bias_deg.to_radians();
        p.attitude.roll += self.tilt_bias_deg.to_radians();
        p.attitude.pitch += self.tilt_bias_deg.to_radians();
        p.height_m *= 1.0 + self.height_scale_error;
        p.alt_m *= 1.0 + self.height_scale_error;
        p
    }
}

/// Runs the odometry over a rendered leg, started at the true first position, with the
/// autopilot inputs taken from the truth plus `errors`.
pub fn run_vo(dir: &Path, cfg: &VisionConfig, errors: InputErrors) -> Result<VoRun, VisionError> {
    let truth = load_truth(&dir.join("truth.jsonl"))?;
    let mut src = ImageDirSource::open(dir)?;
    let cam = CameraModel::new(&cfg.camera)?;
    let mut vo: Option<VisualOdometry> = None;
    let (mut frames, mut lost, mut track_s) = (0, 0, 0.0);
    let mut path_m = 0.0;
    let mut prev: Option<[f64; 2]> = None;
    let (mut final_err_m, mut max_drift_pct) = (0.0, 0.0f64);
    while let Some(f) = src.next_frame()? {
        let Some(t) = truth.get(&f.seq) else { continue };
        let vo = vo.get_or_insert_with(|| VisualOdometry::new(cfg.vo.clone(), cam.clone(), t.xy()));
        let start = Instant::now();
        let step = vo.process(&f.image, &errors.apply(t.pose()))?;
        track_s += start.elapsed().as_secs_f64();
        frames += 1;
        lost += usize::from(step.lost);
        if let Some(p) = prev {
            path_m += dist(p, t.xy());
        }
        prev = Some(t.xy());
        final_err_m = dist(step.position_m, t.xy());
        if path_m >= 100.0 {
            max_drift_pct = max_drift_pct.max(100.0 * final_err_m / path_m);
        }
    }
    Ok(VoRun {
        frames,
        path_m,
        final_err_m,
        drift_pct: 100.0 * final_err_m / path_m.max(1e-9),
        max_drift_pct,
        lost,
        track_s,
    })
}

/// Adds a leg flown with GPS (truth positions) to the map. Returns the path length, metres.
pub fn map_leg(
    dir: &Path,
    cfg: &VisionConfig,
    map: &mut KeyframeMap,
    orb: &mut OrbExtractor,
) -> Result<f64, VisionError> {
    let truth = load_truth(&dir.join("truth.jsonl"))?;
    let mut src = ImageDirSource::open(dir)?;
    let _ = cfg;
    let mut path_m = 0.0;
    let mut prev: Option<[f64; 2]> = None;
    while let Some(f) = src.next_frame()? {
        let Some(t) = truth.get(&f.seq) else { continue };
        if let Some(p) = prev {
            path_m += dist(p, t.xy());
        }
        prev = Some(t.xy());
        map.offer(orb, &f.image, &t.pose(), t.xy())?;
        map.take_refined(); // nothing to store again here (no file)
    }
    Ok(path_m)
}

/// One relocalization query of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryRecord {
    /// Frame seq.
    pub seq: u64,
    /// The true footprint overlaps a keyframe well (the ground centre is within 30 % of the
    /// footprint's short side of a keyframe's): a fix is expected.
    pub eligible: bool,
    /// Fix accepted.
    pub fixed: bool,
    /// Error of the accepted fix against the truth, metres.
    pub err_m: Option<f64>,
    /// The fix's one-sigma, metres.
    pub sigma_m: Option<f64>,
    /// The fix's RANSAC inliers and inlier ratio (`None` without a fix).
    pub inliers: Option<(usize, f64)>,
    /// The fix's keyframe, its position and the truth, metres (`None` without a fix).
    pub fix_at: Option<(u32, [f64; 2], [f64; 2])>,
    /// A verified candidate was rejected by the drift gate.
    pub gate_rejected: bool,
    /// Seconds the query took (features + matching + RANSAC).
    pub query_s: f64,
    /// Why there was no fix (`None` for a fix).
    pub rejection: Option<Rejection>,
}

/// Settings of a relocalization run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelocRun {
    /// The odometry starts at truth + this offset (a drifted estimate), metres.
    pub prior_offset_m: [f64; 2],
    /// Distance "already flown since the last fix" at the start (sets the gate), metres.
    pub since_fix0_m: f64,
    /// Query every n-th frame.
    pub query_every: usize,
    /// Apply accepted fixes to the odometry (as the daemon would).
    pub apply_fixes: bool,
    /// Errors of the autopilot's attitude and height the odometry and the queries get.
    pub errors: InputErrors,
}

/// Flies a leg on odometry, querying the map; returns every query.
pub fn run_reloc(
    dir: &Path,
    cfg: &VisionConfig,
    map: &KeyframeMap,
    reloc: &mut Relocalizer,
    run: RelocRun,
) -> Result<Vec<QueryRecord>, VisionError> {
    let truth = load_truth(&dir.join("truth.jsonl"))?;
    let mut src = ImageDirSource::open(dir)?;
    let cam = CameraModel::new(&cfg.camera)?;
    let mut vo: Option<VisualOdometry> = None;
    let mut since_fix = run.since_fix0_m;
    let mut last_dist = 0.0;
    let mut out = Vec::new();
    let mut k = 0usize;
    while let Some(f) = src.next_frame()? {
        let Some(t) = truth.get(&f.seq) else { continue };
        let true_pose = t.pose();
        let pose = run.errors.apply(true_pose);
        let vo = vo.get_or_insert_with(|| {
            let p = t.xy();
            VisualOdometry::new(
                cfg.vo.clone(),
                cam.clone(),
                [p[0] + run.prior_offset_m[0], p[1] + run.prior_offset_m[1]],
            )
        });
        let step = vo.process(&f.image, &pose)?;
        since_fix += step.distance_m - last_dist;
        last_dist = step.distance_m;
        k += 1;
        if k % run.query_every.max(1) != 0 {
            continue;
        }
        let proj = GroundProjector::new(&cfg.camera, true_pose.attitude, true_pose.height_m);
        let c = proj.center_offset().unwrap_or([0.0; 2]);
        let center = [t.x_e_m + c[0], t.y_n_m + c[1]];
        let short = proj.footprint_width_m(cfg.camera.width_px.min(cfg.camera.height_px));
        let eligible = !map.near(center, 0.3 * short).is_empty();
        let prior = Prior {
            estimate_m: step.position_m,
            since_fix_m: since_fix,
        };
        let start = Instant::now();
        let outcome = reloc.query(map, &f.image, &pose, &prior)?;
        let query_s = start.elapsed().as_secs_f64();
        let mut rec = QueryRecord {
            seq: f.seq,
            eligible,
            fixed: false,
            err_m: None,
            sigma_m: None,
            inliers: None,
            fix_at: None,
            gate_rejected: false,
            query_s,
            rejection: None,
        };
        match outcome {
            Outcome::Fix(fix) => {
                rec.fixed = true;
                rec.err_m = Some(dist(fix.position_m, t.xy()));
                rec.sigma_m = Some(fix.sigma_m);
                rec.inliers = Some((fix.inliers, fix.inlier_ratio));
                rec.fix_at = Some((fix.keyframe_id, fix.position_m, t.xy()));
                if run.apply_fixes {
                    vo.reset(fix.position_m);
                    since_fix = 0.0;
                    last_dist = 0.0;
                }
            }
            Outcome::Rejected(r) => {
                rec.gate_rejected = matches!(r, Rejection::OutsideGate { .. });
                rec.rejection = Some(r);
            }
        }
        out.push(rec);
    }
    Ok(out)
}

/// Percentile (nearest rank) of a sample; `NaN` if empty.
pub fn percentile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * s.len() as f64).ceil() as usize;
    s[rank.clamp(1, s.len()) - 1]
}
