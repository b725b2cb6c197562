//! Visual odometry for a downward camera over flat ground at a known height.
//!
//! Corners (Shi-Tomasi) are detected in a *reference* frame and projected onto the ground
//! with that frame's attitude and height; they are then tracked frame to frame with
//! pyramidal Lucas-Kanade, and every tracked corner, projected with the *current* frame's
//! attitude and height, says where the camera is relative to the reference camera:
//! `camera - reference camera = ground(ref) - ground(now)`. The rotation is compensated by
//! the attitude, the metric scale comes from the height, and a robust consensus (median, then
//! the mean of points within `inlier_m`) rejects bad tracks. Error accumulates only when the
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
        t_us: u64,
        lost: bool,
    ) -> Result<VoStep, VisionError> {
        let n = self.start_reference(image, proj)?;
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
            return self.restart(image, pyramid, &proj, pose.t_us, gap);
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
        // Camera displacement from the reference, one vote per tracked point.
        let mut votes = Vec::with_capacity(und.len());
        let mut idx = Vec::with_capacity(und.len());
        for (i, u) in und.iter().enumerate() {
            if let Some(g) = proj.ground_offset(u[0], u[1]) {
                votes.push([kept_ref[i][0] - g[0], kept_ref[i][1] - g[1]]);
                idx.push(i);
            }
        }
        let mut inliers = 0;
        let mut moved = None;
        if votes.len() >= 8 {
            let mut xs: Vec<f64> = votes.iter().map(|v| v[0]).collect();
            let mut ys: Vec<f64> = votes.iter().map(|v| v[1]).collect();
            let m = [median(&mut xs), median(&mut ys)];
            let (mut sx, mut sy) = (0.0, 0.0);
            let mut good_px = Vector::new();
            let mut good_ref = Vec::new();
            for (k, v) in votes.iter().enumerate() {
                if (v[0] - m[0]).hypot(v[1] - m[1]) <= self.cfg.inlier_m {
                    sx += v[0];
                    sy += v[1];
                    inliers += 1;
                    good_px.push(kept_px.get(idx[k])?);
                    good_ref.push(kept_ref[idx[k]]);
                }
            }
            if inliers >= 8 {
                let n = inliers as f64;
                moved = Some([sx / n, sy / n]);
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
            self.start_reference(image, &proj)?;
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
