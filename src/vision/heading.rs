//! Heading and scale calibration of the visual odometry against GPS, learnt while GPS is
//! good and applied during the outage.
//!
//! The odometry turns image motion into the home frame with the autopilot's own yaw
//! (ATTITUDE) and scales it by the height. Both can be off: measured on PX4 SITL (SIH),
//! ATTITUDE's yaw differed from the simulator's true yaw by -12 to +7 degrees from one
//! flight to the next (a compass error, as on real vehicles), so the odometry's track is
//! turned by that angle and a 300 m shortcut misses its aim by up to 60 m, beyond the
//! planner's drift bound. While GPS is good, the odometry's displacements and the GPS
//! displacements over the same frames give the rotation and scale that map one onto the
//! other (a 2-D Procrustes fit of displacement vectors, least squares, forgetting old ones);
//! the outage applies them.

/// A displacement is taken every this much GPS travel, metres.
const STEP_M: f64 = 5.0;
/// Old displacements fade by this factor at each new one (memory of about 50 m). The
/// autopilot's yaw error is not a constant: on PX4 SIH it swung from -1 to -12 deg and back
/// to -3.5 within 25 s of one mapping flight (the EKF re-aligning its yaw after each
/// acceleration), and a 250 m memory (0.98) gave -6.9 deg at a cut where it was -3.5.
const FORGET: f64 = 0.9;
/// The scale fades slower (memory of about 250 m): the height gives the odometry's scale,
/// and what is left of its error is the ground's own (trees, roofs, slopes under the
/// camera), which changes with the ground flown over, not with the autopilot's yaw: over
/// a 50 m memory the fit took the last stretch's local bias for the odometry's (measured
/// in SITL's hard world: 0.88 at a cut after a stretch over trees, and the homing then came
/// up 12 % short over open ground).
const FORGET_SCALE: f64 = 0.98;
/// No correction before this much GPS travel went into the fit, metres.
const MIN_TRAVEL_M: f64 = 40.0;
/// Corrections beyond these are refused (something else is wrong): radians, scale.
const MAX_ROT_RAD: f64 = 0.5;
const SCALE_RANGE: (f64, f64) = (0.8, 1.25);

/// The rotation and scale that turn odometry displacements into GPS ones.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correction {
    /// Counter-clockwise (east towards north) rotation, radians.
    pub rot_rad: f64,
    /// Scale factor.
    pub scale: f64,
}

impl Correction {
    /// No correction.
    pub const IDENTITY: Self = Self {
        rot_rad: 0.0,
        scale: 1.0,
    };

    /// Applies it to an odometry displacement (east, north).
    pub fn apply(&self, d: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.rot_rad.sin_cos();
        [
            self.scale * (c * d[0] - s * d[1]),
            self.scale * (s * d[0] + c * d[1]),
        ]
    }
}

/// Sums of a Procrustes fit of odometry displacements onto GPS ones, fading old ones.
#[derive(Debug, Clone, Copy, Default)]
struct FadingSums {
    dot: f64,
    cross: f64,
    vv: f64,
}

impl FadingSums {
    fn add(&mut self, forget: f64, dv: [f64; 2], dg: [f64; 2]) {
        self.dot = forget * self.dot + (dv[0] * dg[0] + dv[1] * dg[1]);
        self.cross = forget * self.cross + (dv[0] * dg[1] - dv[1] * dg[0]);
        self.vv = forget * self.vv + (dv[0] * dv[0] + dv[1] * dv[1]);
    }
}

/// The running fit.
#[derive(Debug, Clone, Default)]
pub struct HeadingCalibration {
    anchor: Option<([f64; 2], [f64; 2])>,
    /// With the rotation's memory.
    rot: FadingSums,
    /// With the scale's memory.
    scale: FadingSums,
    total_m: f64,
}

impl HeadingCalibration {
    /// One frame with both the odometry position and the GPS position (home frame, m).
    pub fn add(&mut self, vo: [f64; 2], gps: [f64; 2]) {
        if !(vo.iter().chain(&gps).all(|v| v.is_finite())) {
            self.anchor = None;
            return;
        }
        let Some((vo0, gps0)) = self.anchor else {
            self.anchor = Some((vo, gps));
            return;
        };
        let dg = [gps[0] - gps0[0], gps[1] - gps0[1]];
        let len = dg[0].hypot(dg[1]);
        if len < STEP_M {
            return;
        }
        let dv = [vo[0] - vo0[0], vo[1] - vo0[1]];
        self.rot.add(FORGET, dv, dg);
        self.scale.add(FORGET_SCALE, dv, dg);
        self.total_m += len;
        self.anchor = Some((vo, gps));
    }

    /// The odometry lost track (its displacement since the anchor is not to be trusted):
    /// the next displacement starts afresh.
    pub fn break_track(&mut self) {
        self.anchor = None;
    }

    /// GPS travel that went into the fit since the start, metres.
    pub fn travel_m(&self) -> f64 {
        self.total_m
    }

    /// The fitted correction, once enough travel went in and if it is plausible.
    pub fn correction(&self) -> Option<Correction> {
        let (r, k) = (&self.rot, &self.scale);
        if self.total_m < MIN_TRAVEL_M || r.vv <= 0.0 || k.vv <= 0.0 {
            return None;
        }
        let rot_rad = r.cross.atan2(r.dot);
        let scale = k.dot.hypot(k.cross) / k.vv;
        (rot_rad.abs() <= MAX_ROT_RAD && (SCALE_RANGE.0..=SCALE_RANGE.1).contains(&scale))
            .then_some(Correction { rot_rad, scale })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_turned_and_scaled_odometry_is_corrected_onto_the_gps_track() {
        // The odometry reads yaw 9 degrees off and distances 4 % short.
        let bias = Correction {
            rot_rad: -9f64.to_radians(),
            scale: 0.96,
        };
        let mut cal = HeadingCalibration::default();
        assert_eq!(cal.correction(), None);
        // An L-shaped flight: 100 m north, 100 m west, a frame every 0.5 m.
        let mut pts = Vec::new();
        for i in 0..=200 {
            pts.push([0.0, 0.5 * f64::from(i)]);
        }
        for i in 1..=200 {
            pts.push([-0.5 * f64::from(i), 100.0]);
        }
        for (k, g) in pts.iter().enumerate() {
            let noise = 0.05 * ((k as f64) * 1.7).sin();
            let v = bias.apply(*g);
            cal.add([v[0] + noise, v[1] - noise], *g);
        }
        let c = cal.correction().unwrap();
        assert!(
            (c.rot_rad - 9f64.to_radians()).abs() < 0.2f64.to_radians(),
            "{c:?}"
        );
        assert!((c.scale - 1.0 / 0.96).abs() < 0.005, "{c:?}");
        // Applied to the odometry it gives the GPS displacement back.
        let d = c.apply(bias.apply([30.0, -40.0]));
        assert!(
            (d[0] - 30.0).abs() < 0.2 && (d[1] + 40.0).abs() < 0.2,
            "{d:?}"
        );
    }

    #[test]
    fn too_little_travel_or_an_implausible_fit_gives_no_correction() {
        let mut cal = HeadingCalibration::default();
        for i in 0..=6 {
            cal.add([0.0, 5.0 * f64::from(i)], [0.0, 5.0 * f64::from(i)]);
        }
        assert_eq!(cal.correction(), None, "30 m is too little");
        // An odometry running backwards is no calibration, it is a fault.
        let mut cal = HeadingCalibration::default();
        for i in 0..=40 {
            cal.add([0.0, -5.0 * f64::from(i)], [0.0, 5.0 * f64::from(i)]);
        }
        assert_eq!(cal.correction(), None);
        // NaN breaks the track instead of poisoning the sums.
        let mut cal = HeadingCalibration::default();
        for i in 0..=20 {
            let v = if i == 10 {
                f64::NAN
            } else {
                5.0 * f64::from(i)
            };
            cal.add([0.0, v], [0.0, 5.0 * f64::from(i)]);
        }
        let c = cal.correction().unwrap();
        assert!(
            c.rot_rad.abs() < 1e-9 && (c.scale - 1.0).abs() < 1e-9,
            "{c:?}"
        );
    }

    #[test]
    fn a_yaw_error_that_changes_is_followed_within_a_hundred_metres() {
        // As on PX4 SIH: -12 deg along the first 150 m, then -3.5 deg; at a cut 100 m later
        // the fit must be near the -3.5 (within 1.2 deg), not near the flight's mean (with a
        // 0.98 memory it is -6.9).
        let mut cal = HeadingCalibration::default();
        let mut vo = [0.0, 0.0];
        let mut prev = [0.0, 0.0];
        for i in 1..=500 {
            let g = [0.3 * f64::from(i), 0.4 * f64::from(i)]; // 0.5 m a frame
            let err_deg: f64 = if i <= 300 { -12.0 } else { -3.5 };
            // The odometry's track is turned by minus the yaw error (counter-clockwise).
            let d = Correction {
                rot_rad: -err_deg.to_radians(),
                scale: 1.0,
            }
            .apply([g[0] - prev[0], g[1] - prev[1]]);
            vo = [vo[0] + d[0], vo[1] + d[1]];
            prev = g;
            cal.add(vo, g);
        }
        let c = cal.correction().expect("correction");
        assert!(
            (c.rot_rad.to_degrees() - (-3.5)).abs() < 1.2,
            "{} deg",
            c.rot_rad.to_degrees()
        );
        assert!((cal.travel_m() - 250.0).abs() < 5.1, "{}", cal.travel_m());
    }

    #[test]
    fn the_scale_is_not_taken_from_the_last_stretch_alone() {
        // The odometry right for 300 m, then 13 % long over the last 50 m (trees under the
        // camera): the scale stays near 1 (the rotation's 50 m memory alone gives 0.89).
        let mut cal = HeadingCalibration::default();
        let mut vo = [0.0, 0.0];
        for i in 1..=700 {
            let k = if i <= 600 { 1.0 } else { 1.13 };
            vo[1] += 0.5 * k;
            cal.add(vo, [0.0, 0.5 * f64::from(i)]);
        }
        let c = cal.correction().expect("correction");
        assert!(c.scale > 0.95 && c.scale < 1.0, "{c:?}");
    }
}
