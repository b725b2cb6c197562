//! MAVLink time synchronisation (TIMESYNC, protocol v2): the daemon answers the autopilot's
//! requests (PX4 converts the companion's timestamps, e.g. VISION_POSITION_ESTIMATE `usec`,
//! with the offset it learns from them) and asks its own once a second, to know the link's
//! round trip and the autopilot's clock against its own. Pure: the caller gives the clocks.
//!
//! The offset is that of the sample with the shortest round trip among the recent ones: its
//! error is at most half that round trip (the request and the answer may not take the same
//! time), the best bound any sample gives.

use std::collections::VecDeque;

/// Requests remembered for matching answers (older ones count as lost).
const PENDING: usize = 8;
/// Samples kept for the offset.
const WINDOW: usize = 16;
/// Answers slower than this (ns) are ignored: a queue, not the link.
const MAX_RTT_NS: i64 = 1_000_000_000;

/// One request answered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    /// Round trip, nanoseconds.
    pub rtt_ns: i64,
    /// Autopilot clock minus daemon clock, nanoseconds.
    pub offset_ns: i64,
}

/// The daemon's side of TIMESYNC.
#[derive(Debug, Clone, Default)]
pub struct TimeSync {
    pending: VecDeque<i64>,
    window: VecDeque<Sample>,
    /// Requests sent.
    pub sent: u64,
    /// Answers matched to a request.
    pub answered: u64,
    /// TIMESYNC answers that matched no request of ours (another component's, or forged).
    pub unmatched: u64,
}

impl TimeSync {
    /// A new request at `now_ns` (daemon clock): its `ts1`.
    pub fn request(&mut self, now_ns: i64) -> i64 {
        if self.pending.len() == PENDING {
            self.pending.pop_front();
        }
        self.pending.push_back(now_ns);
        self.sent += 1;
        now_ns
    }

    /// An answer (`tc1` the autopilot's time, `ts1` ours mirrored) arriving at `now_ns`.
    pub fn on_answer(&mut self, tc1: i64, ts1: i64, now_ns: i64) -> Option<Sample> {
        let Some(i) = self.pending.iter().position(|&t| t == ts1) else {
            self.unmatched += 1;
            return None;
        };
        self.pending.remove(i);
        let rtt_ns = now_ns.checked_sub(ts1)?;
        if !(0..=MAX_RTT_NS).contains(&rtt_ns) {
            return None;
        }
        let mid = ts1 + rtt_ns / 2;
        let s = Sample {
            rtt_ns,
            offset_ns: tc1.checked_sub(mid)?,
        };
        if self.window.len() == WINDOW {
            self.window.pop_front();
        }
        self.window.push_back(s);
        self.answered += 1;
        Some(s)
    }

    /// The recent sample with the shortest round trip.
    pub fn best(&self) -> Option<Sample> {
        self.window.iter().copied().min_by_key(|s| s.rtt_ns)
    }

    /// For the flight record.
    pub fn report(&self) -> serde_json::Value {
        let best = self.best();
        serde_json::json!({
            "sent": self.sent, "answered": self.answered, "unmatched": self.unmatched,
            "rtt_ms": best.map(|s| s.rtt_ns as f64 / 1e6),
            "offset_s": best.map(|s| s.offset_ns as f64 / 1e9),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_offset_comes_from_the_fastest_round_trip_within_half_of_it() {
        // The autopilot's clock is 5 s ahead; answers take 1-40 ms out and 1 ms back.
        let offset = 5_000_000_000_i64;
        let mut ts = TimeSync::default();
        for (i, out_ms) in [40_i64, 12, 1, 25].into_iter().enumerate() {
            let t0 = i as i64 * 1_000_000_000;
            let ts1 = ts.request(t0);
            let tc1 = t0 + out_ms * 1_000_000 + offset;
            ts.on_answer(tc1, ts1, t0 + (out_ms + 1) * 1_000_000)
                .unwrap();
        }
        let b = ts.best().unwrap();
        assert_eq!(b.rtt_ns, 2_000_000);
        assert!((b.offset_ns - offset).abs() <= b.rtt_ns / 2, "{b:?}");
        assert_eq!((ts.sent, ts.answered), (4, 4));
    }

    #[test]
    fn answers_to_no_request_of_ours_or_absurd_ones_are_not_samples() {
        let mut ts = TimeSync::default();
        assert!(ts.on_answer(1, 12345, 20_000).is_none(), "never asked");
        let ts1 = ts.request(1_000);
        assert!(ts.on_answer(1, ts1, 500).is_none(), "answered before asked");
        let ts1 = ts.request(2_000);
        assert!(
            ts.on_answer(1, ts1, 2_000 + 2 * MAX_RTT_NS).is_none(),
            "too slow"
        );
        let ts1 = ts.request(3_000);
        assert!(ts.on_answer(i64::MIN, ts1, 4_000).is_none(), "overflow");
        assert!(ts.on_answer(1, ts1, 4_000).is_none(), "answered twice");
        assert_eq!(ts.best(), None);
        assert_eq!(ts.unmatched, 2);
    }

    #[test]
    fn unanswered_requests_do_not_pile_up() {
        let mut ts = TimeSync::default();
        for i in 0..1000 {
            ts.request(i);
        }
        assert_eq!(ts.pending.len(), PENDING);
    }
}
