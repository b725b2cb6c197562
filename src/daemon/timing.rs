//! Loop-timing counters, as PX4's perf counters: how long the control loop's iterations take
//! and how far apart the setpoints go out. Bounded memory: a window of the latest samples
//! for the percentiles, plus the worst ever.

use std::collections::VecDeque;

/// Samples kept for the percentiles (at 20 Hz, about a minute of setpoints).
const WINDOW: usize = 1200;

/// One kind of interval (seconds): a window of recent samples and the worst ever.
#[derive(Debug, Clone, Default)]
pub struct Intervals {
    recent: VecDeque<f64>,
    /// Samples ever taken.
    pub count: u64,
    /// The longest ever, seconds.
    pub worst_s: f64,
}

impl Intervals {
    /// Adds one sample (non-finite or negative ones are ignored).
    pub fn add(&mut self, s: f64) {
        if !(s.is_finite() && s >= 0.0) {
            return;
        }
        if self.recent.len() == WINDOW {
            self.recent.pop_front();
        }
        self.recent.push_back(s);
        self.count += 1;
        if s > self.worst_s {
            self.worst_s = s;
        }
    }

    /// The `q` quantile (0..=1) of the recent window, nearest rank; `None` when empty.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        if self.recent.is_empty() {
            return None;
        }
        let mut v: Vec<f64> = self.recent.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        let rank = ((q.clamp(0.0, 1.0) * v.len() as f64).ceil() as usize).clamp(1, v.len());
        Some(v[rank - 1])
    }

    /// The worst of the recent window.
    pub fn recent_worst(&self) -> Option<f64> {
        self.recent.iter().copied().reduce(f64::max)
    }

    /// For the flight record: count, p50 / p99 / worst of the window, worst ever (ms).
    pub fn report(&self) -> serde_json::Value {
        let ms = |s: Option<f64>| s.map(|s| (s * 1e4).round() / 10.0);
        serde_json::json!({
            "n": self.count,
            "p50_ms": ms(self.quantile(0.5)),
            "p99_ms": ms(self.quantile(0.99)),
            "window_worst_ms": ms(self.recent_worst()),
            "worst_ms": ms(Some(self.worst_s)),
        })
    }
}

/// The control loop's counters.
#[derive(Debug, Clone, Default)]
pub struct LoopTiming {
    /// Time spent handling one wake-up of the loop (message, tick, signal).
    pub iteration: Intervals,
    /// Time between consecutive setpoints sent to the autopilot.
    pub setpoint_gap: Intervals,
    last_setpoint_s: Option<f64>,
}

impl LoopTiming {
    /// A setpoint went out at `t_s` (daemon seconds).
    pub fn setpoint_sent(&mut self, t_s: f64) {
        if let Some(last) = self.last_setpoint_s {
            self.setpoint_gap.add(t_s - last);
        }
        self.last_setpoint_s = Some(t_s);
    }

    /// The setpoint stream stopped (no control, no hold): the next one starts a new stream
    /// rather than counting the pause as a gap.
    pub fn setpoints_paused(&mut self) {
        self.last_setpoint_s = None;
    }

    /// For the flight record.
    pub fn report(&self) -> serde_json::Value {
        serde_json::json!({
            "iteration": self.iteration.report(),
            "setpoint_gap": self.setpoint_gap.report(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_and_worst_over_a_bounded_window() {
        let mut i = Intervals::default();
        assert_eq!(i.quantile(0.99), None);
        for k in 1..=100 {
            i.add(f64::from(k) / 1000.0);
        }
        i.add(f64::NAN);
        i.add(-1.0);
        assert_eq!(i.count, 100);
        assert_eq!(i.quantile(0.5), Some(0.05));
        assert_eq!(i.quantile(0.99), Some(0.099));
        assert_eq!(i.worst_s, 0.1);
        for _ in 0..5000 {
            i.add(0.001);
        }
        assert_eq!(i.recent.len(), WINDOW);
        assert_eq!(i.quantile(0.99), Some(0.001));
        assert_eq!(i.recent_worst(), Some(0.001));
        assert_eq!(i.worst_s, 0.1, "the worst ever is kept");
    }

    #[test]
    fn a_paused_stream_is_not_a_gap() {
        let mut t = LoopTiming::default();
        t.setpoint_sent(0.0);
        t.setpoint_sent(0.05);
        t.setpoints_paused();
        t.setpoint_sent(10.0);
        t.setpoint_sent(10.3);
        assert_eq!(t.setpoint_gap.count, 2);
        assert!((t.setpoint_gap.worst_s - 0.3).abs() < 1e-12);
    }
}
