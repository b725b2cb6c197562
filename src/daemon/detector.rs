//! GPS-loss detection from the autopilot's GPS_RAW_INT, as a pure state machine: samples
//! and clock ticks in, a health verdict out. No IO, no clock of its own.
//!
//! A sample is *bad* when its fix type is below the configured minimum (3 = 3D), its EPH or
//! satellite count is past the thresholds, or its position is farther from the last good
//! position than the vehicle can have flown (the jump check, a guard against spoofing and
//! glitches). No sample for `timeout_s` is bad too (the messages stopped). Bad for
//! `debounce_s` without interruption means **lost**; once lost, only `recovery_s` of good
//! samples without interruption means healthy again (hysteresis).
//!
//! A GPS that has not had a good sample yet (a receiver still acquiring after boot, or one
//! that never gets a fix) is *acquiring*, not lost: there is nothing GPS-corrected to lose,
//! no home and no map to fly back on, and calling it lost would announce an outage on the
//! ground at every boot. Its first good sample makes it healthy. A daemon restarted in flight
//! (the autopilot already armed) calls [`Detector::assume_had_fix`]: the flight had a GPS,
//! so bad samples from its first one on count towards *lost* as usual.

use crate::geo::{LatLonDeg, LocalFrame};
use mavlink::dialects::ardupilotmega::{GPS_RAW_INT_DATA, GpsFixType};
use serde::{Deserialize, Serialize};

/// Thresholds of the detector (`[gps_loss]` in the configuration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorConfig {
    /// Lowest acceptable GPS_RAW_INT.fix_type (GPS_FIX_TYPE: 3 = 3D fix).
    pub min_fix_type: u8,
    /// How long the GPS must be bad before it counts as lost, seconds.
    pub debounce_s: f64,
    /// No GPS_RAW_INT for this long is bad, seconds.
    pub timeout_s: f64,
    /// Largest acceptable horizontal dilution as reported in `eph` (cm in MAVLink), metres.
    pub max_eph_m: f64,
    /// Fewest acceptable satellites (when the autopilot reports them).
    pub min_satellites: u8,
    /// The vehicle's top ground speed, m/s: the jump check allows this times the time since
    /// the last good sample, plus `jump_margin_m`.
    pub max_speed_m_s: f64,
    /// Allowance of the jump check for GPS noise, metres.
    pub jump_margin_m: f64,
    /// Good samples needed without interruption to leave *lost*, seconds.
    pub recovery_s: f64,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            min_fix_type: 3,
            debounce_s: 0.5,
            timeout_s: 1.0,
            max_eph_m: 5.0,
            min_satellites: 6,
            max_speed_m_s: 25.0,
            jump_margin_m: 15.0,
            recovery_s: 5.0,
        }
    }
}

/// One GPS_RAW_INT, decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsSample {
    /// When it arrived (the daemon's monotonic clock), seconds.
    pub time_s: f64,
    /// GPS_FIX_TYPE.
    pub fix_type: u8,
    /// Horizontal dilution, metres (`None`: unknown, GPS_RAW_INT.eph = UINT16_MAX).
    pub eph_m: Option<f64>,
    /// Satellites visible (`None`: unknown, 255).
    pub satellites: Option<u8>,
    /// Position, if the fix gives one.
    pub position: Option<LatLonDeg>,
}

impl GpsSample {
    /// From a GPS_RAW_INT that arrived at `time_s`: unknown values (`eph` = UINT16_MAX,
    /// 255 satellites) are `None`; the position only with a 2D fix or better and valid.
    pub fn from_gps_raw(g: &GPS_RAW_INT_DATA, time_s: f64) -> Self {
        Self {
            time_s,
            fix_type: g.fix_type as u8,
            eph_m: (g.eph != u16::MAX).then(|| f64::from(g.eph) / 100.0),
            satellites: (g.satellites_visible != u8::MAX).then_some(g.satellites_visible),
            position: (g.fix_type as u8 >= GpsFixType::GPS_FIX_TYPE_2D_FIX as u8)
                .then(|| LatLonDeg::from_e7(g.lat, g.lon, g.alt))
                .filter(LatLonDeg::is_valid),
        }
    }
}

/// Why the GPS is judged bad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BadReason {
    /// Fix type below the minimum.
    FixType(u8),
    /// No GPS_RAW_INT for longer than the timeout (seconds since the last one).
    Timeout(f64),
    /// EPH above the maximum, metres.
    Eph(f64),
    /// Too few satellites.
    Satellites(u8),
    /// The position moved farther than the vehicle can: distance and allowance, metres.
    Jump {
        /// Distance from the last good position, metres.
        dist_m: f64,
        /// What the vehicle could have flown, metres.
        allowed_m: f64,
    },
}

impl std::fmt::Display for BadReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BadReason::FixType(t) => write!(f, "fix type {t}"),
            BadReason::Timeout(s) => write!(f, "no GPS_RAW_INT for {s:.1} s"),
            BadReason::Eph(m) => write!(f, "eph {m:.1} m"),
            BadReason::Satellites(n) => write!(f, "{n} satellites"),
            BadReason::Jump { dist_m, allowed_m } => {
                write!(
                    f,
                    "position jumped {dist_m:.0} m (at most {allowed_m:.0} m possible)"
                )
            }
        }
    }
}

/// The detector's verdict.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GpsHealth {
    /// No good sample yet: neither trusted nor lost (see the module docs).
    Acquiring,
    /// Good.
    Healthy,
    /// Bad since `since_s`, not yet for the debounce time.
    Suspect {
        /// When it turned bad, seconds.
        since_s: f64,
        /// The first reason.
        reason: BadReason,
    },
    /// Lost: bad for at least the debounce time.
    Lost {
        /// When it was declared lost, seconds.
        since_s: f64,
        /// The reason that started it.
        reason: BadReason,
    },
    /// Lost, and good again since `since_s`, not yet for the recovery time.
    Recovering {
        /// When the good samples began, seconds.
        since_s: f64,
    },
}

impl GpsHealth {
    /// Lost or still recovering: the GPS must not be trusted.
    pub fn is_lost(&self) -> bool {
        matches!(self, GpsHealth::Lost { .. } | GpsHealth::Recovering { .. })
    }
}

/// The detector (see the module docs).
#[derive(Debug, Clone)]
pub struct Detector {
    cfg: DetectorConfig,
    health: GpsHealth,
    last_sample_s: Option<f64>,
    /// Last good position and when it came, seconds.
    last_good: Option<(LatLonDeg, f64)>,
}

impl Detector {
    /// A detector that waits for its first good sample ([`GpsHealth::Acquiring`]).
    pub fn new(cfg: DetectorConfig) -> Self {
        Self {
            cfg,
            health: GpsHealth::Acquiring,
            last_sample_s: None,
            last_good: None,
        }
    }

    /// The current verdict.
    pub fn health(&self) -> GpsHealth {
        self.health
    }

    fn judge(&self, s: &GpsSample) -> Option<BadReason> {
        if s.fix_type < self.cfg.min_fix_type {
            return Some(BadReason::FixType(s.fix_type));
        }
        if let Some(eph) = s.eph_m
            && eph > self.cfg.max_eph_m
        {
            return Some(BadReason::Eph(eph));
        }
        if let Some(n) = s.satellites
            && n < self.cfg.min_satellites
        {
            return Some(BadReason::Satellites(n));
        }
        let pos = s.position.filter(LatLonDeg::is_valid)?;
        if let Some((good, at_s)) = self.last_good {
            let dt_s = (s.time_s - at_s).max(0.0);
            let allowed_m = self.cfg.max_speed_m_s * dt_s + self.cfg.jump_margin_m;
            let dist_m = LocalFrame::new(good).horizontal_dist_m(&good, &pos);
            if dist_m > allowed_m {
                return Some(BadReason::Jump { dist_m, allowed_m });
            }
        }
        None
    }

    /// The flight had a GPS before this detector existed (a daemon restarted while armed): an
    /// acquiring detector judges its samples from now on as a healthy one would, so a GPS
    /// that is bad at the restart becomes lost after the debounce.
    pub fn assume_had_fix(&mut self) {
        if self.health == GpsHealth::Acquiring {
            self.health = GpsHealth::Healthy;
        }
    }

    fn apply(&mut self, now_s: f64, bad: Option<BadReason>) {
        self.health = match (self.health, bad) {
            (GpsHealth::Acquiring, None) => GpsHealth::Healthy,
            (GpsHealth::Acquiring, Some(_)) => GpsHealth::Acquiring,
            (GpsHealth::Healthy, None) => GpsHealth::Healthy,
            (GpsHealth::Healthy, Some(reason)) => GpsHealth::Suspect {
                since_s: now_s,
                reason,
            },
            (GpsHealth::Suspect { .. }, None) => GpsHealth::Healthy,
            (GpsHealth::Suspect { since_s, reason }, Some(_)) => {
                if now_s - since_s >= self.cfg.debounce_s {
                    GpsHealth::Lost {
                        since_s: now_s,
                        reason,
                    }
                } else {
                    GpsHealth::Suspect { since_s, reason }
                }
            }
            (lost @ GpsHealth::Lost { .. }, Some(_)) => lost,
            (GpsHealth::Lost { .. }, None) => GpsHealth::Recovering { since_s: now_s },
            (GpsHealth::Recovering { .. }, Some(reason)) => GpsHealth::Lost {
                since_s: now_s,
                reason,
            },
            (GpsHealth::Recovering { since_s }, None) => {
                if now_s - since_s >= self.cfg.recovery_s {
                    GpsHealth::Healthy
                } else {
                    GpsHealth::Recovering { since_s }
                }
            }
        };
    }

    /// A GPS_RAW_INT arrived.
    pub fn on_sample(&mut self, s: &GpsSample) -> GpsHealth {
        let bad = self.judge(s);
        self.last_sample_s = Some(s.time_s);
        if bad.is_none() {
            // Only a good position becomes the jump check's reference: a spoofer cannot drag
            // it along.
            if let Some(p) = s.position.filter(LatLonDeg::is_valid) {
                self.last_good = Some((p, s.time_s));
            }
        }
        self.apply(s.time_s, bad);
        self.health
    }

    /// Time passes (call at a steady rate, e.g. 10 Hz): catches GPS messages that stop.
    pub fn on_tick(&mut self, now_s: f64) -> GpsHealth {
        let silent_s = self.last_sample_s.map_or(0.0, |t| now_s - t);
        if self.last_sample_s.is_some() && silent_s > self.cfg.timeout_s {
            self.apply(now_s, Some(BadReason::Timeout(silent_s)));
        } else if matches!(
            self.health,
            GpsHealth::Suspect { .. } | GpsHealth::Recovering { .. }
        ) {
            // Re-evaluate time-based transitions between samples with the last verdict.
            let bad = match self.health {
                GpsHealth::Suspect { reason, .. } => Some(reason),
                _ => None,
            };
            self.apply(now_s, bad);
        }
        self.health
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good(t: f64, north_m: f64) -> GpsSample {
        // ~1e-5 deg of latitude per 1.11 m.
        GpsSample {
            time_s: t,
            fix_type: 6,
            eph_m: Some(0.8),
            satellites: Some(14),
            position: Some(LatLonDeg {
                lat_deg: 47.0 + north_m / 111_180.0,
                lon_deg: 8.0,
                alt_m: 500.0,
            }),
        }
    }

    /// Feeds samples, each followed by a tick 50 ms later; the verdict after the last.
    fn run(d: &mut Detector, samples: impl IntoIterator<Item = GpsSample>) -> GpsHealth {
        for s in samples {
            d.on_sample(&s);
            d.on_tick(s.time_s + 0.05);
        }
        d.health()
    }

    #[test]
    fn a_gps_that_never_had_a_fix_is_acquiring_never_lost() {
        let mut d = Detector::new(DetectorConfig::default());
        assert_eq!(d.health(), GpsHealth::Acquiring);
        // A minute of no fix (ArduPilot sends lat/lon 0, fix 1 before its first fix), then
        // silence: still acquiring, never lost.
        let mut s = good(0.0, 0.0);
        s.fix_type = 1;
        s.position = Some(LatLonDeg {
            lat_deg: 0.0,
            lon_deg: 0.0,
            alt_m: 0.0,
        });
        for i in 0..300 {
            s.time_s = i as f64 * 0.2;
            assert_eq!(d.on_sample(&s), GpsHealth::Acquiring);
            assert_eq!(d.on_tick(s.time_s + 0.1), GpsHealth::Acquiring);
        }
        assert_eq!(d.on_tick(120.0), GpsHealth::Acquiring);
        // The first good sample: healthy at once; a drop after it is lost as usual.
        assert_eq!(d.on_sample(&good(121.0, 0.0)), GpsHealth::Healthy);
        let mut bad = good(121.2, 0.0);
        bad.fix_type = 1;
        d.on_sample(&bad);
        assert!(matches!(d.on_tick(121.8), GpsHealth::Lost { .. }));
    }

    #[test]
    fn a_restarted_daemon_calls_a_bad_gps_lost_after_the_debounce() {
        let mut d = Detector::new(DetectorConfig::default());
        d.assume_had_fix();
        let mut s = good(0.0, 0.0);
        s.fix_type = 0;
        assert!(matches!(d.on_sample(&s), GpsHealth::Suspect { .. }));
        s.time_s = 0.6;
        assert!(matches!(d.on_sample(&s), GpsHealth::Lost { .. }));
        // Once the detector has judged, the call changes nothing.
        d.assume_had_fix();
        assert!(matches!(d.health(), GpsHealth::Lost { .. }));
    }

    #[test]
    fn a_fix_drop_is_lost_after_the_debounce_and_not_before() {
        let mut d = Detector::new(DetectorConfig::default());
        run(&mut d, (0..20).map(|i| good(i as f64 * 0.2, i as f64)));
        let mut s = good(4.0, 20.0);
        s.fix_type = 1;
        assert!(matches!(
            d.on_sample(&s),
            GpsHealth::Suspect {
                reason: BadReason::FixType(1),
                ..
            }
        ));
        assert!(matches!(d.on_tick(4.3), GpsHealth::Suspect { .. }));
        // Lost at the debounce, as soon as a tick sees it (within one tick of 0.5 s).
        assert!(matches!(
            d.on_tick(4.5),
            GpsHealth::Lost {
                reason: BadReason::FixType(1),
                ..
            }
        ));
    }

    #[test]
    fn a_brief_glitch_is_forgiven() {
        let mut d = Detector::new(DetectorConfig::default());
        d.on_sample(&good(0.0, 0.0));
        let mut s = good(0.2, 1.0);
        s.satellites = Some(3);
        assert!(
            matches!(d.on_sample(&s), GpsHealth::Suspect { .. }),
            "3 satellites (minimum 6) is suspect"
        );
        assert_eq!(d.on_sample(&good(0.4, 2.0)), GpsHealth::Healthy);
    }

    #[test]
    fn messages_that_stop_are_lost() {
        let mut d = Detector::new(DetectorConfig::default());
        d.on_sample(&good(0.0, 0.0));
        assert_eq!(d.on_tick(0.9), GpsHealth::Healthy);
        assert!(matches!(
            d.on_tick(1.1),
            GpsHealth::Suspect {
                reason: BadReason::Timeout(_),
                ..
            }
        ));
        assert!(matches!(d.on_tick(1.7), GpsHealth::Lost { .. }));
    }

    #[test]
    fn jamming_eph_growth_is_lost() {
        let mut d = Detector::new(DetectorConfig::default());
        let h = run(
            &mut d,
            (0..50).map(|i| GpsSample {
                eph_m: Some(0.8 + i as f64 * 0.3),
                ..good(i as f64 * 0.2, 0.0)
            }),
        );
        assert!(
            matches!(
                h,
                GpsHealth::Lost {
                    reason: BadReason::Eph(_),
                    ..
                }
            ),
            "{h:?}"
        );
    }

    #[test]
    fn a_spoofed_jump_is_lost_and_does_not_move_the_reference() {
        let mut d = Detector::new(DetectorConfig::default());
        for i in 0..10 {
            d.on_sample(&good(i as f64 * 0.2, i as f64 * 2.0)); // 10 m/s
        }
        // 300 m away 0.2 s later.
        let h = d.on_sample(&good(2.0, 318.0));
        assert!(
            matches!(
                h,
                GpsHealth::Suspect {
                    reason: BadReason::Jump { .. },
                    ..
                }
            ),
            "{h:?}"
        );
        let h = run(
            &mut d,
            (1..6).map(|i| good(2.0 + i as f64 * 0.2, 318.0 + i as f64 * 2.0)),
        );
        assert!(matches!(h, GpsHealth::Lost { .. }), "{h:?}");
    }

    #[test]
    fn recovery_needs_the_full_hysteresis() {
        let mut d = Detector::new(DetectorConfig::default());
        d.on_sample(&good(0.0, 0.0));
        d.on_tick(2.0);
        assert!(matches!(d.on_tick(3.0), GpsHealth::Lost { .. }));
        assert!(matches!(
            d.on_sample(&good(3.1, 10.0)),
            GpsHealth::Recovering { .. }
        ));
        assert!(d.health().is_lost());
        run(&mut d, (1..24).map(|i| good(3.1 + i as f64 * 0.2, 10.0)));
        assert!(matches!(d.health(), GpsHealth::Recovering { .. }));
        let h = run(&mut d, (24..30).map(|i| good(3.1 + i as f64 * 0.2, 10.0)));
        assert_eq!(h, GpsHealth::Healthy);
    }
}
