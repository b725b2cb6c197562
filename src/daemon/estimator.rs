//! The simulation-only position source for SITL tests, and the interface every source
//! implements (defined in the leaf module [`crate::position`], re-exported here).
//!
//! Frame: everything is in the local ENU frame anchored at home ([`EnuM`], metres).
//!
//! A source is polled by the daemon's control loop (20 Hz by default) and must not block:
//! sources with their own IO (a camera, a socket) read it without waiting, or run a thread and
//! hand results over. It produces two kinds of output:
//! * [`Output::Estimate`]: dead-reckoned position (visual odometry), drifting with distance;
//! * [`Output::Fix`]: a relocalization against the map (the camera recognised mapped ground).

pub use crate::position::{Estimate, Output, PositionSource};

use crate::planner::{EnuM, MappedPath};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::collections::VecDeque;
use std::net::UdpSocket;

/// A ground-truth sample from the SITL fake autopilot (`--truth-udp`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthSample {
    /// Daemon receive time, seconds.
    pub time_s: f64,
    /// True horizontal position, home frame (the fake's home is the scenario home).
    pub position: EnuM,
}

impl TruthSample {
    /// From one JSON datagram of the fake (`x_e_m`, `y_n_m`); `None` if it lacks them.
    pub fn parse(datagram: &[u8], time_s: f64) -> Option<Self> {
        let v: serde_json::Value = serde_json::from_slice(datagram).ok()?;
        let x = v.get("x_e_m")?.as_f64()?;
        let y = v.get("y_n_m")?.as_f64()?;
        let p = EnuM::new(x, y);
        p.is_finite().then_some(Self {
            time_s,
            position: p,
        })
    }
}

/// Settings of [`SitlOdometry`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SitlOdometryConfig {
    /// Constant heading error of the odometry, radians (keep |e| <= alpha).
    pub heading_error_rad: f64,
    /// Scale error of the odometry (0.02 = distances read 2 % long).
    pub scale_error: f64,
    /// A fix happens within this distance of a mapped segment (or on crossing one), metres.
    pub reloc_radius_m: f64,
    /// One-sigma noise of a fix, metres.
    pub fix_noise_m: f64,
    /// While staying near the map, fixes repeat at this interval, seconds.
    pub fix_interval_s: f64,
    /// Noise seed.
    pub seed: u64,
}

/// SIMULATION ONLY. Odometry made from the SITL fake's ground truth: the true displacement,
/// rotated by a constant heading error and scaled, integrated from the outage start; a fix
/// (truth plus noise) whenever the true track crosses or comes within the relocalization
/// radius of the mapped path. It is what the planner assumes of a visual odometry that
/// respects the drift bound, and nothing more: it never sees an image.
#[derive(Debug)]
pub struct SitlOdometry {
    cfg: SitlOdometryConfig,
    map: Vec<EnuM>,
    history: VecDeque<TruthSample>,
    /// During an outage: the estimate and the truth it was last advanced from.
    state: Option<(Estimate, TruthSample)>,
    /// The true position was near the map at the last sample.
    near: bool,
    last_fix_s: f64,
    rng: ChaCha8Rng,
    out: Vec<Output>,
}

impl SitlOdometry {
    /// A source with nothing received yet.
    pub fn new(cfg: SitlOdometryConfig) -> Self {
        Self {
            cfg,
            map: Vec::new(),
            history: VecDeque::new(),
            state: None,
            near: false,
            last_fix_s: f64::NEG_INFINITY,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            out: Vec::new(),
        }
    }

    /// Distance from `p` to the mapped path, and whether the move `a -> b` crosses it.
    fn map_relation(&self, a: EnuM, b: EnuM) -> (f64, bool) {
        let mut dist = f64::INFINITY;
        let mut crosses = false;
        for w in self.map.windows(2) {
            let (q, _) = crate::planner::geom::project_on_segment(b, w[0], w[1]);
            dist = dist.min(q.dist(b));
            let d1 = crate::planner::geom::orient(w[0], w[1], a);
            let d2 = crate::planner::geom::orient(w[0], w[1], b);
            let d3 = crate::planner::geom::orient(a, b, w[0]);
            let d4 = crate::planner::geom::orient(a, b, w[1]);
            if d1 * d2 < 0.0 && d3 * d4 < 0.0 {
                crosses = true;
            }
        }
        if self.map.len() == 1 {
            dist = self.map[0].dist(b);
        }
        (dist, crosses)
    }

    /// Feeds one truth sample (public for tests; the UDP wrapper calls it).
    pub fn on_truth(&mut self, s: TruthSample) {
        self.history.push_back(s);
        while self
            .history
            .front()
            .is_some_and(|f| s.time_s - f.time_s > 5.0)
        {
            self.history.pop_front();
        }
        let Some((mut est, prev)) = self.state else {
            return;
        };
        let d = EnuM::new(
            s.position.x - prev.position.x,
            s.position.y - prev.position.y,
        );
        let (sin, cos) = self.cfg.heading_error_rad.sin_cos();
        // Positive heading error: the estimate turns anticlockwise from the truth.
        let k = 1.0 + self.cfg.scale_error;
        let moved = EnuM::new(k * (cos * d.x - sin * d.y), k * (sin * d.x + cos * d.y));
        let dt = (s.time_s - prev.time_s).max(1e-3);
        est.position = EnuM::new(est.position.x + moved.x, est.position.y + moved.y);
        est.vel_m_s = EnuM::new(moved.x / dt, moved.y / dt);
        est.since_fix_m += d.norm();
        est.sigma_m = self.cfg.fix_noise_m
            + est.since_fix_m
                * (self.cfg.heading_error_rad.abs().sin() + self.cfg.scale_error.abs());
        est.time_s = s.time_s;
        let (dist, crosses) = self.map_relation(prev.position, s.position);
        let near = dist <= self.cfg.reloc_radius_m;
        let entering = (near && !self.near) || crosses;
        let repeat = near && s.time_s - self.last_fix_s >= self.cfg.fix_interval_s;
        self.near = near;
        if entering || repeat {
            self.last_fix_s = s.time_s;
            let n = Normal::new(0.0, self.cfg.fix_noise_m.max(1e-9)).ok();
            let (ex, ey) = match n {
                Some(n) => (n.sample(&mut self.rng), n.sample(&mut self.rng)),
                None => (0.0, 0.0),
            };
            est.position = EnuM::new(s.position.x + ex, s.position.y + ey);
            est.since_fix_m = 0.0;
            est.sigma_m = self.cfg.fix_noise_m;
            self.out.push(Output::Fix(est));
        } else {
            self.out.push(Output::Estimate(est));
        }
        self.state = Some((est, s));
    }
}

impl PositionSource for SitlOdometry {
    fn name(&self) -> &'static str {
        "sitl-odometry (SIMULATION ONLY)"
    }

    fn set_map(&mut self, points: &[EnuM]) {
        self.map = points.to_vec();
    }

    fn begin_outage(&mut self, at: EnuM, at_time_s: f64, now_s: f64) {
        // Start from the truth sample nearest to when the GPS position was last good.
        let reference = self
            .history
            .iter()
            .min_by(|a, b| {
                (a.time_s - at_time_s)
                    .abs()
                    .total_cmp(&(b.time_s - at_time_s).abs())
            })
            .copied();
        let Some(reference) = reference else {
            // No truth yet: start when the first sample arrives, from `at`.
            self.state = None;
            return;
        };
        let est = Estimate {
            time_s: now_s,
            position: at,
            vel_m_s: EnuM::new(0.0, 0.0),
            sigma_m: self.cfg.fix_noise_m,
            since_fix_m: 0.0,
            autopilot_t_s: None,
            matched_keyframe: None,
        };
        self.state = Some((est, reference));
        self.near = true; // it starts on the mapped path (the GPS-loss point)
        self.last_fix_s = now_s;
        // Replay the samples received since the reference.
        let later: Vec<TruthSample> = self
            .history
            .iter()
            .filter(|h| h.time_s > reference.time_s)
            .copied()
            .collect();
        for s in later {
            self.on_truth(s);
            self.history.pop_back();
        }
    }

    fn end_outage(&mut self) {
        self.state = None;
        self.out.clear();
    }

    fn poll(&mut self, _now_s: f64) -> Vec<Output> {
        std::mem::take(&mut self.out)
    }
}

/// [`SitlOdometry`] reading the fake's truth datagrams from a UDP socket (non-blocking).
#[derive(Debug)]
pub struct SitlOdometryUdp {
    inner: SitlOdometry,
    socket: UdpSocket,
    /// Datagrams that were not truth records.
    pub bad_datagrams: u64,
}

impl SitlOdometryUdp {
    /// Binds `addr` (HOST:PORT) for the fake's `--truth-udp`.
    pub fn bind(addr: &str, cfg: SitlOdometryConfig) -> std::io::Result<Self> {
        let socket = UdpSocket::bind(addr)?;
        socket.set_nonblocking(true)?;
        Ok(Self {
            inner: SitlOdometry::new(cfg),
            socket,
            bad_datagrams: 0,
        })
    }

    fn drain(&mut self, now_s: f64) {
        let mut buf = [0u8; 4096];
        loop {
            match self.socket.recv(&mut buf) {
                Ok(n) => match TruthSample::parse(&buf[..n], now_s) {
                    Some(s) => self.inner.on_truth(s),
                    None => self.bad_datagrams += 1,
                },
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(e) => {
                    tracing::warn!(error = %e, "sitl truth socket");
                    break;
                }
            }
        }
    }
}

impl PositionSource for SitlOdometryUdp {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn set_map(&mut self, points: &[EnuM]) {
        self.inner.set_map(points);
    }
    fn begin_outage(&mut self, at: EnuM, at_time_s: f64, now_s: f64) {
        self.drain(now_s);
        self.inner.begin_outage(at, at_time_s, now_s);
    }
    fn end_outage(&mut self) {
        self.inner.end_outage();
    }
    fn poll(&mut self, now_s: f64) -> Vec<Output> {
        self.drain(now_s);
        self.inner.poll(now_s)
    }
}

/// The nearest point of the mapped path to `p`: (segment, point, distance).
pub fn nearest_on_map(map: &MappedPath, p: EnuM) -> (usize, EnuM, f64) {
    let pts = map.points();
    let mut best = (0, pts[0], pts[0].dist(p));
    for (i, w) in pts.windows(2).enumerate() {
        let (q, _) = crate::planner::geom::project_on_segment(p, w[0], w[1]);
        let d = q.dist(p);
        if d < best.2 {
            best = (i, q, d);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(heading_error_deg: f64) -> SitlOdometryConfig {
        SitlOdometryConfig {
            heading_error_rad: heading_error_deg.to_radians(),
            scale_error: 0.0,
            reloc_radius_m: 1.0,
            fix_noise_m: 0.0,
            fix_interval_s: 1.0,
            seed: 1,
        }
    }

    fn truth(t: f64, x: f64, y: f64) -> TruthSample {
        TruthSample {
            time_s: t,
            position: EnuM::new(x, y),
        }
    }

    #[test]
    fn odometry_turns_by_the_heading_error_and_fixes_on_crossing() {
        let mut s = SitlOdometry::new(cfg(10.0));
        // Map: home (0,0) to (0,100), then to (-100, 100): the vehicle at (-100,100) loses GPS
        // and flies east; it must cross the first edge (x = 0).
        s.set_map(&[
            EnuM::new(0.0, 0.0),
            EnuM::new(0.0, 100.0),
            EnuM::new(-100.0, 100.0),
        ]);
        s.on_truth(truth(0.0, -100.0, 50.0));
        s.begin_outage(EnuM::new(-100.0, 50.0), 0.0, 0.0);
        for i in 1..=50 {
            // Flies due east at 1 m per sample: the map is 50 m away at first.
            s.on_truth(truth(f64::from(i) * 0.1, -100.0 + f64::from(i), 50.0));
        }
        let out = s.poll(5.0);
        let Some(Output::Estimate(e)) = out.last() else {
            panic!("{out:?}")
        };
        // 50 m east, turned 10 degrees anticlockwise: 49.24 east, 8.68 north.
        assert!((e.position.x - (-100.0 + 49.24)).abs() < 0.01, "{e:?}");
        assert!((e.position.y - (50.0 + 8.68)).abs() < 0.01, "{e:?}");
        assert!((e.since_fix_m - 50.0).abs() < 1e-9);
        assert!(!out.iter().any(|o| matches!(o, Output::Fix(_))));
        for i in 51..=101 {
            s.on_truth(truth(f64::from(i) * 0.1, -100.0 + f64::from(i), 50.0));
        }
        let out = s.poll(10.0);
        let fix = out
            .iter()
            .find_map(|o| match o {
                Output::Fix(f) => Some(*f),
                Output::Estimate(_) => None,
            })
            .expect("a fix near the first edge");
        assert!(
            fix.position.x.abs() <= 1.0 + 1e-6 && (fix.position.y - 50.0).abs() < 1e-6,
            "{fix:?}"
        );
    }

    #[test]
    fn no_estimate_outside_an_outage_and_the_start_is_replayed() {
        let mut s = SitlOdometry::new(cfg(0.0));
        s.set_map(&[EnuM::new(0.0, 0.0), EnuM::new(0.0, 100.0)]);
        for i in 0..10 {
            s.on_truth(truth(f64::from(i) * 0.1, 50.0 + f64::from(i), 0.0));
        }
        assert!(s.poll(1.0).is_empty());
        // GPS was last good at t = 0.3 (truth x = 53); the daemon notices at 0.9.
        s.begin_outage(EnuM::new(53.0, 0.0), 0.3, 0.9);
        let out = s.poll(1.0);
        let Some(Output::Estimate(e)) = out.last() else {
            panic!("{out:?}")
        };
        assert!((e.position.x - 59.0).abs() < 1e-9, "{e:?}");
        s.end_outage();
        s.on_truth(truth(1.0, 60.0, 0.0));
        assert!(s.poll(1.1).is_empty());
    }

    #[test]
    fn truth_datagrams_parse_or_are_refused() {
        let s = TruthSample::parse(br#"{"t_s": 1.0, "x_e_m": 3.5, "y_n_m": -2}"#, 7.0).unwrap();
        assert_eq!(s.position, EnuM::new(3.5, -2.0));
        assert_eq!(s.time_s, 7.0);
        assert!(TruthSample::parse(b"{\"x_e_m\": 1}", 0.0).is_none());
        assert!(TruthSample::parse(b"garbage", 0.0).is_none());
    }
}
