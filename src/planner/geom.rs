//! Planar geometry in the local metric frame: points, unit directions, and the exact
//! orientation predicate every safety decision goes through.

use serde::{Deserialize, Serialize};
use std::ops::{Add, Mul, Sub};

/// A point (or displacement) in the local horizontal ENU frame, in metres:
/// `x` east, `y` north, origin at the mission's anchor (home).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct EnuM {
    /// East, metres.
    pub x: f64,
    /// North, metres.
    pub y: f64,
}

impl EnuM {
    /// A point from east and north metres.
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }

    /// Dot product of two displacements, m².
    pub fn dot(self, o: Self) -> f64 {
        self.x * o.x + self.y * o.y
    }

    /// z component of the cross product `self × o`, m² (positive: `o` is counter-clockwise).
    pub fn cross(self, o: Self) -> f64 {
        self.x * o.y - self.y * o.x
    }

    /// Euclidean norm, metres.
    pub fn norm(self) -> f64 {
        self.x.hypot(self.y)
    }

    /// Squared Euclidean norm, m².
    pub fn norm2(self) -> f64 {
        self.dot(self)
    }

    /// Distance to another point, metres (eq. 5 of the paper).
    pub fn dist(self, o: Self) -> f64 {
        (self - o).norm()
    }

    /// Both coordinates finite.
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite()
    }

    /// Largest absolute coordinate, metres.
    pub fn max_abs(self) -> f64 {
        self.x.abs().max(self.y.abs())
    }

    /// The unit direction towards this displacement, or `None` for the zero vector.
    pub fn direction(self) -> Option<UnitDir> {
        let n = self.norm();
        (n > 0.0 && n.is_finite()).then(|| UnitDir {
            x: self.x / n,
            y: self.y / n,
        })
    }

    fn coord(self) -> robust::Coord<f64> {
        robust::Coord {
            x: self.x,
            y: self.y,
        }
    }
}

impl Add for EnuM {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y)
    }
}

impl Sub for EnuM {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y)
    }
}

impl Mul<f64> for EnuM {
    type Output = Self;
    fn mul(self, k: f64) -> Self {
        Self::new(self.x * k, self.y * k)
    }
}

/// A unit direction in the local ENU frame (`x` east, `y` north), norm 1 up to rounding.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct UnitDir {
    /// East component.
    pub x: f64,
    /// North component.
    pub y: f64,
}

impl UnitDir {
    /// Rotated counter-clockwise (to the left, seen from above) by `angle_rad`.
    pub fn rotated(self, angle_rad: f64) -> Self {
        let (s, c) = angle_rad.sin_cos();
        Self {
            x: c * self.x - s * self.y,
            y: s * self.x + c * self.y,
        }
    }

    /// As a displacement of `len_m` metres.
    pub fn scaled(self, len_m: f64) -> EnuM {
        EnuM::new(self.x * len_m, self.y * len_m)
    }

    /// Signed angle from `self` to the displacement `v`, radians in (-pi, pi]
    /// (positive: `v` lies counter-clockwise of `self`).
    pub fn angle_to(self, v: EnuM) -> f64 {
        let c = self.x * v.y - self.y * v.x;
        let d = self.x * v.x + self.y * v.y;
        c.atan2(d)
    }
}

/// Exact sign of the orientation of `c` against the directed line `a -> b`:
/// positive when `c` lies to the left, negative to the right, exactly zero when collinear.
/// Shewchuk's adaptive predicate (the `robust` crate): the sign is exact for the given floats.
#[inline]
pub fn orient(a: EnuM, b: EnuM, c: EnuM) -> f64 {
    robust::orient2d(a.coord(), b.coord(), c.coord())
}

/// `-1`, `0` or `1`: the exact side of `c` against `a -> b` (see [`orient`]).
#[inline]
pub fn side(a: EnuM, b: EnuM, c: EnuM) -> i8 {
    let o = orient(a, b, c);
    if o > 0.0 {
        1
    } else if o < 0.0 {
        -1
    } else {
        0
    }
}

/// Closest point to `p` on the segment `a..b`, with its parameter in [0, 1].
pub fn project_on_segment(p: EnuM, a: EnuM, b: EnuM) -> (EnuM, f64) {
    let ab = b - a;
    let len2 = ab.norm2();
    if len2 == 0.0 {
        return (a, 0.0);
    }
    let t = ((p - a).dot(ab) / len2).clamp(0.0, 1.0);
    if t == 0.0 {
        (a, 0.0)
    } else if t == 1.0 {
        (b, 1.0)
    } else {
        (a + ab * t, t)
    }
}

/// Wraps an angle to (-pi, pi]. Exact (no rounding) for inputs within (-pi, pi], and one
/// addition or subtraction of 2 pi for inputs within (-3 pi, 3 pi] (differences of two
/// wrapped angles), so planner results do not depend on how an angle was reduced.
pub fn wrap_pi(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    if a > PI && a <= 3.0 * PI {
        a - TAU
    } else if a <= -PI && a > -3.0 * PI {
        a + TAU
    } else if a > -PI && a <= PI {
        a
    } else {
        let w = a.rem_euclid(TAU);
        if w > PI { w - TAU } else { w }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_pi_lands_in_the_half_open_interval() {
        use std::f64::consts::PI;
        for a in [
            0.0,
            PI,
            -PI,
            3.0 * PI,
            -3.0 * PI,
            7.5,
            -7.5,
            100.0,
            -100.0,
            1e-300,
        ] {
            let w = wrap_pi(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert!(
                ((a - w) / std::f64::consts::TAU).fract().abs() < 1e-9
                    || ((a - w) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-9,
                "{a} -> {w}"
            );
        }
        assert_eq!(wrap_pi(-PI), PI);
        assert_eq!(wrap_pi(0.25), 0.25);
    }

    #[test]
    fn orient_is_exact_on_nearly_collinear_points() {
        // Classic failure of the naive determinant: points on a line through large coordinates.
        let a = EnuM::new(1e6, 1e6);
        let b = EnuM::new(1e6 + 1.0, 1e6 + 1.0);
        let c = EnuM::new(1e6 + 0.5, 1e6 + 0.5);
        assert_eq!(side(a, b, c), 0);
        let c_left = EnuM::new(1e6 + 0.5, 1e6 + 0.5 + 1e-9);
        assert_eq!(side(a, b, c_left), 1);
    }

    #[test]
    fn rotation_is_counter_clockwise() {
        let east = UnitDir { x: 1.0, y: 0.0 };
        let north = east.rotated(std::f64::consts::FRAC_PI_2);
        assert!(north.x.abs() < 1e-15 && (north.y - 1.0).abs() < 1e-15);
        assert!((east.angle_to(EnuM::new(0.0, 2.0)) - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
    }

    #[test]
    fn projection_clamps_to_the_segment() {
        let (p, t) = project_on_segment(
            EnuM::new(-1.0, 1.0),
            EnuM::new(0.0, 0.0),
            EnuM::new(2.0, 0.0),
        );
        assert_eq!((p, t), (EnuM::new(0.0, 0.0), 0.0));
        let (p, t) = project_on_segment(
            EnuM::new(1.0, 1.0),
            EnuM::new(0.0, 0.0),
            EnuM::new(2.0, 0.0),
        );
        assert_eq!((p, t), (EnuM::new(1.0, 0.0), 0.5));
    }
}
