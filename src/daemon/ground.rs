//! The camera's height above the ground, for the visual odometry's metric scale (pure).
//!
//! The autopilot's altitude (LOCAL_POSITION_NED's down, GLOBAL_POSITION_INT.relative_alt) is
//! a height above *home*: over a hill 20 m high it overstates the height above the ground
//! by 20 m, and the odometry's scale (metres per pixel) by as much. The height is chosen, in
//! this order ([`GroundHeights::select`]):
//!
//! 1. **Rangefinder**: the downward DISTANCE_SENSOR (MAV_SENSOR_ROTATION_PITCH_270) when it
//!    is fresh (at most [`RANGE_FRESH_S`] old), finite, within its own `[min, max)` range
//!    (MAVLink: readings outside it are invalid), not flagged invalid (`signal_quality` 1),
//!    and the vehicle tilted less than [`MAX_TILT_RAD`]: the range times cos(roll) cos(pitch)
//!    (flat ground under the beam).
//! 2. **The map's ground height**: while GPS is good and the rangefinder valid, the ground
//!    height (altitude above home minus the rangefinder's height) is learnt in cells of
//!    [`CELL_M`]; without a valid rangefinder the nearest learnt cell within
//!    [`LOOKUP_RADIUS_M`] of the position (GPS, or the homing's estimate in an outage) gives
//!    height = altitude above home minus that ground height.
//! 3. **Home height**: nothing learnt nearby (no rangefinder fitted, or never valid there):
//!    the ground is assumed at the home ground's height, i.e. the altitude above home (the
//!    flat-world assumption; its error is the terrain's height there).

use crate::planner::EnuM;
use std::collections::HashMap;

use super::vehicle::RangeReading;

/// A rangefinder reading older than this is stale, seconds (PX4 and ArduPilot stream it at
/// 10 Hz or more when a rangefinder is configured and asked for).
pub const RANGE_FRESH_S: f64 = 0.5;
/// Beyond this tilt the beam's range is not taken as a height, radians (30 deg).
pub const MAX_TILT_RAD: f64 = std::f64::consts::FRAC_PI_6;
/// Side of a learnt ground-height cell, metres.
pub const CELL_M: f64 = 10.0;
/// A learnt cell farther than this from the position is not used, metres.
pub const LOOKUP_RADIUS_M: f64 = 30.0;
/// Cells learnt at most (beyond, existing cells still update): 40 000 cells of 10 m is a
/// 40 km flight line of 100 m swath, 1.3 MiB.
pub const MAX_CELLS: usize = 40_000;

/// Where the height came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeightSource {
    /// The downward rangefinder.
    Rangefinder,
    /// The altitude above home minus the ground height learnt while mapping.
    Map,
    /// The altitude above home (ground assumed at the home height).
    Home,
}

impl HeightSource {
    /// Short name for events.
    pub fn name(self) -> &'static str {
        match self {
            Self::Rangefinder => "rangefinder",
            Self::Map => "map",
            Self::Home => "home",
        }
    }
}

/// When to report the height source: on a change from the last reported source, at most
/// once per [`REPORT_EVERY_S`] (a rangefinder refused as tilted every other ATTITUDE while
/// the vehicle pitches around 30 deg would otherwise be a hundred events a second).
#[derive(Debug, Clone, Copy, Default)]
pub struct SourceReport {
    reported: Option<HeightSource>,
    reported_s: Option<f64>,
}

/// Least time between two height-source reports, seconds.
pub const REPORT_EVERY_S: f64 = 1.0;

impl SourceReport {
    /// Whether `source` at time `t_s` is to be reported now (and then notes it as reported).
    pub fn due(&mut self, source: HeightSource, t_s: f64) -> bool {
        if self.reported == Some(source)
            || self.reported_s.is_some_and(|r| t_s - r < REPORT_EVERY_S)
        {
            return false;
        }
        self.reported = Some(source);
        self.reported_s = Some(t_s);
        true
    }
}

/// The chosen height above the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeightAboveGround {
    /// Camera height above the ground, metres.
    pub height_m: f64,
    /// Where it came from.
    pub source: HeightSource,
}

/// Why a rangefinder reading is not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RangeRefusal {
    /// No downward DISTANCE_SENSOR received.
    None,
    /// Older than [`RANGE_FRESH_S`].
    Stale,
    /// Not finite (distance, range limits or attitude).
    NotFinite,
    /// Outside the sensor's `[min, max)` (or the limits are inconsistent), or flagged invalid.
    OutOfRange,
    /// The vehicle is tilted more than [`MAX_TILT_RAD`].
    Tilted,
}

/// The vertical height from a downward rangefinder reading at `now_s`, or why not.
pub fn rangefinder_height_m(
    reading: Option<&RangeReading>,
    roll_rad: f64,
    pitch_rad: f64,
    now_s: f64,
) -> Result<f64, RangeRefusal> {
    let r = reading.ok_or(RangeRefusal::None)?;
    let age_s = now_s - r.time_s;
    if !(age_s.is_finite() && roll_rad.is_finite() && pitch_rad.is_finite()) {
        return Err(RangeRefusal::NotFinite);
    }
    if !(-0.05..=RANGE_FRESH_S).contains(&age_s) {
        return Err(RangeRefusal::Stale);
    }
    if ![r.distance_m, r.min_m, r.max_m]
        .iter()
        .all(|v| v.is_finite())
    {
        return Err(RangeRefusal::NotFinite);
    }
    if r.signal_quality == 1 || r.min_m >= r.max_m || !(r.min_m..r.max_m).contains(&r.distance_m) {
        return Err(RangeRefusal::OutOfRange);
    }
    if roll_rad.abs() > MAX_TILT_RAD || pitch_rad.abs() > MAX_TILT_RAD {
        return Err(RangeRefusal::Tilted);
    }
    Ok(r.distance_m * roll_rad.cos() * pitch_rad.cos())
}

/// The ground height learnt while mapping, in cells of [`CELL_M`].
#[derive(Debug, Clone, Default)]
pub struct GroundHeights {
    /// Cell -> (sum of ground heights above home, samples).
    cells: HashMap<(i64, i64), (f64, u32)>,
}

impl GroundHeights {
    fn cell(p: EnuM) -> Option<(i64, i64)> {
        let (x, y) = ((p.x / CELL_M).floor(), (p.y / CELL_M).floor());
        // Finite and well within i64: anything else is not a position.
        (x.is_finite() && y.is_finite() && x.abs() < 1e12 && y.abs() < 1e12)
            .then_some((x as i64, y as i64))
    }

    /// Learns the ground height (metres above home) at `p`. Non-finite input is ignored.
    pub fn learn(&mut self, p: EnuM, ground_up_m: f64) {
        let Some(k) = Self::cell(p) else { return };
        if !ground_up_m.is_finite() {
            return;
        }
        if let Some(c) = self.cells.get_mut(&k) {
            c.0 += ground_up_m;
            c.1 = c.1.saturating_add(1);
        } else if self.cells.len() < MAX_CELLS {
            self.cells.insert(k, (ground_up_m, 1));
        }
    }

    /// Cells learnt.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    /// Whether nothing was learnt.
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// The learnt ground height (metres above home) of the nearest cell within
    /// [`LOOKUP_RADIUS_M`] of `p` (by cell centre), if any.
    pub fn ground_at(&self, p: EnuM) -> Option<f64> {
        let (cx, cy) = Self::cell(p)?;
        let n = (LOOKUP_RADIUS_M / CELL_M).ceil() as i64 + 1;
        let mut best: Option<(f64, f64)> = None;
        for dx in -n..=n {
            for dy in -n..=n {
                let Some(&(sum, count)) = self.cells.get(&(cx + dx, cy + dy)) else {
                    continue;
                };
                let centre_x = ((cx + dx) as f64 + 0.5) * CELL_M;
                let centre_y = ((cy + dy) as f64 + 0.5) * CELL_M;
                let d = (centre_x - p.x).hypot(centre_y - p.y);
                if d <= LOOKUP_RADIUS_M && best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, sum / f64::from(count.max(1))));
                }
            }
        }
        best.map(|(_, g)| g)
    }

    /// The height above the ground for an altitude `up_m` above home at `at` (None: position
    /// unknown), given the rangefinder's verdict. With `learn` (GPS good, flying) a valid
    /// rangefinder also teaches the ground height at `at`.
    pub fn select(
        &mut self,
        up_m: f64,
        at: Option<EnuM>,
        range: Result<f64, RangeRefusal>,
        learn: bool,
    ) -> HeightAboveGround {
        if let Ok(h) = range {
            if learn && let Some(p) = at {
                self.learn(p, up_m - h);
            }
            return HeightAboveGround {
                height_m: h,
                source: HeightSource::Rangefinder,
            };
        }
        match at.and_then(|p| self.ground_at(p)) {
            Some(g) => HeightAboveGround {
                height_m: up_m - g,
                source: HeightSource::Map,
            },
            None => HeightAboveGround {
                height_m: up_m,
                source: HeightSource::Home,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reading(distance_m: f64, time_s: f64) -> RangeReading {
        RangeReading {
            time_s,
            distance_m,
            min_m: 0.2,
            max_m: 40.0,
            signal_quality: 0,
        }
    }

    #[test]
    fn a_fresh_valid_level_reading_is_the_height() {
        let r = reading(25.0, 10.0);
        assert_eq!(rangefinder_height_m(Some(&r), 0.0, 0.0, 10.2), Ok(25.0));
        // tilted: the vertical component of the beam
        let h = rangefinder_height_m(Some(&r), 0.2, -0.1, 10.2).expect("valid");
        assert!((h - 25.0 * 0.2f64.cos() * 0.1f64.cos()).abs() < 1e-12);
    }

    #[test]
    fn stale_out_of_range_nan_invalid_or_tilted_readings_are_refused() {
        let at = |r: RangeReading, now: f64| rangefinder_height_m(Some(&r), 0.0, 0.0, now);
        assert_eq!(
            rangefinder_height_m(None, 0.0, 0.0, 1.0),
            Err(RangeRefusal::None)
        );
        assert_eq!(at(reading(25.0, 10.0), 10.6), Err(RangeRefusal::Stale));
        assert_eq!(at(reading(25.0, 10.0), 9.0), Err(RangeRefusal::Stale));
        assert_eq!(at(reading(40.0, 10.0), 10.1), Err(RangeRefusal::OutOfRange));
        assert_eq!(
            at(reading(40.01, 10.0), 10.1),
            Err(RangeRefusal::OutOfRange)
        );
        assert_eq!(at(reading(0.1, 10.0), 10.1), Err(RangeRefusal::OutOfRange));
        assert_eq!(
            at(reading(f64::NAN, 10.0), 10.1),
            Err(RangeRefusal::NotFinite)
        );
        assert_eq!(
            at(reading(25.0, f64::NAN), 10.1),
            Err(RangeRefusal::NotFinite)
        );
        let mut bad_limits = reading(25.0, 10.0);
        bad_limits.min_m = 50.0;
        assert_eq!(at(bad_limits, 10.1), Err(RangeRefusal::OutOfRange));
        let mut flagged = reading(25.0, 10.0);
        flagged.signal_quality = 1;
        assert_eq!(at(flagged, 10.1), Err(RangeRefusal::OutOfRange));
        let r = reading(25.0, 10.0);
        assert_eq!(
            rangefinder_height_m(Some(&r), 0.6, 0.0, 10.1),
            Err(RangeRefusal::Tilted)
        );
        assert_eq!(
            rangefinder_height_m(Some(&r), 0.0, f64::NAN, 10.1),
            Err(RangeRefusal::NotFinite)
        );
    }

    #[test]
    fn the_rangefinder_wins_and_teaches_the_map_while_learning() {
        let mut g = GroundHeights::default();
        let p = EnuM::new(105.0, 42.0);
        // 50 m above home, 35 m above the ground: the ground is 15 m above home there
        let h = g.select(50.0, Some(p), Ok(35.0), true);
        assert_eq!(h.source, HeightSource::Rangefinder);
        assert_eq!(h.height_m, 35.0);
        assert_eq!(g.ground_at(p), Some(15.0));
        // not learning (GPS lost): used, not learnt
        g.select(50.0, Some(EnuM::new(500.0, 0.0)), Ok(20.0), false);
        assert_eq!(g.ground_at(EnuM::new(500.0, 0.0)), None);
        assert_eq!(g.len(), 1);
    }

    #[test]
    fn without_a_valid_rangefinder_the_learnt_ground_then_the_home_height() {
        let mut g = GroundHeights::default();
        g.learn(EnuM::new(100.0, 40.0), 12.0);
        g.learn(EnuM::new(101.0, 41.0), 14.0); // same cell: averaged
        for refusal in [
            RangeRefusal::Stale,
            RangeRefusal::OutOfRange,
            RangeRefusal::NotFinite,
            RangeRefusal::None,
        ] {
            let h = g.select(50.0, Some(EnuM::new(110.0, 50.0)), Err(refusal), true);
            assert_eq!(h.source, HeightSource::Map, "{refusal:?}");
            assert!((h.height_m - 37.0).abs() < 1e-9, "{h:?}");
        }
        // far from anything learnt, or position unknown: the altitude above home
        let far = g.select(
            50.0,
            Some(EnuM::new(300.0, 40.0)),
            Err(RangeRefusal::Stale),
            true,
        );
        assert_eq!((far.source, far.height_m), (HeightSource::Home, 50.0));
        let unknown = g.select(50.0, None, Err(RangeRefusal::Stale), true);
        assert_eq!(unknown.source, HeightSource::Home);
        // the nearest cell is used, not the first found
        g.learn(EnuM::new(125.0, 40.0), -5.0);
        assert_eq!(g.ground_at(EnuM::new(126.0, 41.0)), Some(-5.0));
    }

    #[test]
    fn source_changes_are_reported_at_most_once_a_second_and_the_last_one_is_not_lost() {
        let mut r = SourceReport::default();
        assert!(r.due(HeightSource::Home, 0.0));
        assert!(!r.due(HeightSource::Home, 5.0));
        assert!(r.due(HeightSource::Rangefinder, 5.0));
        assert!(!r.due(HeightSource::Map, 5.01)); // flapping within the second: held back
        assert!(!r.due(HeightSource::Rangefinder, 5.02));
        assert!(!r.due(HeightSource::Map, 5.5));
        assert!(r.due(HeightSource::Map, 6.0)); // still Map a second later: reported
    }

    #[test]
    fn non_finite_positions_and_heights_are_not_learnt_and_the_map_is_bounded() {
        let mut g = GroundHeights::default();
        g.learn(EnuM::new(f64::NAN, 0.0), 3.0);
        g.learn(EnuM::new(0.0, 0.0), f64::INFINITY);
        g.learn(EnuM::new(1e300, 0.0), 3.0);
        assert!(g.is_empty());
        assert_eq!(g.ground_at(EnuM::new(f64::NAN, 0.0)), None);
        for i in 0..(MAX_CELLS + 10) {
            g.learn(EnuM::new(i as f64 * CELL_M, 0.0), 1.0);
        }
        assert_eq!(g.len(), MAX_CELLS);
    }
}
