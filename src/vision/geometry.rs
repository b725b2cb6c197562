//! Downward-camera geometry on flat ground: pixel -> line of sight in ENU -> ground point.
//!
//! Conventions (those of the SITL renderer, `sitl/README-camera.md`):
//! * attitude: MAVLink Euler angles of the body FRD w.r.t. local NED, intrinsic Z-Y-X,
//!   `R_ned_body = Rz(yaw) Ry(pitch) Rx(roll)`, yaw 0 = north, clockwise;
//! * camera optical frame as in OpenCV (x = columns, y = rows, z = optical axis); the nadir
//!   mount has image top = nose, image right = right wing;
//! * ground offsets are ENU metres from the point straight below the lens.

use super::config::CameraConfig;
use nalgebra::{Matrix3, Vector3};

/// Attitude of the body, radians (MAVLink ATTITUDE).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AttitudeRad {
    /// Roll, positive right wing down.
    pub roll: f64,
    /// Pitch, positive nose up.
    pub pitch: f64,
    /// Yaw, 0 = north, positive clockwise.
    pub yaw: f64,
}

fn rot_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Body FRD -> local NED.
pub fn rot_ned_body(a: AttitudeRad) -> Matrix3<f64> {
    rot_z(a.yaw) * rot_y(a.pitch) * rot_x(a.roll)
}

/// Camera -> body for a mount given as FRD Euler angles relative to the nadir mount.
pub fn rot_body_cam(mount_rpy_deg: [f64; 3]) -> Matrix3<f64> {
    let nadir = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    rot_ned_body(AttitudeRad {
        roll: mount_rpy_deg[0].to_radians(),
        pitch: mount_rpy_deg[1].to_radians(),
        yaw: mount_rpy_deg[2].to_radians(),
    }) * nadir
}

/// NED -> ENU (a fixed permutation).
fn rot_enu_ned() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}

/// The camera of one frame: intrinsics and its rotation into ENU.
#[derive(Debug, Clone, Copy)]
pub struct GroundProjector {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    /// Camera -> ENU.
    r_enu_cam: Matrix3<f64>,
    /// Lens height above the ground, metres (> 0).
    height_m: f64,
}

impl GroundProjector {
    /// For a frame taken at `attitude` and `height_m` above flat ground.
    pub fn new(cam: &CameraConfig, attitude: AttitudeRad, height_m: f64) -> Self {
        Self {
            fx: cam.fx_px,
            fy: cam.fy_px,
            cx: cam.cx_px,
            cy: cam.cy_px,
            r_enu_cam: rot_enu_ned() * rot_ned_body(attitude) * rot_body_cam(cam.mount_rpy_deg),
            height_m,
        }
    }

    /// Ground offset (east, north) in metres from the point below the lens, for an
    /// **undistorted** pixel; `None` if its line of sight misses the ground (or is longer
    /// than 20 heights: too oblique to be useful).
    pub fn ground_offset(&self, u: f64, v: f64) -> Option<[f64; 2]> {
        let ray =
            self.r_enu_cam * Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0);
        // Written so that a NaN anywhere (pixel, attitude, height) gives `None`, never
        // `Some(NaN)`: `!(a <= b)` holds for NaN where `a > b` does not.
        if ray.z.is_nan() || ray.z > -0.05 * ray.norm() {
            return None;
        }
        let s = self.height_m / -ray.z;
        let g = [s * ray.x, s * ray.y];
        (g[0].is_finite() && g[1].is_finite()).then_some(g)
    }

    /// The pixel (undistorted) that sees the ground offset (east, north); `None` behind.
    pub fn pixel_of(&self, offset: [f64; 2]) -> Option<[f64; 2]> {
        let d = self.r_enu_cam.transpose() * Vector3::new(offset[0], offset[1], -self.height_m);
        let px = [self.cx + self.fx * d.x / d.z, self.cy + self.fy * d.y / d.z];
        (d.z > 1e-9 && px[0].is_finite() && px[1].is_finite()).then_some(px)
    }

    /// The pixel (undistorted) that sees the point at horizontal offset (east, north) and
    /// `drop_m` below the lens; `None` behind. `pixel_of` is this at the lens height.
    pub fn pixel_of_point(&self, offset: [f64; 2], drop_m: f64) -> Option<[f64; 2]> {
        let d = self.r_enu_cam.transpose() * Vector3::new(offset[0], offset[1], -drop_m);
        let px = [self.cx + self.fx * d.x / d.z, self.cy + self.fy * d.y / d.z];
        (d.z > 1e-9 && px[0].is_finite() && px[1].is_finite()).then_some(px)
    }

    /// The ground offset of the principal point (where the optical axis meets the ground).
    pub fn center_offset(&self) -> Option<[f64; 2]> {
        self.ground_offset(self.cx, self.cy)
    }

    /// Approximate footprint width on the ground, metres (image width x ground sample
    /// distance at the principal point).
    pub fn footprint_width_m(&self, width_px: u32) -> f64 {
        f64::from(width_px) * self.height_m / self.fx
    }

    /// Ground sample distance at the principal point, metres per pixel.
    pub fn gsd_m(&self) -> f64 {
        self.height_m / self.fx
    }
}

pub use crate::planner::geom::wrap_pi;

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: [f64; 2], b: [f64; 2], tol: f64) -> bool {
        (a[0] - b[0]).abs() < tol && (a[1] - b[1]).abs() < tol
    }

    #[test]
    fn level_yaw_zero_is_north_up_east_right() {
        let cam = CameraConfig::sitl_default();
        let p = GroundProjector::new(&cam, AttitudeRad::default(), 50.0);
        assert!(close(p.center_offset().unwrap(), [0.0, 0.0], 1e-9));
        // 32 px right of the centre at f = 320 px and 50 m: 5 m east.
        assert!(close(
            p.ground_offset(319.5 + 32.0, 239.5).unwrap(),
            [5.0, 0.0],
            1e-9
        ));
        // 32 px up: 5 m north.
        assert!(close(
            p.ground_offset(319.5, 239.5 - 32.0).unwrap(),
            [0.0, 5.0],
            1e-9
        ));
    }

    #[test]
    fn yaw_east_puts_east_at_the_image_top_and_pitch_up_looks_ahead() {
        let cam = CameraConfig::sitl_default();
        let yaw = AttitudeRad {
            yaw: std::f64::consts::FRAC_PI_2,
            ..Default::default()
        };
        let p = GroundProjector::new(&cam, yaw, 50.0);
        assert!(close(
            p.ground_offset(319.5, 239.5 - 32.0).unwrap(),
            [5.0, 0.0],
            1e-9
        ));
        let up = AttitudeRad {
            pitch: 0.1,
            ..Default::default()
        };
        let c = GroundProjector::new(&cam, up, 50.0)
            .center_offset()
            .unwrap();
        assert!(close(c, [0.0, 50.0 * 0.1f64.tan()], 1e-9), "{c:?}");
        // Rolling right, the camera looks left (west).
        let right = AttitudeRad {
            roll: 0.1,
            ..Default::default()
        };
        let c = GroundProjector::new(&cam, right, 50.0)
            .center_offset()
            .unwrap();
        assert!(c[0] < -4.9 && c[1].abs() < 1e-9, "{c:?}");
    }

    #[test]
    fn a_nan_anywhere_gives_no_ground_point() {
        let cam = CameraConfig::sitl_default();
        let level = AttitudeRad::default();
        let p = GroundProjector::new(&cam, level, 50.0);
        assert_eq!(p.ground_offset(f64::NAN, 10.0), None);
        assert_eq!(p.ground_offset(10.0, f64::INFINITY), None);
        assert_eq!(p.pixel_of([f64::NAN, 0.0]), None);
        let nan_att = AttitudeRad {
            roll: f64::NAN,
            ..Default::default()
        };
        assert_eq!(
            GroundProjector::new(&cam, nan_att, 50.0).center_offset(),
            None
        );
        assert_eq!(
            GroundProjector::new(&cam, level, f64::NAN).center_offset(),
            None
        );
        assert_eq!(
            GroundProjector::new(&cam, level, f64::INFINITY).center_offset(),
            None
        );
    }

    proptest! {
        #[test]
        fn pixel_and_ground_round_trip(
            roll in -0.3f64..0.3, pitch in -0.3f64..0.3, yaw in -3.2f64..3.2,
            h in 5.0f64..150.0, u in 0.0f64..640.0, v in 0.0f64..480.0,
        ) {
            let cam = CameraConfig::sitl_default();
            let p = GroundProjector::new(&cam, AttitudeRad { roll, pitch, yaw }, h);
            if let Some(g) = p.ground_offset(u, v) {
                let px = p.pixel_of(g).unwrap();
                prop_assert!(close(px, [u, v], 1e-6), "{:?} vs {:?}", px, (u, v));
            }
        }
    }
}
