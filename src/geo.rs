//! Geodesy: WGS84 geodetic positions and the local ENU frame anchored at home.
//!
//! Conversions go through ECEF on the WGS84 ellipsoid (`map_3d`), not a flat-earth shortcut:
//! at 10 km from home the flat approximation is off by metres, which is more than a
//! relocalization is allowed to be.

use crate::planner::EnuM;
use serde::{Deserialize, Serialize};

/// A stored map is reused only if its home is within this of the autopilot's, metres.
pub const SAME_HOME_M: f64 = 2.0;

/// A WGS84 position: latitude and longitude in degrees, altitude in metres (above the
/// ellipsoid or MSL: the frame only needs it to be consistent with the origin's).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LatLonDeg {
    /// Latitude, degrees, positive north.
    pub lat_deg: f64,
    /// Longitude, degrees, positive east.
    pub lon_deg: f64,
    /// Altitude, metres.
    pub alt_m: f64,
}

impl LatLonDeg {
    /// From MAVLink's integer fields (degrees x 1e7, millimetres), as in GLOBAL_POSITION_INT
    /// and GPS_RAW_INT.
    pub fn from_e7(lat_e7: i32, lon_e7: i32, alt_mm: i32) -> Self {
        Self {
            lat_deg: f64::from(lat_e7) * 1e-7,
            lon_deg: f64::from(lon_e7) * 1e-7,
            alt_m: f64::from(alt_mm) * 1e-3,
        }
    }

    /// Latitude within [-90, 90], longitude within [-180, 180], all finite.
    pub fn is_valid(&self) -> bool {
        self.lat_deg.is_finite()
            && self.lon_deg.is_finite()
            && self.alt_m.is_finite()
            && self.lat_deg.abs() <= 90.0
            && self.lon_deg.abs() <= 180.0
    }
}

/// A point of the local ENU frame, metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Enu3M {
    /// East, metres.
    pub east_m: f64,
    /// North, metres.
    pub north_m: f64,
    /// Up, metres.
    pub up_m: f64,
}

impl Enu3M {
    /// The horizontal part, as the planner's point.
    pub fn horizontal(&self) -> EnuM {
        EnuM::new(self.east_m, self.north_m)
    }
}

/// The local ENU frame anchored at an origin (home).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalFrame {
    origin: LatLonDeg,
}

impl LocalFrame {
    /// The frame anchored at `origin`.
    pub fn new(origin: LatLonDeg) -> Self {
        Self { origin }
    }

    /// The frame's origin.
    pub fn origin(&self) -> LatLonDeg {
        self.origin
    }

    /// `p` in the frame.
    pub fn to_enu(&self, p: &LatLonDeg) -> Enu3M {
        let o = &self.origin;
        let (e, n, u) = map_3d::geodetic2enu(
            p.lat_deg.to_radians(),
            p.lon_deg.to_radians(),
            p.alt_m,
            o.lat_deg.to_radians(),
            o.lon_deg.to_radians(),
            o.alt_m,
            map_3d::Ellipsoid::WGS84,
        );
        Enu3M {
            east_m: e,
            north_m: n,
            up_m: u,
        }
    }

    /// A frame point back to WGS84.
    pub fn to_geodetic(&self, p: &Enu3M) -> LatLonDeg {
        let o = &self.origin;
        let (lat, lon, alt) = map_3d::enu2geodetic(
            p.east_m,
            p.north_m,
            p.up_m,
            o.lat_deg.to_radians(),
            o.lon_deg.to_radians(),
            o.alt_m,
            map_3d::Ellipsoid::WGS84,
        );
        LatLonDeg {
            lat_deg: lat.to_degrees(),
            lon_deg: lon.to_degrees(),
            alt_m: alt,
        }
    }

    /// Horizontal distance between two WGS84 positions, metres, through this frame.
    pub fn horizontal_dist_m(&self, a: &LatLonDeg, b: &LatLonDeg) -> f64 {
        self.to_enu(a)
            .horizontal()
            .dist(self.to_enu(b).horizontal())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn home() -> LatLonDeg {
        LatLonDeg {
            lat_deg: 47.397742,
            lon_deg: 8.545594,
            alt_m: 488.0,
        }
    }

    #[test]
    fn round_trip_is_exact_to_the_millimetre() {
        let f = LocalFrame::new(home());
        for (e, n) in [(0.0, 0.0), (1000.0, -2500.0), (-15000.0, 12000.0)] {
            let p = f.to_geodetic(&Enu3M {
                east_m: e,
                north_m: n,
                up_m: 30.0,
            });
            let back = f.to_enu(&p);
            assert!(
                (back.east_m - e).abs() < 1e-3 && (back.north_m - n).abs() < 1e-3,
                "{back:?}"
            );
        }
    }

    #[test]
    fn a_degree_of_latitude_has_the_wgs84_length() {
        // Meridian arc from 47 to 48 degrees north on WGS84: 111 181 m (the series
        // 111132.954 - 559.822 cos 2phi + 1.175 cos 4phi at 47.5 deg); the ENU north component
        // is that chord seen from the tangent plane, a few metres shorter.
        let f = LocalFrame::new(LatLonDeg {
            lat_deg: 47.0,
            lon_deg: 8.0,
            alt_m: 0.0,
        });
        let d = f.horizontal_dist_m(
            &LatLonDeg {
                lat_deg: 47.0,
                lon_deg: 8.0,
                alt_m: 0.0,
            },
            &LatLonDeg {
                lat_deg: 48.0,
                lon_deg: 8.0,
                alt_m: 0.0,
            },
        );
        assert!((d - 111_181.0).abs() < 20.0, "{d}");
    }

    #[test]
    fn mavlink_integers_convert() {
        let p = LatLonDeg::from_e7(473_977_420, 85_455_940, 488_000);
        assert!((p.lat_deg - 47.397742).abs() < 1e-9 && (p.alt_m - 488.0).abs() < 1e-9);
        assert!(p.is_valid());
        assert!(!LatLonDeg::from_e7(i32::MAX, 0, 0).is_valid());
    }
}
