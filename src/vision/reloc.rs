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
//!    `min_inlier_ratio`. **Guided matching**: a candidate whose fit has at least half of
//!    `min_inliers` is matched again, each query feature against the keyframe's points
//!    within `guided_radius_m` of where the fit puts it (best Hamming there, ratio test
//!    among those points only), and fitted again: the ratio test over the whole keyframe
//!    drops true matches whose descriptor has a near twin anywhere in it (a changed light,
//!    wind on the vegetation), and the fit's position finds them among a few neighbours.
//!    **Ambiguity**: a fit is refused when the ratio-test matches it does not explain hold
//!    a second consensus elsewhere ([`rival_consensus`]), or when two keyframes verify at
//!    positions that disagree (`ambiguity_ratio`).
//! 4. **Covariance.** Per axis: inlier residual variance / inliers, inflated by 4 for
//!    correlated errors, plus a (0.1 m)^2 floor for the keyframe's own georeferencing.

use super::VisionError;
use super::config::RelocConfig;
use super::keyframes::{
    GroundFeatures, KeyframeMap, MapKeyframe, OrbExtractor, hamming, nearest_two,
};
use super::ransac::{fit_rigid, rot};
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
    /// A candidate verified, but its ratio-test matches hold a second consensus almost as
    /// strong at another position (moved shadows, a repeated pattern): no fix.
    Ambiguous {
        /// Inliers of the fit.
        inliers: usize,
        /// Inliers of the rival consensus.
        rival_inliers: usize,
        /// Distance of the rival's position from the fit's, metres.
        rival_offset_m: f64,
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
/// Matched pairs for the 2-D fit: (query ground offset, map point), metres.
type Pairs = Vec<([f64; 2], [f64; 2])>;

/// How far below the query's lens a map point lies, metres, if both altitudes are known
/// (the point's own, triangulated or its keyframe's ground plane, and the query lens's) and
/// the point is at least a metre below; else `None` (the query's ground plane is used).
fn drop_below_m(pose: &FramePose, point_alt_m: Option<&f32>) -> Option<f64> {
    let d = pose.alt_m - f64::from(*point_alt_m?);
    (d >= 1.0 && pose.height_m > 0.0).then_some(d)
}

/// Ratio-test matches of the query against one keyframe: (query ground offset, map point),
/// the query feature index of each, and the drop below the lens it was projected to. A
/// query feature matched to a point whose altitude is known is projected to that point's
/// altitude (its offset scaled by drop / height), not to the query's ground plane: a roof,
/// a crown or a slope then lands where the map has it ("Points off the ground" in
/// [`super::keyframes`]).
/// Keyframe point `i`'s drop below the lens, and the scale of a query offset projected to
/// it (the query's offsets are on the plane `height_m` under the lens).
fn point_drop(pose: &FramePose, kf: &MapKeyframe, i: usize) -> (f64, f64) {
    let drop = drop_below_m(pose, kf.point_alt_m.get(i)).unwrap_or(pose.height_m);
    (drop, drop / pose.height_m)
}

fn matches(
    cfg: &RelocConfig,
    q: &GroundFeatures,
    kf: &MapKeyframe,
    pose: &FramePose,
) -> (Pairs, Vec<usize>, Vec<f64>) {
    let mut out = Vec::new();
    let mut idx = Vec::new();
    let mut drops = Vec::new();
    for (qi, qd) in q.descriptors.iter().enumerate() {
        let (best, second, bi) = nearest_two(qd, &kf.descriptors);
        if best <= cfg.max_hamming && f64::from(best) < cfg.ratio * f64::from(second) {
            let p = kf.points_m[bi];
            let o = q.offsets_m[qi];
            let (drop, k) = point_drop(pose, kf, bi);
            out.push(([o[0] * k, o[1] * k], [f64::from(p[0]), f64::from(p[1])]));
            idx.push(qi);
            drops.push(drop);
        }
    }
    (out, idx, drops)
}

/// Guided matches of the query against one keyframe, given a first `fit` of it: each query
/// feature against the keyframe's points within `radius_m` of where the fit puts it (its
/// offset scaled to each point's drop, as in [`matches`]), the nearest descriptor there if
/// within `max_hamming` and `ratio` x the second nearest there. Same output as [`matches`].
fn guided_matches(
    cfg: &RelocConfig,
    q: &GroundFeatures,
    kf: &MapKeyframe,
    pose: &FramePose,
    fit: &super::ransac::RigidFit,
) -> (Pairs, Vec<usize>, Vec<f64>) {
    let r2 = cfg.guided_radius_m.powi(2);
    let drops_k: Vec<(f64, f64)> = (0..kf.points_m.len())
        .map(|i| point_drop(pose, kf, i))
        .collect();
    let mut out = Vec::new();
    let mut idx = Vec::new();
    let mut drops = Vec::new();
    for (qi, (qd, o)) in q.descriptors.iter().zip(&q.offsets_m).enumerate() {
        let ro = rot(fit.theta_rad, *o);
        let (mut best, mut second, mut bi) = (u32::MAX, u32::MAX, usize::MAX);
        for (i, (p, d)) in kf.points_m.iter().zip(&kf.descriptors).enumerate() {
            let k = drops_k[i].1;
            let dx = fit.position_m[0] + ro[0] * k - f64::from(p[0]);
            let dy = fit.position_m[1] + ro[1] * k - f64::from(p[1]);
            if dx * dx + dy * dy > r2 {
                continue;
            }
            let h = hamming(qd, d);
            if h < best {
                (second, best, bi) = (best, h, i);
            } else if h < second {
                second = h;
            }
        }
        let unique = second == u32::MAX || f64::from(best) < cfg.ratio * f64::from(second);
        if bi != usize::MAX && best <= cfg.max_hamming && unique {
            let (drop, k) = drops_k[bi];
            let p = kf.points_m[bi];
            out.push(([o[0] * k, o[1] * k], [f64::from(p[0]), f64::from(p[1])]));
            idx.push(qi);
            drops.push(drop);
        }
    }
    (out, idx, drops)
}

/// The rival of a `fit` among the ratio-test `pairs`: the strongest consensus of the pairs
/// the fit does not explain (residual over 2 x `inlier_m`), if it lies more than 2 x
/// `inlier_m` from the fit and holds at least `ambiguity_ratio` x the pairs the fit explains
/// (and a third of `min_inliers`). Returns its inliers and its distance from the fit.
/// A moved shadow or a repeated pattern gives two such consensus sets, and the larger one
/// need not be the ground: such a query is refused rather than fixed on either.
fn rival_consensus(
    cfg: &RelocConfig,
    pairs: &Pairs,
    fit: &super::ransac::RigidFit,
    max_theta_rad: f64,
    seed: u64,
) -> Option<(usize, f64)> {
    if cfg.ambiguity_ratio <= 0.0 {
        return None;
    }
    let far = 2.0 * cfg.inlier_m;
    let (mut explained, mut rest) = (0usize, Vec::new());
    for &(o, p) in pairs {
        if fit.residual_m(o, p) <= far {
            explained += 1;
        } else {
            rest.push((o, p));
        }
    }
    let floor = (cfg.min_inliers / 3).max(3);
    let rival = fit_rigid(
        &rest,
        cfg.inlier_m,
        max_theta_rad,
        cfg.ransac_iters,
        seed ^ 0x5eed,
    )?;
    let n = rival.inliers.len();
    let offset_m =
        (rival.position_m[0] - fit.position_m[0]).hypot(rival.position_m[1] - fit.position_m[1]);
    (n >= floor && n as f64 >= cfg.ambiguity_ratio * explained as f64 && offset_m > far)
        .then_some((n, offset_m))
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

    /// Keyframes worth comparing for a prior and a query whose footprint's short side is
    /// `footprint_m` (nearest first, at most `max_candidates`): within the gate, and of a
    /// scale ORB can match (footprints within `max_scale_ratio` of each other; a NaN
    /// footprint does not filter). The scale is asked before the count is cut: the climb out
    /// of home leaves small keyframes there that would otherwise take the places of the
    /// ones a query at the homing height can match.
    pub fn candidates<'m>(
        &self,
        map: &'m KeyframeMap,
        prior: &Prior,
        footprint_m: f64,
    ) -> Vec<&'m MapKeyframe> {
        let gate = self.gate_m(prior);
        let max_scale = self.cfg.max_scale_ratio;
        let mut c: Vec<&MapKeyframe> = map
            .near(prior.estimate_m, gate + 100.0)
            .into_iter()
            .filter(|k| {
                let d = (k.ground_center_m[0] - prior.estimate_m[0])
                    .hypot(k.ground_center_m[1] - prior.estimate_m[1]);
                let scale = f64::from(k.footprint_m) / footprint_m;
                d <= gate + 0.5 * f64::from(k.footprint_m)
                    && !(scale > max_scale || scale < 1.0 / max_scale)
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
        let cam = &self.orb.camera().cfg;
        // As the map measures a keyframe's (`KeyframeMap::offer`).
        let footprint_m = super::geometry::GroundProjector::new(cam, pose.attitude, pose.height_m)
            .footprint_width_m(cam.width_px.min(cam.height_px));
        let cands = self.candidates(map, prior, footprint_m);
        if cands.is_empty() {
            return Ok(Outcome::Rejected(Rejection::NoCandidate));
        }
        // The ground tolerances are metres as measured at the mapped heights; below
        // `FULL_TOLERANCE_HEIGHT_M` they shrink with the height, as a pixel does.
        let cfg = self.cfg.at_height(pose.height_m);
        let cfg = &cfg;
        let q = self.orb.extract(image, pose)?;
        let max_theta = cfg.max_rotation_deg.to_radians();
        let mut best: Option<(usize, f64, u32, super::ransac::RigidFit, Vec<Observation>)> = None;
        let mut best_any = (0usize, 0.0f64);
        let mut ambiguous: Option<(usize, usize, f64)> = None;
        let mut verified_at: Vec<(usize, [f64; 2])> = Vec::new();
        for kf in cands {
            let (pairs, qidx, drops) = matches(cfg, &q, kf, pose);
            let seed = pose.t_us ^ u64::from(kf.id);
            let fit_of =
                |pairs: &Pairs| fit_rigid(pairs, cfg.inlier_m, max_theta, cfg.ransac_iters, seed);
            let Some(fit) = fit_of(&pairs) else {
                continue;
            };
            let guide = cfg.guided_radius_m > 0.0 && 2 * fit.inliers.len() >= cfg.min_inliers;
            let guided = guide
                .then(|| {
                    let (gp, gi, gd) = guided_matches(cfg, &q, kf, pose, &fit);
                    fit_of(&gp).map(|gf| (gp, gi, gd, gf))
                })
                .flatten()
                .filter(|g| g.3.inliers.len() > fit.inliers.len());
            let ratio_pairs = &pairs;
            let (pairs, qidx, drops, fit) = match &guided {
                Some((gp, gi, gd, gf)) => (gp, gi, gd, gf),
                None => (&pairs, &qidx, &drops, &fit),
            };
            let n = fit.inliers.len();
            let ratio = n as f64 / pairs.len().max(1) as f64;
            if n > best_any.0 {
                best_any = (n, ratio);
            }
            if n < cfg.min_inliers || ratio < cfg.min_inlier_ratio {
                continue;
            }
            // The rival is looked for among the ratio-test matches: the guided ones all
            // agree with the fit by construction.
            if let Some(r) = rival_consensus(cfg, ratio_pairs, fit, max_theta, seed) {
                ambiguous.get_or_insert((n, r.0, r.1));
                continue;
            }
            verified_at.push((n, fit.position_m));
            if best.as_ref().is_none_or(|b| n > b.0) {
                let obs = fit
                    .inliers
                    .iter()
                    .filter_map(|&i| {
                        Some(Observation {
                            pixel_px: *q.pixels_px.get(*qidx.get(i)?)?,
                            map_m: pairs[i].1,
                            above_ground_m: pose.height_m - drops.get(i)?,
                        })
                    })
                    .collect();
                best = Some((n, ratio, kf.id, fit.clone(), obs));
            }
        }
        let Some((n, ratio, id, mut fit, obs)) = best else {
            if let Some((inliers, rival_inliers, rival_offset_m)) = ambiguous {
                return Ok(Outcome::Rejected(Rejection::Ambiguous {
                    inliers,
                    rival_inliers,
                    rival_offset_m,
                }));
            }
            return Ok(Outcome::Rejected(Rejection::NotVerified {
                inliers: best_any.0,
                ratio: best_any.1,
            }));
        };
        // Two keyframes that verify must agree: a consensus of points above the ground
        // (roofs, trees) shifts a fit by their height / (camera height - theirs) x the
        // baseline to the keyframe's camera, and differently for each keyframe.
        if cfg.ambiguity_ratio > 0.0 {
            let far = 2.0 * cfg.inlier_m;
            if let Some(&(m, p)) = verified_at.iter().find(|(m, p)| {
                (p[0] - fit.position_m[0]).hypot(p[1] - fit.position_m[1]) > far
                    && *m as f64 >= cfg.ambiguity_ratio * n as f64
            }) {
                return Ok(Outcome::Rejected(Rejection::Ambiguous {
                    inliers: n,
                    rival_inliers: m,
                    rival_offset_m: (p[0] - fit.position_m[0]).hypot(p[1] - fit.position_m[1]),
                }));
            }
        }
        let refined = if cfg.refine_pose {
            refine_pose(&self.orb.camera().cfg, pose, &fit, &obs)
        } else {
            None
        };
        if let Some(r) = &refined {
            tracing::debug!(
                rigid_m = ?fit.position_m, refined_m = ?r.position_m, height_m = r.height_m,
                droll_deg = r.correction_rad[0].to_degrees(), dpitch_deg = r.correction_rad[1].to_degrees(),
                rms_px = r.rms_px, "vision: fix pose refined on the image"
            );
            fit.position_m = r.position_m;
        }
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
        let var = 4.0 * fit.rms_m.powi(2) / (2.0 * n as f64) + 0.01 + cfg.map_sigma_m.powi(2);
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

/// A verified match for the pose refinement: the query feature's undistorted pixel and the
/// georeferenced ground point it matched.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Undistorted pixel (column, row).
    pub pixel_px: [f64; 2],
    /// Map point (east, north), home frame, metres.
    pub map_m: [f64; 2],
    /// How far above the query's ground plane the map point is, metres (0 on it).
    pub above_ground_m: f64,
}

/// A fix's camera pose refined on the image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefinedPose {
    /// Camera position (east, north), metres.
    pub position_m: [f64; 2],
    /// Lens height above the ground, metres.
    pub height_m: f64,
    /// Correction to the autopilot's roll, pitch, yaw, radians.
    pub correction_rad: [f64; 3],
    /// RMS reprojection error of the observations, pixels.
    pub rms_px: f64,
}

/// One-sigma priors of the refinement: how far the autopilot's attitude and height may be
/// off (measured on PX4 SIH after a GPS cut: roll 1.5-4 deg and height up to 9 % off the
/// simulator's truth), and the pixel noise of a match (the map's georeferencing at the
/// ground sample distance dominates it).
const TILT_SIGMA_RAD: f64 = 0.07;
const YAW_SIGMA_RAD: f64 = 0.09;
const HEIGHT_SIGMA_FRAC: f64 = 0.12;
const PIXEL_SIGMA_PX: f64 = 3.0;

/// The corrections a refinement may find before it is refused (a wrong minimum, or a
/// geometry that cannot separate tilt from position): 10 deg of tilt, 30 % of height.
const MAX_TILT_CORRECTION_RAD: f64 = 0.175;

/// The refined pose is taken only if its reprojection RMS is this many times below the
/// autopilot pose's (at the 2-D fit's position).
const MIN_RMS_GAIN: f64 = 1.3;
const MAX_HEIGHT_CORRECTION_FRAC: f64 = 0.3;

/// The camera position a 2-D fit gives is only as good as the attitude and height the
/// ground offsets were projected with: at 30 m, 1 deg of roll moves every offset, and so the
/// fix, by half a metre, and a tilt error is a translation to a 2-D fit. Here the pose is
/// re-estimated from the image itself: Gauss-Newton on the reprojection error of the
/// verified matches over (east, north, height, roll, pitch, yaw corrections), with the
/// autopilot's attitude and height as priors (so that a geometry that cannot tell tilt
/// from position keeps the autopilot's). `None` (keep the 2-D fit) with fewer than 8
/// observations, no convergence, or corrections beyond the plausible.
pub fn refine_pose(
    cam: &super::config::CameraConfig,
    pose: &FramePose,
    fit: &super::ransac::RigidFit,
    obs: &[Observation],
) -> Option<RefinedPose> {
    use super::geometry::{AttitudeRad, GroundProjector};
    use nalgebra::{SMatrix, SVector};
    if obs.len() < 8 || !pose.height_m.is_finite() || pose.height_m <= 0.0 {
        return None;
    }
    let h0 = pose.height_m;
    let a0 = pose.attitude;
    // x = [east, north, height, droll, dpitch, dyaw]; the 2-D fit's heading correction
    // (anticlockwise) is a yaw correction (clockwise) of the opposite sign.
    let mut x = SVector::<f64, 6>::new(
        fit.position_m[0],
        fit.position_m[1],
        h0,
        0.0,
        0.0,
        -fit.theta_rad,
    );
    let residuals = |x: &SVector<f64, 6>| -> Option<Vec<f64>> {
        let att = AttitudeRad {
            roll: a0.roll + x[3],
            pitch: a0.pitch + x[4],
            yaw: a0.yaw + x[5],
        };
        let proj = GroundProjector::new(cam, att, x[2]);
        let mut r = Vec::with_capacity(2 * obs.len() + 4);
        for o in obs {
            let px = proj.pixel_of_point(
                [o.map_m[0] - x[0], o.map_m[1] - x[1]],
                x[2] - o.above_ground_m,
            )?;
            r.push((px[0] - o.pixel_px[0]) / PIXEL_SIGMA_PX);
            r.push((px[1] - o.pixel_px[1]) / PIXEL_SIGMA_PX);
        }
        r.push(x[3] / TILT_SIGMA_RAD);
        r.push(x[4] / TILT_SIGMA_RAD);
        r.push((x[5] + fit.theta_rad) / YAW_SIGMA_RAD);
        r.push((x[2] - h0) / (HEIGHT_SIGMA_FRAC * h0));
        r.iter().all(|v| v.is_finite()).then_some(r)
    };
    let cost = |r: &[f64]| r.iter().map(|v| v * v).sum::<f64>();
    let steps = [1e-3, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5];
    let mut r = residuals(&x)?;
    let n = obs.len();
    let pixel_rms = |r: &[f64]| {
        (r[..2 * n].iter().map(|v| v * v).sum::<f64>() / n as f64).sqrt() * PIXEL_SIGMA_PX
    };
    let rms0_px = pixel_rms(&r);
    let mut c = cost(&r);
    let mut lambda = 1e-3;
    let mut converged = false;
    for _ in 0..20 {
        let m = r.len();
        let mut jtj = SMatrix::<f64, 6, 6>::zeros();
        let mut jtr = SVector::<f64, 6>::zeros();
        let mut cols: Vec<Vec<f64>> = Vec::with_capacity(6);
        for (k, h) in steps.iter().enumerate() {
            let mut xk = x;
            xk[k] += h;
            let rk = residuals(&xk)?;
            cols.push((0..m).map(|i| (rk[i] - r[i]) / h).collect());
        }
        for a in 0..6 {
            jtr[a] = (0..m).map(|i| cols[a][i] * r[i]).sum();
            for b in a..6 {
                let v: f64 = (0..m).map(|i| cols[a][i] * cols[b][i]).sum();
                jtj[(a, b)] = v;
                jtj[(b, a)] = v;
            }
        }
        let mut stepped = false;
        for _ in 0..8 {
            let mut damped = jtj;
            for k in 0..6 {
                damped[(k, k)] *= 1.0 + lambda;
            }
            let Some(dx) = damped.cholesky().map(|ch| ch.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let xn = x + dx;
            if let Some(rn) = residuals(&xn) {
                let cn = cost(&rn);
                if cn < c {
                    let small =
                        dx.fixed_rows::<3>(0).norm() < 1e-3 && dx.fixed_rows::<3>(3).norm() < 1e-6;
                    x = xn;
                    r = rn;
                    c = cn;
                    lambda = (lambda * 0.3).max(1e-9);
                    stepped = true;
                    converged = small;
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !stepped {
            converged = true; // no step lowers the cost: at the minimum
        }
        if converged {
            break;
        }
    }
    let rms_px = pixel_rms(&r);
    // Only a refinement that explains the image clearly better than the autopilot's pose
    // does: with a right attitude the six free parameters fit the pixel noise, and the 2-D
    // fit (three) is the more accurate (measured on the bench: 0.11 m median error for the
    // 2-D fit, 0.29 m refined).
    let significant = rms0_px > MIN_RMS_GAIN * rms_px;
    let plausible = significant
        && x[3].abs() <= MAX_TILT_CORRECTION_RAD
        && x[4].abs() <= MAX_TILT_CORRECTION_RAD
        && (x[2] / h0 - 1.0).abs() <= MAX_HEIGHT_CORRECTION_FRAC;
    (converged && plausible && x.iter().all(|v| v.is_finite())).then_some(RefinedPose {
        position_m: [x[0], x[1]],
        height_m: x[2],
        correction_rad: [x[3], x[4], x[5]],
        rms_px,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::config::CameraConfig;
    use crate::vision::geometry::{AttitudeRad, GroundProjector};
    use crate::vision::ransac::fit_rigid;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Matches a camera at `truth` sees, with the query's ground offsets projected with the
    /// autopilot's `believed` attitude and height (pixel noise `noise_px`); returns the pairs
    /// for the 2-D fit and the observations for the refinement.
    fn scene(
        cam: &CameraConfig,
        truth: (AttitudeRad, f64, [f64; 2]),
        believed: (AttitudeRad, f64),
        noise_px: f64,
        seed: u64,
    ) -> (Pairs, Vec<Observation>) {
        let (att, h, c) = truth;
        let real = GroundProjector::new(cam, att, h);
        let seen = GroundProjector::new(cam, believed.0, believed.1);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (mut pairs, mut obs) = (Vec::new(), Vec::new());
        while obs.len() < 120 {
            // Matches over the right half of the image only: the overlap with a keyframe
            // beside the track (the hard case for telling tilt from position).
            let u = rng.gen_range(0.5..1.0) * f64::from(cam.width_px);
            let v = rng.gen_range(0.0..1.0) * f64::from(cam.height_px);
            let Some(g) = real.ground_offset(u, v) else {
                continue;
            };
            let map = [c[0] + g[0], c[1] + g[1]];
            let (nu, nv) = (
                u + rng.gen_range(-noise_px..=noise_px),
                v + rng.gen_range(-noise_px..=noise_px),
            );
            let Some(q) = seen.ground_offset(nu, nv) else {
                continue;
            };
            pairs.push((q, map));
            obs.push(Observation {
                pixel_px: [nu, nv],
                map_m: map,
                above_ground_m: 0.0,
            });
        }
        (pairs, obs)
    }

    fn err(a: [f64; 2], b: [f64; 2]) -> f64 {
        (a[0] - b[0]).hypot(a[1] - b[1])
    }

    /// A keyframe of 200 points with random descriptors, the second hundred of them each a
    /// 1-bit twin of one of the first (far from it on the ground: repetitive texture); and a
    /// query camera at `c` (rotated by `theta`) that sees all 200, its descriptors 10 bits
    /// off the map's (a changed light).
    fn twinned_scene(c: [f64; 2], theta: f64) -> (MapKeyframe, GroundFeatures, FramePose) {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut points_m = Vec::new();
        let mut descriptors: Vec<[u8; 32]> = Vec::new();
        for i in 0..200 {
            points_m.push([
                c[0] as f32 + rng.gen_range(-30.0..30.0f32),
                c[1] as f32 + rng.gen_range(-22.0..22.0f32),
            ]);
            let d = if i < 100 {
                rng.r#gen::<[u8; 32]>()
            } else {
                let mut d = descriptors[i - 100];
                d[2 + i % 30] ^= 0b1;
                d
            };
            descriptors.push(d);
        }
        let (sin, cos) = (-theta).sin_cos();
        let mut q = GroundFeatures {
            offsets_m: Vec::new(),
            descriptors: Vec::new(),
            pixels_px: Vec::new(),
        };
        for (p, d) in points_m.iter().zip(&descriptors) {
            let g = [f64::from(p[0]) - c[0], f64::from(p[1]) - c[1]];
            q.offsets_m
                .push([cos * g[0] - sin * g[1], sin * g[0] + cos * g[1]]);
            // 10 bits off its point and 11 off its twin: the ratio test (0.8) fails.
            let mut d = *d;
            d[0] ^= 0xff;
            d[1] ^= 0b11;
            q.descriptors.push(d);
            q.pixels_px.push([0.0, 0.0]);
        }
        let n = points_m.len();
        let kf = MapKeyframe {
            id: 1,
            t_us: 1,
            camera_m: c,
            ground_center_m: c,
            footprint_m: 44.0,
            points_m,
            descriptors,
            camera_alt_m: 30.0,
            height_m: 30.0,
            point_alt_m: vec![0.0; n],
        };
        let pose = FramePose {
            t_us: 9,
            attitude: AttitudeRad::default(),
            height_m: 30.0,
            alt_m: 30.0,
        };
        (kf, q, pose)
    }

    /// `n` pairs of offsets seen from `c` (no rotation), plus `noise` random mismatches.
    fn consensus(rng: &mut ChaCha8Rng, c: [f64; 2], n: usize) -> Pairs {
        (0..n)
            .map(|_| {
                let o = [rng.gen_range(-30.0..30.0), rng.gen_range(-22.0..22.0)];
                (o, [c[0] + o[0], c[1] + o[1]])
            })
            .collect()
    }

    #[test]
    fn a_second_consensus_elsewhere_makes_a_fit_ambiguous_and_noise_does_not() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let cfg = RelocConfig::default();
        let c = [50.0, 20.0];
        let mut pairs = consensus(&mut rng, c, 30);
        for _ in 0..40 {
            let o = [rng.gen_range(-30.0..30.0), rng.gen_range(-22.0..22.0)];
            let p = [rng.gen_range(0.0..100.0), rng.gen_range(-10.0..50.0)];
            pairs.push((o, p));
        }
        let fit = fit_rigid(&pairs, cfg.inlier_m, 0.1, 300, 1).expect("a fit");
        assert!(err(fit.position_m, c) < 0.1, "{:?}", fit.position_m);
        assert_eq!(
            rival_consensus(&cfg, &pairs, &fit, 0.1, 1),
            None,
            "noise alone"
        );
        // A shifted copy of the scene (a moved shadow, a repeated pattern), 4 m away, with
        // 20 pairs: two thirds of the fit's.
        let shifted = consensus(&mut rng, [c[0] + 4.0, c[1] - 0.5], 20);
        pairs.extend(shifted);
        let fit = fit_rigid(&pairs, cfg.inlier_m, 0.1, 300, 1).expect("a fit");
        let (n, offset_m) = rival_consensus(&cfg, &pairs, &fit, 0.1, 1).expect("a rival");
        assert!((18..=32).contains(&n), "{n} rival inliers");
        assert!((offset_m - 4.03).abs() < 0.3, "{offset_m} m");
        // A weak copy (5 pairs, a sixth of the fit's) is no rival.
        let mut weak = consensus(&mut rng, c, 30);
        weak.extend(consensus(&mut rng, [c[0] + 4.0, c[1]], 5));
        let fit = fit_rigid(&weak, cfg.inlier_m, 0.1, 300, 1).expect("a fit");
        assert_eq!(rival_consensus(&cfg, &weak, &fit, 0.1, 1), None);
        // Off, it is off.
        let off = RelocConfig {
            ambiguity_ratio: 0.0,
            ..cfg
        };
        assert_eq!(rival_consensus(&off, &pairs, &fit, 0.1, 1), None);
    }

    #[test]
    fn guided_matching_finds_the_twinned_features_the_ratio_test_dropped() {
        let c = [120.0, -40.0];
        let theta = 0.03;
        let (kf, q, pose) = twinned_scene(c, theta);
        let cfg = RelocConfig::default();
        let (pairs, _, _) = matches(&cfg, &q, &kf, &pose);
        // Every twinned feature fails the ratio test over the whole keyframe.
        assert!(pairs.is_empty(), "{} ratio-test matches", pairs.len());
        let truth = super::super::ransac::RigidFit {
            position_m: c,
            theta_rad: theta,
            inliers: Vec::new(),
            rms_m: 0.0,
        };
        // From a fit 1 m and 0.5 deg off, the neighbourhood search finds them all again.
        let near = super::super::ransac::RigidFit {
            position_m: [c[0] + 0.8, c[1] - 0.6],
            theta_rad: theta + 0.01,
            ..truth.clone()
        };
        let (guided, qidx, _) = guided_matches(&cfg, &q, &kf, &pose, &near);
        assert!(guided.len() >= 190, "{} guided matches", guided.len());
        let right = guided
            .iter()
            .zip(&qidx)
            .filter(|&(&(_, m), &qi)| {
                let p = kf.points_m[qi];
                err(m, [f64::from(p[0]), f64::from(p[1])]) < 1e-6
            })
            .count();
        assert!(right >= 190, "{right} of them the true point");
        let fit = fit_rigid(&guided, cfg.inlier_m, 0.1, 300, 1).expect("a fit");
        assert!(err(fit.position_m, c) < 0.05, "{:?}", fit.position_m);
        assert!(fit.inliers.len() >= 190);
        // From a fit on the wrong ground (10 m off), nothing matches.
        let wrong = super::super::ransac::RigidFit {
            position_m: [c[0] + 10.0, c[1]],
            ..truth
        };
        let (far, _, _) = guided_matches(&cfg, &q, &kf, &pose, &wrong);
        assert!(
            far.len() <= 5,
            "{} guided matches on the wrong ground",
            far.len()
        );
        // Off, it is off.
        let off = RelocConfig {
            guided_radius_m: 0.0,
            ..cfg
        };
        assert!(guided_matches(&off, &q, &kf, &pose, &near).0.is_empty());
    }

    #[test]
    fn a_query_compares_only_keyframes_of_its_scale_and_tightens_its_tolerances_low() {
        use crate::vision::camera::CameraModel;
        use crate::vision::config::{FULL_TOLERANCE_HEIGHT_M, MapConfig};
        // The climb out of home: keyframes over home at 3, 5, 8.3, 14 and 23 m (footprints
        // 1.5 x the height), and one at 30 m beside it.
        let mut map = KeyframeMap::new(MapConfig::default());
        let (kf, _, _) = twinned_scene([0.0, 0.0], 0.0);
        for (id, h) in [
            (1, 3.0),
            (2, 5.0),
            (3, 8.3),
            (4, 14.0),
            (5, 23.0),
            (6, 30.0),
        ] {
            let c = if id == 6 { [20.0, 0.0] } else { [0.0, 0.0] };
            map.insert(MapKeyframe {
                id,
                camera_m: c,
                ground_center_m: c,
                footprint_m: (1.5 * h) as f32,
                height_m: h as f32,
                camera_alt_m: h as f32,
                ..kf.clone()
            });
        }
        let cam = CameraModel::new(&CameraConfig::sitl_default()).expect("camera");
        let reloc = Relocalizer::new(
            RelocConfig::default(),
            OrbExtractor::new(500, cam).expect("orb"),
        );
        let prior = Prior {
            estimate_m: [1.0, 0.0],
            since_fix_m: 100.0,
        };
        let ids = |height_m: f64| -> Vec<u32> {
            let mut v: Vec<u32> = reloc
                .candidates(&map, &prior, 1.5 * height_m)
                .iter()
                .map(|k| k.id)
                .collect();
            v.sort_unstable();
            v
        };
        // At the homing height (30 m) the take-off keyframes below 10 m are not compared.
        assert_eq!(ids(30.0), vec![4, 5, 6]);
        // Landing at 4 m: the climb's lowest three; at 1 m only the 3 m one.
        assert_eq!(ids(4.0), vec![1, 2, 3]);
        assert_eq!(ids(1.0), vec![1]);
        // An unknown height does not filter.
        assert_eq!(ids(f64::NAN).len(), 6);
        // Tolerances: as configured from 10 m up, in proportion below, untouched by NaN.
        let cfg = RelocConfig::default();
        assert_eq!(cfg.at_height(45.0), cfg);
        assert_eq!(cfg.at_height(f64::NAN), cfg);
        let low = cfg.at_height(0.25 * FULL_TOLERANCE_HEIGHT_M);
        assert!(
            (low.inlier_m - 0.25 * cfg.inlier_m).abs() < 1e-12,
            "{low:?}"
        );
        assert!((low.guided_radius_m - 0.25 * cfg.guided_radius_m).abs() < 1e-12);
        assert_eq!(low.min_inliers, cfg.min_inliers);
    }

    #[test]
    fn refinement_removes_the_error_of_a_biased_roll_and_height_that_a_2d_fit_keeps() {
        let cam = CameraConfig::sitl_default();
        let truth_att = AttitudeRad {
            roll: -0.2,
            pitch: 0.35,
            yaw: -1.5,
        };
        let c = [10.0, 20.0];
        // As measured on PX4 SIH after the cut: roll 3.5 deg off, height 9 % low, yaw 3 deg.
        let believed = AttitudeRad {
            roll: truth_att.roll + 3.5_f64.to_radians(),
            pitch: truth_att.pitch - 0.5_f64.to_radians(),
            yaw: truth_att.yaw - 3.0_f64.to_radians(),
        };
        let (pairs, obs) = scene(&cam, (truth_att, 33.0, c), (believed, 30.0), 1.0, 7);
        let fit = fit_rigid(&pairs, 1.0, 8.0_f64.to_radians(), 300, 1).expect("2-D fit");
        let rigid_err = err(fit.position_m, c);
        let pose = FramePose {
            t_us: 0,
            attitude: believed,
            height_m: 30.0,
            alt_m: 30.0,
        };
        let r = refine_pose(&cam, &pose, &fit, &obs).expect("refined");
        let refined_err = err(r.position_m, c);
        eprintln!("2-D fit {rigid_err:.2} m off, refined {refined_err:.2} m off: {r:?}");
        assert!(
            rigid_err > 1.5,
            "the 2-D fit was already good: {rigid_err:.2} m"
        );
        assert!(
            refined_err < 0.5 && refined_err < 0.3 * rigid_err,
            "2-D fit {rigid_err:.2} m, refined {refined_err:.2} m ({r:?})"
        );
        assert!((r.height_m - 33.0).abs() < 1.5, "{r:?}");
        assert!(
            (r.correction_rad[0] + 3.5_f64.to_radians()).abs() < 1.0_f64.to_radians(),
            "{r:?}"
        );
    }

    #[test]
    fn a_right_attitude_keeps_the_2d_fit() {
        let cam = CameraConfig::sitl_default();
        let att = AttitudeRad {
            roll: 0.05,
            pitch: -0.1,
            yaw: 0.7,
        };
        let c = [-40.0, 5.0];
        let (pairs, obs) = scene(&cam, (att, 30.0, c), (att, 30.0), 1.0, 11);
        let fit = fit_rigid(&pairs, 1.0, 5.0_f64.to_radians(), 300, 2).expect("2-D fit");
        let pose = FramePose {
            t_us: 0,
            attitude: att,
            height_m: 30.0,
            alt_m: 30.0,
        };
        assert!(err(fit.position_m, c) < 0.3, "{fit:?}");
        // Six parameters would only fit the pixel noise: no significant gain, no refinement.
        let r = refine_pose(&cam, &pose, &fit, &obs);
        assert!(r.is_none(), "{r:?}");
    }

    #[test]
    fn too_few_or_non_finite_observations_keep_the_2d_fit() {
        let cam = CameraConfig::sitl_default();
        let pose = FramePose {
            t_us: 0,
            attitude: AttitudeRad::default(),
            height_m: 30.0,
            alt_m: 30.0,
        };
        let fit = super::super::ransac::RigidFit {
            position_m: [0.0, 0.0],
            theta_rad: 0.0,
            inliers: vec![],
            rms_m: 0.0,
        };
        let o = Observation {
            pixel_px: [f64::NAN, 1.0],
            map_m: [0.0, 0.0],
            above_ground_m: 0.0,
        };
        assert!(refine_pose(&cam, &pose, &fit, &[o; 3]).is_none());
        assert!(refine_pose(&cam, &pose, &fit, &[o; 20]).is_none());
        let nan_height = FramePose {
            height_m: f64::NAN,
            ..pose
        };
        assert!(refine_pose(&cam, &nan_height, &fit, &[o; 20]).is_none());
    }
}
