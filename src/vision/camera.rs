//! The camera model as OpenCV needs it: K, distortion, and undistortion of pixel lists.

use super::VisionError;
use super::config::CameraConfig;
use opencv::core::{CV_64F, Mat, Point2f, Vector};
use opencv::prelude::*;

/// K and distortion as OpenCV matrices, built once.
#[derive(Debug, Clone)]
pub struct CameraModel {
    /// The configuration it was made from.
    pub cfg: CameraConfig,
    k: Mat,
    dist: Mat,
}

impl CameraModel {
    /// From the configuration.
    pub fn new(cfg: &CameraConfig) -> Result<Self, VisionError> {
        let k = Mat::from_slice_2d(&[
            [cfg.fx_px, 0.0, cfg.cx_px],
            [0.0, cfg.fy_px, cfg.cy_px],
            [0.0, 0.0, 1.0],
        ])?;
        let mut dist = Mat::zeros(1, 5, CV_64F)?.to_mat()?;
        for (i, d) in cfg.distortion.iter().enumerate() {
            *dist.at_2d_mut::<f64>(0, i as i32)? = *d;
        }
        Ok(Self {
            cfg: cfg.clone(),
            k,
            dist,
        })
    }

    /// Undistorted pixel coordinates of distorted ones (identity without distortion).
    pub fn undistort(&self, pts: &Vector<Point2f>) -> Result<Vec<[f64; 2]>, VisionError> {
        if !self.cfg.has_distortion() || pts.is_empty() {
            return Ok(pts
                .iter()
                .map(|p| [f64::from(p.x), f64::from(p.y)])
                .collect());
        }
        let mut out: Vector<Point2f> = Vector::new();
        opencv::calib3d::undistort_points(
            pts,
            &mut out,
            &self.k,
            &self.dist,
            &opencv::core::no_array(),
            &self.k,
        )?;
        Ok(out
            .iter()
            .map(|p| [f64::from(p.x), f64::from(p.y)])
            .collect())
    }

    /// Checks a frame's size against the configuration.
    pub fn check_frame(&self, img: &Mat) -> Result<(), VisionError> {
        let (w, h) = (img.cols(), img.rows());
        if w != self.cfg.width_px as i32 || h != self.cfg.height_px as i32 || img.channels() != 1 {
            return Err(VisionError::Frame {
                reason: format!(
                    "frame {w}x{h}x{} does not match camera.width_px/height_px {}x{} (grey)",
                    img.channels(),
                    self.cfg.width_px,
                    self.cfg.height_px
                ),
            });
        }
        Ok(())
    }
}
