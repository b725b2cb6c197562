//! Relocalization: recognise mapped ground and turn it into a position fix.
//!
//! 1. **Gate.** The odometry says the camera is at `estimate`, and the drift bound says the
//!    truth is within `gate = gate_floor_m + alpha x since_fix_m` of it. Only keyframes whose
//!    ground centre is within `gate + footprint / 2` are compared at all, and a verified
//!    position farther than `gate` from the estimate is **rejected**: on repetitive ground a
//!    wrong keyframe can verify perfectly, and the gate is what stops it.
//! 2. **Match.** ORB features of the query, projected on the ground with the attitude and
//!    height, are matched to each candidate's descriptors (Hamming, Lowe ratio test: on the
//!    8 m-periodic grass most features have a twin in the same keyframe and fail it).
//! 3. **Verify.** 2-D rigid RANSAC ([`super::ransac`]) between the query's ground offsets and
//!    the keyframe's georeferenced points; the heading correction must stay within
//!    `max_rotation_deg`, and the fix needs `min_inliers` inliers and an inlier ratio of
//!    `min_inlier_ratio`.
//! 4. **Covariance.** Per axis: inlier residual variance / inliers, inflated by 4 for
//!    correlated errors, plus a (0.1 m)^2 floor for the keyframe's own georeferencing.

use super::VisionError;
use super::config::RelocConfig;
use super::keyframes::{GroundFeatures, KeyframeMap, MapKeyframe, OrbExtractor, hamming};
use super::ransac::fit_rigid;
use super::vo::FramePose;
use opencv::core::Mat;

/// Where the odometry thinks the camera is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prior {
    /// Odometry position (east, north), home frame, metres.
    pub estimate_m: [f64; 2],
    /// Distance flown since the last fix (or the outage start), metres.
    pub since_fix_m: f64,
}

/// A verified fix.
#[derive(Debug, Clone, PartialEq)]
pub struct RelocFix {
    /// Camera position (east, north), home frame, metres.
    pub position_m: [f64; 2],
    /// Covariance of the position, m^2 (row-major 2 x 2).
    pub cov_m2: [[f64; 2]; 2],
    /// One-sigma horizontal uncertainty, metres (sqrt of the larger eigenvalue).
    pub sigma_m: f64,
    /// The keyframe it verified against.
    pub keyframe_id: u32,
    /// RANSAC inliers.
    pub inliers: usize,
    /// Inliers / ratio-test matches.
    pub inlier_ratio: f64,
    /// Heading correction found, degrees.
    pub theta_deg: f64,
    /// Distance from the odometry estimate, metres.
    pub correction_m: f64,
}

/// Why there is no fix.
#[derive(Debug, Clone, PartialEq)]
pub enum Rejection {
    /// No keyframe inside the gate.
    NoCandidate,
    /// Candidates, but none verified (best inlier count and ratio given).
    NotVerified {
        /// Best candidate's inliers.
        inliers: usize,
        /// Its ratio.
        ratio: f64,
    },
    /// A candidate verified, but its position is outside the drift gate.
    OutsideGate {
        /// Distance of the verified position from the estimate, metres.
        distance_m: f64,
        /// The gate radius, metres.
        gate_m: f64,
        /// The verified (rejected) position.
        position_m: [f64; 2],
        /// Its inliers.
        inliers: usize,
    },
}

/// The outcome of one query.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// Accepted.
    Fix(RelocFix),
    /// Not accepted.
    Rejected(Rejection),
}

/// Relocalization, with its own ORB extractor.
#[derive(Debug)]
pub struct Relocalizer {
    cfg: RelocConfig,
    orb: OrbExtractor,
}

/// Ratio-test matches from the query to one keyframe: (query offset, map point).
fn matches(cfg: &RelocConfig, q: &GroundFeatures, kf: &MapKeyframe) -> Vec<([f64; 2], [f64; 2])> {
    let mut out = Vec::new();
    for (qi, qd) in q.descriptors.iter().enumerate() {
        let (mut best, mut second, mut bi) = (u32::MAX, u32::MAX, 0);
        for (j, d) in kf.descriptors.iter().enumerate() {
            let h = hamming(qd, d);
            if h < best {
                second = best;
                best = h;
                bi = j;
            } else if h < second {
                second = h;
            }
        }
        if best <= cfg.max_hamming && f64::from(best) < cfg.ratio * f64::from(second) {
            let p = kf.points_m[bi];
            out.push((q.offsets_m[qi], [f64::from(p[0]), f64::from(p[1])]));
        }
    }
    out
}

impl Relocalizer {
    /// With its settings and an extractor (the same feature count as the map's).
    pub fn new(cfg: RelocConfig, orb: OrbExtractor) -> Self {
        Self { cfg, orb }
    }

    /// The gate radius for a prior, metres.
    pub fn gate_m(&self, prior: &Prior) -> f64 {
        self.cfg.gate_floor_m + self.cfg.alpha * prior.since_fix_m.max(0.0)
    }

    /// Keyframes worth comparing for a prior (nearest first, at most `max_candidates`).
    pub fn candidates<'m>(&self, map: &'m KeyframeMap, prior: &Prior) -> Vec<&'m MapKeyframe> {
        let gate = self.gate_m(prior);
        let mut c: Vec<&MapKeyframe> = map
            .near(prior.estimate_m, gate + 100.0)
            .into_iter()
            .filter(|k| {
                let d = (k.ground_center_m[0] - prior.estimate_m[0])
                    .hypot(k.ground_center_m[1] - prior.estimate_m[1]);
                d <= gate + 0.5 * f64::from(k.footprint_m)
            })
            .collect();
        c.truncate(self.cfg.max_candidates);
        c
    }

    /// One query: the frame, its pose, and the odometry prior.
    pub fn query(
        &mut self,
        map: &KeyframeMap,
        image: &Mat,
        pose: &FramePose,
        prior: &Prior,
    ) -> Result<Outcome, VisionError> {
        let cands = self.candidates(map, prior);
        if cands.is_empty() {
            return Ok(Outcome::Rejected(Rejection::NoCandidate));
        }
        let q = self.orb.extract(image, pose)?;
        let max_theta = self.cfg.max_rotation_deg.to_radians();
        let mut best: Option<(usize, f64, u32, super::ransac::RigidFit)> = None;
        let mut best_any = (0usize, 0.0f64);
        for kf in cands {
            let pairs = matches(&self.cfg, &q, kf);
            let Some(fit) = fit_rigid(
                &pairs,
                self.cfg.inlier_m,
                max_theta,
                self.cfg.ransac_iters,
                pose.t_us ^ u64::from(kf.id),
            ) else {
                continue;
            };
            let n = fit.inliers.len();
            let ratio = n as f64 / pairs.len().max(1) as f64;
            if n > best_any.0 {
                best_any = (n, ratio);
            }
            if n >= self.cfg.min_inliers
                && ratio >= self.cfg.min_inlier_ratio
                && best.as_ref().is_none_or(|b| n > b.0)
            {
                best = Some((n, ratio, kf.id, fit));
            }
        }
        let Some((n, ratio, id, fit)) = best else {
            return Ok(Outcome::Rejected(Rejection::NotVerified {
                inliers: best_any.0,
                ratio: best_any.1,
            }));
        };
        let gate = self.gate_m(prior);
        let dist = (fit.position_m[0] - prior.estimate_m[0])
            .hypot(fit.position_m[1] - prior.estimate_m[1]);
        if dist > gate {
            return Ok(Outcome::Rejected(Rejection::OutsideGate {
                distance_m: dist,
                gate_m: gate,
                position_m: fit.position_m,
                inliers: n,
            }));
        }
        // The fit's own noise (rms over the inliers) plus the map's georeferencing error.
        let var = 4.0 * fit.rms_m.powi(2) / (2.0 * n as f64) + 0.01 + self.cfg.map_sigma_m.powi(2);
        Ok(Outcome::Fix(RelocFix {
            position_m: fit.position_m,
            cov_m2: [[var, 0.0], [0.0, var]],
            sigma_m: var.sqrt(),
            keyframe_id: id,
            inliers: n,
            inlier_ratio: ratio,
            theta_deg: fit.theta_rad.to_degrees(),
            correction_m: dist,
        }))
    }
}
