//! Visual odometry for a downward camera at a known height above the ground under it.
//!
//! Corners (Shi-Tomasi) are detected in a *reference* frame and projected onto the ground
//! with that frame's attitude and height; they are then tracked frame to frame with
//! pyramidal Lucas-Kanade, and every tracked corner, projected with the *current* frame's
//! attitude at the reference's depth plus the lens's climb since, says where the camera is relative to the reference camera:
//! `camera - reference camera = ground(ref) - ground(now)`. The rotation is compensated by
//! the attitude, the metric scale comes from the height, and a robust consensus (median, then
//! the mean of points within `inlier_m`; past a metre of motion the lowest cluster of votes
//! over a fitted ground slope, [`ground_consensus`]) rejects bad tracks and points off the
//! ground. Error accumulates only when the
//! reference is replaced (every `max_reference_shift` of the footprint, or when too few
//! points remain), not every frame.
//!
//! Pure apart from OpenCV: images and poses in, estimates out; no clock, no IO.

use super::VisionError;
use super::camera::CameraModel;
use super::config::VoConfig;
use super::geometry::{AttitudeRad, GroundProjector};
use opencv::core::{Mat, Point2f, Size, TermCriteria, TermCriteria_Type, Vector};
use opencv::prelude::*;
use opencv::{imgproc, video};

/// Frames further apart than this are not tracked across, seconds.
pub const MAX_GAP_S: f64 = 0.5;

/// What the autopilot says about a frame's instant (interpolated to its timestamp).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FramePose {
    /// Frame time, microseconds on the autopilot boot clock.
    pub t_us: u64,
    /// Attitude at that time.
    pub attitude: AttitudeRad,
    /// Lens height above the ground, metres (rangefinder, or relative altitude over flat
    /// ground).
    pub height_m: f64,
    /// Lens altitude above home, metres (the autopilot's relative altitude; NaN when
    /// unknown): with the map points' own altitudes, what the relocalization projects a
    /// point off the ground plane with ([`super::keyframes`], "Points off the ground").
    pub alt_m: f64,
}

/// The odometry after one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoStep {
    /// Frame time, microseconds.
    pub t_us: u64,
    /// Camera position (east, north) in the frame the odometry was started in, metres.
    pub position_m: [f64; 2],
    /// Velocity (east, north), m/s, smoothed over a few frames.
    pub vel_m_s: [f64; 2],
    /// Distance flown since [`VisualOdometry::reset`], metres (sum of step lengths).
    pub distance_m: f64,
    /// Points that agreed on this frame's motion.
    pub inliers: usize,
    /// Whether this frame became the new tracking reference.
    pub new_reference: bool,
    /// The frame could not be tracked (too few agreeing points, or a motion faster than
    /// `max_speed_m_s`): the position coasted on the last velocity (the caller should widen
    /// its uncertainty).
    pub lost: bool,
    /// The tracked motion was refused as faster than `max_speed_m_s` (then `lost` too).
    pub implausible: bool,
}

struct Reference {
    /// Camera position of the reference frame, metres.
    position_m: [f64; 2],
    /// Ground offsets (from the reference camera) of the points still tracked.
    ground: Vec<[f64; 2]>,
    /// The same points in the previous frame, pixels (distorted, as tracked).
    pixels: Vector<Point2f>,
    /// Footprint width at the reference, metres.
    footprint_m: f64,
    /// Lens height above the ground under it at the reference, metres: the depth of the
    /// ground plane the reference's points were projected on.
    height_m: f64,
    /// Lens altitude above home at the reference, metres (NaN when unknown).
    alt_m: f64,
}

/// The odometry state.
pub struct VisualOdometry {
    cfg: VoConfig,
    cam: CameraModel,
    reference: Option<Reference>,
    /// The previous frame's image pyramid with its derivatives
    /// (`build_optical_flow_pyramid`), built once per frame: the next frame is tracked from
    /// it without rebuilding it.
    prev_pyramid: Vector<Mat>,
    position_m: [f64; 2],
    vel_m_s: [f64; 2],
    last_t_us: Option<u64>,
    distance_m: f64,
    /// Gradient (east, north) of the ground under the tracked points, the last
    /// [`ground_consensus`] fitted: a property of the terrain, carried from frame to frame.
    ground_slope: [f64; 2],
}

impl std::fmt::Debug for VisualOdometry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VisualOdometry")
            .field("position_m", &self.position_m)
            .field("distance_m", &self.distance_m)
            .finish()
    }
}

/// Undistorts points tracked in the tracking image, reduced `downscale` times: pixel `x` of
/// an image reduced `d` times by `pyr_down` is pixel `d x` of the frame.
fn undistort_tracked(
    cam: &CameraModel,
    downscale: u32,
    pts: &Vector<Point2f>,
) -> Result<Vec<[f64; 2]>, VisionError> {
    if downscale <= 1 {
        return cam.undistort(pts);
    }
    let d = downscale as f32;
    let full: Vector<Point2f> = pts.iter().map(|p| Point2f::new(p.x * d, p.y * d)).collect();
    cam.undistort(&full)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// What the tracked points agreed on in [`ground_consensus`].
#[derive(Debug, Clone, PartialEq)]
pub struct Consensus {
    /// Camera displacement (east, north) from the reference, metres.
    pub displacement_m: [f64; 2],
    /// The votes taken as ground points (indices into the votes).
    pub inliers: Vec<usize>,
    /// Ground gradient (east, north) fitted or carried.
    pub slope: [f64; 2],
}

/// Below this displacement from the reference, metres, the spread of the votes by the
/// points' depths is within the tracking noise: a plain consensus.
const PARALLAX_MIN_SHIFT_M: f64 = 1.0;
/// Steepest ground gradient fitted (27 deg).
const MAX_GROUND_SLOPE: f64 = 0.5;
/// Share of the votes the ground must hold at least (and 8 of them).
const MIN_GROUND_SHARE: f64 = 0.2;

fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// The camera's displacement from the votes of points that are not all on the ground plane
/// under the lens.
///
/// A point at depth `D` below the reference lens, tracked while the camera moved by `d`,
/// votes `k d` when projected on the plane at the reference's depth `H` (the height above
/// the ground under the lens): `k = H / D`. A roof or a tree crown is nearer (`k > 1`: it
/// votes for a longer motion), and so is rising ground; falling ground is further. Over a
/// plane of gradient `a` under the lens, `k = 1 + a . u` for the point seen along the ray
/// `u` (its ground offset per metre of depth), and `k = 1` below the lens, where the
/// rangefinder measured `H`. So: every vote is divided by the plane's `k`; along the
/// motion's direction the ground is then the **lowest** cluster that holds a fifth of the
/// votes (what stands on the ground only lengthens votes); the plane's gradient is refitted
/// on that cluster (least squares of the votes' lengths on `1, u`), and the cluster is
/// taken again with it. The displacement is the mean of the cluster's corrected votes.
///
/// `rays` are the votes' `u` (from the reference), `slope` the gradient to start from,
/// `inlier_m` the tracking noise the votes agree within. `None` below 8 votes.
pub fn ground_consensus(
    votes: &[[f64; 2]],
    rays: &[[f64; 2]],
    slope: [f64; 2],
    inlier_m: f64,
) -> Option<Consensus> {
    if votes.len() < 8 || rays.len() != votes.len() {
        return None;
    }
    let corrected = |a: [f64; 2]| -> Vec<Option<[f64; 2]>> {
        votes
            .iter()
            .zip(rays)
            .map(|(v, u)| {
                let k = 1.0 + dot(a, *u);
                (k > 0.3).then(|| [v[0] / k, v[1] / k])
            })
            .collect()
    };
    let median_of = |c: &[Option<[f64; 2]>]| -> Option<[f64; 2]> {
        let mut xs: Vec<f64> = c.iter().flatten().map(|v| v[0]).collect();
        let mut ys: Vec<f64> = c.iter().flatten().map(|v| v[1]).collect();
        (xs.len() >= 8).then(|| [median(&mut xs), median(&mut ys)])
    };
    let mean_of = |c: &[Option<[f64; 2]>], ids: &[usize]| -> [f64; 2] {
        let mut sum = [0.0; 2];
        for &i in ids {
            if let Some(v) = c[i] {
                sum[0] += v[0];
                sum[1] += v[1];
            }
        }
        let n = ids.len().max(1) as f64;
        [sum[0] / n, sum[1] / n]
    };
    let c = corrected(slope);
    let d0 = median_of(&c)?;
    let shift0 = d0[0].hypot(d0[1]);
    if !shift0.is_finite() || shift0 < PARALLAX_MIN_SHIFT_M {
        // The votes are all within the noise of each other: the median and its neighbours.
        let ids: Vec<usize> = (0..c.len())
            .filter(|&i| c[i].is_some_and(|v| (v[0] - d0[0]).hypot(v[1] - d0[1]) <= inlier_m))
            .collect();
        return Some(Consensus {
            displacement_m: mean_of(&c, &ids),
            inliers: ids,
            slope,
        });
    }
    let dir = [d0[0] / shift0, d0[1] / shift0];
    let tol_m = inlier_m + 0.01 * shift0;
    let need = 8usize.max((MIN_GROUND_SHARE * votes.len() as f64).ceil() as usize);
    let ground = |c: &[Option<[f64; 2]>]| -> Option<Vec<usize>> {
        // Across the motion every point agrees whatever its depth: the gate.
        let across: Vec<(usize, f64, f64)> = c
            .iter()
            .enumerate()
            .filter_map(|(i, v)| v.map(|v| (i, dot(v, dir), v[1] * dir[0] - v[0] * dir[1])))
            .collect();
        let mut es: Vec<f64> = across.iter().map(|a| a.2).collect();
        let e_med = median(&mut es);
        let mut along: Vec<(usize, f64)> = across
            .iter()
            .filter(|a| (a.2 - e_med).abs() <= tol_m)
            .map(|a| (a.0, a.1))
            .collect();
        along.sort_by(|a, b| a.1.total_cmp(&b.1));
        // The lowest window of 2 tol holding `need` votes...
        let mut end = 0;
        let mut start = None;
        for j in 0..along.len() {
            while end < along.len() && along[end].1 <= along[j].1 + 2.0 * tol_m {
                end += 1;
            }
            if end - j >= need {
                start = Some(j);
                break;
            }
        }
        let j = start?;
        // ... centred on its own mean (a low stray at its edge does not cut the cluster).
        let mut centre = along[j..end].iter().map(|a| a.1).sum::<f64>() / (end - j) as f64;
        let mut ids: Vec<usize> = Vec::new();
        for _ in 0..2 {
            ids = along
                .iter()
                .filter(|a| (a.1 - centre).abs() <= tol_m)
                .map(|a| a.0)
                .collect();
            if ids.is_empty() {
                return None;
            }
            centre = ids
                .iter()
                .filter_map(|&i| c[i].map(|v| dot(v, dir)))
                .sum::<f64>()
                / ids.len() as f64;
        }
        (ids.len() >= need).then_some(ids)
    };
    let first = ground(&c)?;
    // The plane's gradient on the ground votes: |v| = m + m a . u (least squares, a mild
    // prior towards level ground when the points cover little of the image).
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = nalgebra::Vector3::<f64>::zeros();
    for &i in &first {
        let x = nalgebra::Vector3::new(1.0, rays[i][0], rays[i][1]);
        ata += x * x.transpose();
        atb += x * dot(votes[i], dir);
    }
    let prior = first.len() as f64 * (0.2 / (0.3 * shift0)).powi(2);
    ata[(1, 1)] += prior;
    ata[(2, 2)] += prior;
    let mut fitted = slope;
    if let Some(sol) = ata.try_inverse().map(|inv| inv * atb)
        && sol[0] > 0.5 * shift0
    {
        let a = [sol[1] / sol[0], sol[2] / sol[0]];
        let n = a[0].hypot(a[1]);
        if n.is_finite() {
            let k = if n > MAX_GROUND_SLOPE {
                MAX_GROUND_SLOPE / n
            } else {
                1.0
            };
            fitted = [a[0] * k, a[1] * k];
        }
    }
    let c = corrected(fitted);
    let ids = ground(&c)?;
    Some(Consensus {
        displacement_m: mean_of(&c, &ids),
        inliers: ids,
        slope: fitted,
    })
}

impl VisualOdometry {
    /// Starts at `position_m` (east, north) with the next frame as the first reference.
    pub fn new(cfg: VoConfig, cam: CameraModel, position_m: [f64; 2]) -> Self {
        Self {
            cfg,
            cam,
            reference: None,
            prev_pyramid: Vector::new(),
            position_m,
            vel_m_s: [0.0; 2],
            last_t_us: None,
            distance_m: 0.0,
            ground_slope: [0.0; 2],
        }
    }

    /// Moves the estimate to `position_m` (a relocalization fix) and starts a new reference
    /// with the next frame; the distance counter restarts.
    pub fn reset(&mut self, position_m: [f64; 2]) {
        self.position_m = position_m;
        self.reference = None;
        self.distance_m = 0.0;
    }

    /// The current position estimate.
    pub fn position_m(&self) -> [f64; 2] {
        self.position_m
    }

    /// Starts a new reference on `image` without moving: the step of a first frame, or
    /// (`lost`) of the frame after a gap.
    fn restart(
        &mut self,
        image: &Mat,
        pyramid: Vector<Mat>,
        proj: &GroundProjector,
        pose: &FramePose,
        lost: bool,
    ) -> Result<VoStep, VisionError> {
        let t_us = pose.t_us;
        let n = self.start_reference(image, proj, pose)?;
        self.prev_pyramid = pyramid;
        Ok(VoStep {
            t_us,
            position_m: self.position_m,
            vel_m_s: self.vel_m_s,
            distance_m: self.distance_m,
            inliers: n,
            new_reference: true,
            lost,
            implausible: false,
        })
    }

    fn start_reference(
        &mut self,
        image: &Mat,
        proj: &GroundProjector,
        pose: &FramePose,
    ) -> Result<usize, VisionError> {
        let mut corners: Vector<Point2f> = Vector::new();
        imgproc::good_features_to_track(
            image,
            &mut corners,
            self.cfg.max_corners,
            0.01,
            self.cfg.min_corner_distance_px / f64::from(self.cfg.downscale),
            &opencv::core::no_array(),
            3,
            false,
            0.04,
        )?;
        let und = undistort_tracked(&self.cam, self.cfg.downscale, &corners)?;
        let mut ground = Vec::with_capacity(und.len());
        let mut pixels = Vector::new();
        for (p, u) in corners.iter().zip(und) {
            if let Some(g) = proj.ground_offset(u[0], u[1]) {
                ground.push(g);
                pixels.push(p);
            }
        }
        let n = ground.len();
        self.reference = Some(Reference {
            position_m: self.position_m,
            ground,
            pixels,
            footprint_m: proj
                .footprint_width_m(self.cam.cfg.width_px)
                .min(proj.footprint_width_m(self.cam.cfg.height_px)),
            height_m: pose.height_m,
            alt_m: pose.alt_m,
        });
        Ok(n)
    }

    /// Processes one grey frame (the configured size) with its pose.
    pub fn process(&mut self, image: &Mat, pose: &FramePose) -> Result<VoStep, VisionError> {
        self.cam.check_frame(image)?;
        if !(pose.height_m.is_finite() && pose.height_m > 0.5) {
            return Err(VisionError::Frame {
                reason: format!("height_m = {}: need > 0.5 m above ground", pose.height_m),
            });
        }
        let proj = GroundProjector::new(&self.cam.cfg, pose.attitude, pose.height_m);
        let dt_s = self
            .last_t_us
            .map(|t| pose.t_us.saturating_sub(t) as f64 * 1e-6)
            .unwrap_or(0.0);
        self.last_t_us = Some(pose.t_us);
        let gap = dt_s > MAX_GAP_S;
        if gap {
            // A gap (dropped stream, replay jump): the previous image says nothing about
            // this one. Restart tracking here without inventing motion.
            self.reference = None;
            self.vel_m_s = [0.0; 2];
        }
        // One pyramid per frame, with the derivatives it needs when it becomes the previous
        // frame: calc_optical_flow_pyr_lk on plain images would build both pyramids and the
        // previous one's derivatives again on every call.
        let mut small = Mat::default();
        let image = if self.cfg.downscale > 1 {
            let mut src = image;
            let mut tmp = Mat::default();
            let mut d = 1;
            while d < self.cfg.downscale {
                imgproc::pyr_down(
                    src,
                    &mut tmp,
                    Size::new((src.cols() + 1) / 2, (src.rows() + 1) / 2),
                    opencv::core::BORDER_DEFAULT,
                )?;
                std::mem::swap(&mut small, &mut tmp);
                src = &small;
                d *= 2;
            }
            &small
        } else {
            image
        };
        let window = Size::new(self.cfg.klt_window_px, self.cfg.klt_window_px);
        let mut pyramid: Vector<Mat> = Vector::new();
        let levels = video::build_optical_flow_pyramid(
            image,
            &mut pyramid,
            window,
            self.cfg.klt_levels,
            true,
            opencv::core::BORDER_REFLECT_101,
            opencv::core::BORDER_CONSTANT,
            false,
        )?;
        let Some(reference) = self.reference.as_mut() else {
            return self.restart(image, pyramid, &proj, pose, gap);
        };
        let mut next: Vector<Point2f> = Vector::new();
        let mut status: Vector<u8> = Vector::new();
        let mut err: Vector<f32> = Vector::new();
        if !reference.pixels.is_empty() {
            video::calc_optical_flow_pyr_lk(
                &self.prev_pyramid,
                &pyramid,
                &reference.pixels,
                &mut next,
                &mut status,
                &mut err,
                window,
                levels,
                TermCriteria::new(
                    TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
                    self.cfg.klt_iterations,
                    self.cfg.klt_epsilon_px,
                )?,
                0,
                1e-4,
            )?;
        }
        let (w, h) = (image.cols() as f32, image.rows() as f32);
        let mut kept_px: Vector<Point2f> = Vector::new();
        let mut kept_ref = Vec::new();
        for i in 0..next.len() {
            let p = next.get(i)?;
            if status.get(i)? == 1 && p.x >= 0.0 && p.y >= 0.0 && p.x < w && p.y < h {
                kept_px.push(p);
                kept_ref.push(reference.ground[i]);
            }
        }
        let und = undistort_tracked(&self.cam, self.cfg.downscale, &kept_px)?;
        // The tracked points are where they were: their depth below the lens changed by the
        // lens's own climb since the reference (the altitude above home), not by the change
        // of the height above the ground under the lens (the rangefinder's, which over a
        // slope follows the terrain under the vehicle, not under the points).
        let climb_m = pose.alt_m - reference.alt_m;
        let depth_now_m = reference.height_m + climb_m;
        let now = if climb_m.is_finite() && depth_now_m > 0.5 {
            GroundProjector::new(&self.cam.cfg, pose.attitude, depth_now_m)
        } else {
            proj
        };
        // Camera displacement from the reference, one vote per tracked point.
        let mut votes = Vec::with_capacity(und.len());
        let mut rays = Vec::with_capacity(und.len());
        let mut idx = Vec::with_capacity(und.len());
        for (i, u) in und.iter().enumerate() {
            if let Some(g) = now.ground_offset(u[0], u[1]) {
                votes.push([kept_ref[i][0] - g[0], kept_ref[i][1] - g[1]]);
                rays.push([
                    kept_ref[i][0] / reference.height_m,
                    kept_ref[i][1] / reference.height_m,
                ]);
                idx.push(i);
            }
        }
        let mut inliers = 0;
        let mut moved = None;
        if let Some(c) = ground_consensus(&votes, &rays, self.ground_slope, self.cfg.inlier_m) {
            if c.inliers.len() >= 8 {
                inliers = c.inliers.len();
                moved = Some(c.displacement_m);
                self.ground_slope = c.slope;
                let mut good_px = Vector::new();
                let mut good_ref = Vec::with_capacity(inliers);
                for &k in &c.inliers {
                    good_px.push(kept_px.get(idx[k])?);
                    good_ref.push(kept_ref[idx[k]]);
                }
                reference.pixels = good_px;
                reference.ground = good_ref;
            }
        }
        // A motion no vehicle flies between two frames (all tracks agreeing on a wrong shift
        // over repetitive ground, or an attitude off its frame in a hard turn) is not taken.
        let mut implausible = false;
        if let Some(d) = moved {
            let step_m = (reference.position_m[0] + d[0] - self.position_m[0])
                .hypot(reference.position_m[1] + d[1] - self.position_m[1]);
            if step_m > self.cfg.max_speed_m_s * dt_s + self.cfg.inlier_m {
                implausible = true;
                moved = None;
            }
        }
        let mut lost = false;
        let mut new_reference = false;
        match moved {
            Some(d) => {
                let p = [
                    reference.position_m[0] + d[0],
                    reference.position_m[1] + d[1],
                ];
                let step = [p[0] - self.position_m[0], p[1] - self.position_m[1]];
                self.distance_m += step[0].hypot(step[1]);
                if dt_s > 0.0 {
                    let k = 0.3;
                    for (v, s) in self.vel_m_s.iter_mut().zip(step) {
                        *v = (1.0 - k) * *v + k * s / dt_s;
                    }
                }
                self.position_m = p;
                let shift = d[0].hypot(d[1]);
                if inliers < self.cfg.min_tracked
                    || shift > self.cfg.max_reference_shift * reference.footprint_m
                {
                    new_reference = true;
                }
            }
            None => {
                // Coast on the last velocity rather than stopping dead.
                lost = true;
                new_reference = true;
                let step = [self.vel_m_s[0] * dt_s, self.vel_m_s[1] * dt_s];
                self.position_m = [self.position_m[0] + step[0], self.position_m[1] + step[1]];
                self.distance_m += step[0].hypot(step[1]);
            }
        }
        if new_reference {
            self.start_reference(image, &proj, pose)?;
        }
        self.prev_pyramid = pyramid;
        Ok(VoStep {
            t_us: pose.t_us,
            position_m: self.position_m,
            vel_m_s: self.vel_m_s,
            distance_m: self.distance_m,
            inliers,
            new_reference,
            lost,
            implausible,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic noise in [-1, 1] (splitmix64).
    fn noise(i: usize) -> f64 {
        let mut z = (i as u64).wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ((z >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }

    /// Votes of points seen along `rays`, the camera moved by `d`: a point at depth
    /// `H / k` below the reference lens votes `k d`.
    fn votes_of(d: [f64; 2], ks: &[f64], noise_m: f64) -> Vec<[f64; 2]> {
        ks.iter()
            .enumerate()
            .map(|(i, k)| {
                [
                    k * d[0] + noise_m * noise(2 * i),
                    k * d[1] + noise_m * noise(2 * i + 1),
                ]
            })
            .collect()
    }

    fn rays(n: usize) -> Vec<[f64; 2]> {
        (0..n)
            .map(|i| [0.4 * noise(1000 + i), 0.4 * noise(2000 + i)])
            .collect()
    }

    #[test]
    fn ground_on_a_slope_is_found_under_a_majority_of_tree_crowns() {
        let d = [20.0, 5.0];
        let slope = [0.12, -0.06];
        let u = rays(60);
        // 24 ground points on the slope, 36 crowns 8-20 % nearer than the ground below them.
        let ks: Vec<f64> = u
            .iter()
            .enumerate()
            .map(|(i, u)| {
                let ground = 1.0 + dot(slope, *u);
                if i % 5 < 2 {
                    ground
                } else {
                    ground * (1.08 + 0.12 * noise(3000 + i).abs())
                }
            })
            .collect();
        let v = votes_of(d, &ks, 0.05);
        let c = ground_consensus(&v, &u, [0.0; 2], 0.5).expect("a consensus");
        let err = (c.displacement_m[0] - d[0]).hypot(c.displacement_m[1] - d[1]);
        assert!(
            err < 0.3,
            "displacement {:?}, error {err:.2} m",
            c.displacement_m
        );
        assert!(
            (c.slope[0] - slope[0]).abs() < 0.03 && (c.slope[1] - slope[1]).abs() < 0.03,
            "slope {:?}",
            c.slope
        );
        assert!(
            c.inliers.iter().all(|i| i % 5 < 2),
            "a crown taken as ground"
        );
        // What the median of the votes would have said: the crowns' longer motion.
        let mut xs: Vec<f64> = v.iter().map(|p| p[0]).collect();
        assert!(median(&mut xs) - d[0] > 2.0);
    }

    #[test]
    fn level_ground_gives_the_mean_of_all_votes_and_small_shifts_the_plain_consensus() {
        let u = rays(30);
        let ks = vec![1.0; 30];
        let v = votes_of([-12.0, 30.0], &ks, 0.05);
        let c = ground_consensus(&v, &u, [0.0; 2], 0.5).expect("a consensus");
        assert_eq!(c.inliers.len(), 30);
        assert!(
            (c.displacement_m[0] + 12.0).abs() < 0.05 && (c.displacement_m[1] - 30.0).abs() < 0.05
        );
        assert!(
            c.slope[0].abs() < 0.01 && c.slope[1].abs() < 0.01,
            "{:?}",
            c.slope
        );
        // Under a metre from the reference: the median and its neighbours, slope kept.
        let v = votes_of([0.3, -0.2], &ks, 0.05);
        let c = ground_consensus(&v, &u, [0.05, 0.0], 0.5).expect("a consensus");
        assert_eq!(c.slope, [0.05, 0.0]);
        assert!((c.displacement_m[0] - 0.3).abs() < 0.1);
        assert!(ground_consensus(&v[..7], &u[..7], [0.0; 2], 0.5).is_none());
    }
}
