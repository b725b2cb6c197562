//! Leg execution: turns the planner's legs into velocity setpoints, from the position
//! estimate. Pure (no IO, no clock): the control loop calls it at the setpoint rate.
//!
//! * A **follow** leg is flown localized along its waypoints (the camera sees mapped ground
//!   all along); at its end the planner is asked again, from that map position (or, for a
//!   committed launch, the planned shortcut starts at once).
//! * A **shortcut** is flown along its direction *in the estimate's frame*: that is what the
//!   drift bound is about (the true track is within alpha of it). It ends at the first
//!   relocalization once the vehicle has left its start ([`ExecutorConfig::leave_m`]) that
//!   is on the mapped path (within [`JOIN_M`]) or near the line's first crossing (a camera
//!   relocalizes from a footprint away: a fix beside the path before that only corrects the
//!   estimate, see [`Executor::on_fix`]); the fix is snapped onto the mapped path and the
//!   planner asked again from there.
//! * A shortcut longer than the map's far bound without a fix means the guarantee failed
//!   (the estimator broke its drift bound): a [`Progress::Fault`], and the daemon hands back.
//! * With GPS back mid-homing (`on_gps_recovery = "finish"`), the vehicle is localized
//!   everywhere and flies straight home.
//!
//! Frame: home ENU, metres; the setpoint's vertical part is "up".

use super::estimator::nearest_on_map;
use crate::planner::flight::first_crossing;
use crate::planner::geom::project_on_segment;
use crate::planner::{
    DriftBound, EnuM, Leg, MappedPath, PathPos, PlanError, Step, Strategy, UnitDir,
};
use std::sync::Arc;

/// Tunables.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExecutorConfig {
    /// Horizontal speed, m/s.
    pub speed_m_s: f64,
    /// Homing height above home, metres.
    pub altitude_m: f64,
    /// Planner strategy.
    pub strategy: Strategy,
    /// Drift bound.
    pub drift: DriftBound,
    /// A follow waypoint (not the last) counts as passed within this, metres.
    pub waypoint_accept_m: f64,
    /// Home (the last waypoint) counts as reached within this, metres.
    pub arrive_m: f64,
    /// A shortcut ends at a fix only after this much flown on it, metres.
    pub leave_m: f64,
    /// Climb/descent gain, 1/s.
    pub alt_gain_1_s: f64,
    /// Gain steering back onto a shortcut's line, 1/s.
    pub line_gain_1_s: f64,
    /// Vertical speed limit, m/s.
    pub max_vz_m_s: f64,
}

/// The closest point to `p` on the segment `a`-`b` and its parameter in [0, 1].
fn closest_on_segment(a: EnuM, b: EnuM, p: EnuM) -> (EnuM, f64) {
    let ab = b - a;
    let len2 = ab.dot(ab);
    if len2 < 1e-12 {
        return (a, 1.0);
    }
    let t = ((p - a).dot(ab) / len2).clamp(0.0, 1.0);
    (a + ab * t, t)
}

/// The segment of the path `start, waypoints...` the vehicle at `pos` follows now, by the
/// index of the waypoint ending it: the nearest of the next few segments from `next` on,
/// never one behind (a path that comes back near itself is followed in order).
fn nearest_segment_ahead(start: EnuM, waypoints: &[EnuM], next: usize, pos: EnuM) -> usize {
    const AHEAD: usize = 4;
    let mut best = (next, f64::INFINITY);
    for j in next..waypoints.len().min(next + AHEAD) {
        let a = if j == 0 { start } else { waypoints[j - 1] };
        let (q, _) = closest_on_segment(a, waypoints[j], pos);
        let d = q.dist(pos);
        // On a tie (the vehicle beyond a segment's end is as near to the next one) the
        // later segment.
        if d <= best.1 + 1e-9 {
            best = (j, d);
        }
    }
    best.0
}

/// A fix farther than this from the map point it is snapped to (metres) first flies to that
/// point before a shortcut starts there.
pub const JOIN_M: f64 = 3.0;

/// A shortcut whose estimate passes its line's crossing with no fix at all on the leg ends
/// there (planned from the crossing, as if a fix had come) while the drift bound puts the
/// truth within this of the estimate, metres (the chord 2 sin(alpha / 2) x the distance
/// flown on the leg: 57 m of leg at alpha = 10 deg). The camera's footprint at the homing
/// height is 45 m or more, so the next leg, along the mapped path, still flies over the ground
/// it mapped. Beyond it the leg flies on to its bound as before.
const UNFIXED_CROSSING_MAX_ERR_M: f64 = 10.0;

/// A mapped segment within this of a shortcut's origin (metres) is one the leg started on.
const START_SEGMENT_M: f64 = 0.5;

/// A mapped segment whose ends are within this of the line of the origin's segment (metres)
/// is part of the same straight edge (keyframes every few metres along a straight flight).
const ON_LINE_M: f64 = 1.5;

/// A setpoint: horizontal velocity (ENU) and vertical speed (up), m/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// East, north, m/s.
    pub vel_m_s: EnuM,
    /// Up, m/s.
    pub up_m_s: f64,
}

/// The leg being flown.
#[derive(Debug, Clone, PartialEq)]
pub enum ActiveLeg {
    /// Along mapped waypoints; `then` is a committed shortcut from the end. Flown by pure
    /// pursuit of the polyline `start, waypoints...` (see [`Executor::pursue`]).
    Follow {
        /// Where the leg began (the vehicle, by the estimate).
        start: EnuM,
        /// The waypoints.
        waypoints: Vec<EnuM>,
        /// Index of the waypoint that ends the segment being followed.
        next: usize,
        /// End position on the map.
        end: PathPos,
        /// Committed shortcut after it.
        then: Option<UnitDir>,
    },
    /// A direction through unmapped area, flown as the line from where it was planned.
    Shortcut {
        /// Where it was planned (the line's origin), estimate frame.
        origin: EnuM,
        /// The mapped segment the origin lies on.
        origin_seg: usize,
        /// Direction in the estimate's frame.
        direction: UnitDir,
        /// Flown on this leg, metres.
        flown_m: f64,
        /// Fault beyond this, metres.
        max_m: f64,
        /// A fix ends the leg only after this much flown, metres.
        leave_m: f64,
        /// Where the line from `origin` along `direction` (no heading error) first crosses
        /// the mapped path, metres along it; 0 when it crosses none (every fix past
        /// `leave_m` then ends the leg). A fix farther than [`JOIN_M`] from the map ends
        /// the leg only from [`JOIN_M`] before this on (see [`Executor::on_fix`]).
        cross_m: f64,
        /// The last fix that did not end the leg because it came beside the path short of
        /// the crossing. Flown past the crossing with no fix ending the leg, the leg ends
        /// there: the next leg planned from the crossing (from this fix if the line has no
        /// crossing), flown from where the vehicle is.
        deferred: Option<EnuM>,
    },
    /// GPS is back: straight home.
    Direct,
    /// At home: hold there.
    Home,
}

impl ActiveLeg {
    /// Short name for reports.
    pub fn kind(&self) -> &'static str {
        match self {
            ActiveLeg::Follow { .. } => "follow",
            ActiveLeg::Shortcut { .. } => "shortcut",
            ActiveLeg::Direct => "direct (GPS)",
            ActiveLeg::Home => "home",
        }
    }
}

/// What happened in a step, for the operator and the flight record.
#[derive(Debug, Clone, PartialEq)]
pub enum Progress {
    /// A new leg started (`case`: the planner's case name, or why).
    Leg {
        /// The leg kind.
        kind: &'static str,
        /// The planner's case (or "committed", "gps").
        case: &'static str,
        /// Shortcut direction, if any.
        direction: Option<UnitDir>,
        /// Where it was planned from.
        from: EnuM,
    },
    /// Home reached.
    Arrived,
    /// The leg cannot go on (the message says why); the daemon must hand back.
    Fault(String),
}

/// A planner question taken off the control loop ([`Executor::offload_plans`]): run it
/// anywhere ([`PlanJob::run`], it only reads its own copy of the map) and give the answer
/// back with [`Executor::planned`].
#[derive(Debug, Clone)]
pub struct PlanJob {
    /// Which question this is (an answer to an older one is ignored).
    pub id: u64,
    map: Arc<MappedPath>,
    pos: PathPos,
    from: EnuM,
    strategy: Strategy,
    drift: DriftBound,
    arrive_m: f64,
}

/// The planner's answer to a [`PlanJob`].
#[derive(Debug, Clone)]
pub struct PlanAnswer {
    /// The question's id.
    pub id: u64,
    pos: PathPos,
    from: EnuM,
    step: Result<Option<Step>, PlanError>,
    /// Time the planner took, seconds.
    pub took_s: f64,
}

impl PlanJob {
    /// Asks the planner (the slow part: seconds on a huge map).
    pub fn run(self) -> PlanAnswer {
        let t = std::time::Instant::now();
        let step = answer(
            &self.map,
            self.strategy,
            self.drift,
            self.arrive_m,
            &self.pos,
        );
        PlanAnswer {
            id: self.id,
            pos: self.pos,
            from: self.from,
            step,
            took_s: t.elapsed().as_secs_f64(),
        }
    }
}

/// The planner's step from `pos`, or `None` when the map position is home.
fn answer(
    map: &MappedPath,
    strategy: Strategy,
    drift: DriftBound,
    arrive_m: f64,
    pos: &PathPos,
) -> Result<Option<Step>, PlanError> {
    if pos.pos.dist(map.goal()) <= arrive_m {
        return Ok(None);
    }
    Ok(Some(strategy.step(map, pos, drift)?).filter(|s| !matches!(s.leg, Leg::Arrived)))
}

/// The executor.
#[derive(Debug, Clone)]
pub struct Executor {
    cfg: ExecutorConfig,
    map: Arc<MappedPath>,
    leg: ActiveLeg,
    last_pos: Option<EnuM>,
    /// Distance flown while homing (by the estimate), metres.
    pub flown_m: f64,
    /// Plans asked for.
    pub plans: usize,
    /// Planner questions are handed out ([`Executor::take_plan_job`]) instead of answered
    /// in the step.
    offload: bool,
    /// The question handed out and not answered yet.
    pending: Option<u64>,
    /// The question not taken yet.
    job: Option<PlanJob>,
}

impl Executor {
    /// Plans the first leg from the GPS-loss point `at` (joined to the map's last point, as
    /// the paper's model has it). `points`: home first.
    pub fn start(
        cfg: ExecutorConfig,
        points: Vec<EnuM>,
        at: EnuM,
    ) -> Result<(Self, Vec<Progress>), PlanError> {
        let (map, pos) = MappedPath::with_gps_loss_point(points, at)?;
        let mut ex = Self {
            cfg,
            map: Arc::new(map),
            leg: ActiveLeg::Home,
            last_pos: Some(at),
            flown_m: 0.0,
            plans: 0,
            offload: false,
            pending: None,
            job: None,
        };
        let mut out = Vec::new();
        ex.plan(&pos, at, &mut out)?;
        Ok((ex, out))
    }

    /// The map in use (with the GPS-loss point).
    pub fn map(&self) -> &MappedPath {
        &self.map
    }

    /// The leg being flown.
    pub fn leg(&self) -> &ActiveLeg {
        &self.leg
    }

    /// From now on, the planner is not asked in [`Executor::step`] / [`Executor::on_fix`]
    /// (which run on the control loop): the question is handed out by
    /// [`Executor::take_plan_job`], and the leg being flown goes on (a shortcut along its
    /// line; a follow leg stopping at its end) until [`Executor::planned`] brings the answer.
    pub fn offload_plans(&mut self) {
        self.offload = true;
    }

    /// The planner question to run off the loop, if one was asked since the last call.
    pub fn take_plan_job(&mut self) -> Option<PlanJob> {
        self.job.take()
    }

    /// Whether a planner question is out.
    pub fn planning(&self) -> bool {
        self.pending.is_some()
    }

    /// The answer to a [`PlanJob`]: the next leg. An answer to a question that is no longer
    /// open (the homing moved on: GPS back, a fault) is ignored.
    pub fn planned(&mut self, a: PlanAnswer) -> Vec<Progress> {
        let mut out = Vec::new();
        if self.pending != Some(a.id) {
            return out;
        }
        self.pending = None;
        if matches!(self.leg, ActiveLeg::Direct | ActiveLeg::Home) {
            return out;
        }
        match a.step {
            Ok(step) => self.apply(step, &a.pos, a.from, &mut out),
            Err(e) => out.push(Progress::Fault(format!("planner: {e}"))),
        }
        out
    }

    fn plan(
        &mut self,
        pos: &PathPos,
        from: EnuM,
        out: &mut Vec<Progress>,
    ) -> Result<(), PlanError> {
        if self.offload {
            if self.pending.is_none() {
                self.plans += 1;
                let id = self.plans as u64;
                self.pending = Some(id);
                self.job = Some(PlanJob {
                    id,
                    map: Arc::clone(&self.map),
                    pos: *pos,
                    from,
                    strategy: self.cfg.strategy,
                    drift: self.cfg.drift,
                    arrive_m: self.cfg.arrive_m,
                });
            }
            return Ok(());
        }
        self.plans += 1;
        let step = answer(
            &self.map,
            self.cfg.strategy,
            self.cfg.drift,
            self.cfg.arrive_m,
            pos,
        )?;
        self.apply(step, pos, from, out);
        Ok(())
    }

    fn apply(&mut self, step: Option<Step>, pos: &PathPos, from: EnuM, out: &mut Vec<Progress>) {
        let goal = self.map.goal();
        let Some(step) = step.filter(|s| !matches!(s.leg, Leg::Arrived)) else {
            // The map point is home; the vehicle may not be (a camera fix comes up to a
            // footprint away from the path it recognised): the last metres straight.
            if from.dist(goal) <= self.cfg.arrive_m {
                self.leg = ActiveLeg::Home;
                out.push(Progress::Arrived);
            } else {
                self.leg = ActiveLeg::Direct;
                out.push(Progress::Leg {
                    kind: "direct (home in sight)",
                    case: "fix",
                    direction: None,
                    from,
                });
            }
            return;
        };
        let case = step.case.name();
        match step.leg {
            Leg::Arrived => {} // filtered above
            Leg::Follow { waypoints, end } => {
                self.leg = ActiveLeg::Follow {
                    start: from,
                    waypoints,
                    next: 0,
                    end,
                    then: step.then,
                };
                out.push(Progress::Leg {
                    kind: "follow",
                    case,
                    direction: None,
                    from,
                });
            }
            Leg::Shortcut { direction } if from.dist(pos.pos) > JOIN_M => {
                // The planner's cone starts at the map point, not where the fix found the
                // vehicle (up to a footprint away): fly there first, then the shortcut.
                self.leg = ActiveLeg::Follow {
                    start: from,
                    waypoints: vec![pos.pos],
                    next: 0,
                    end: *pos,
                    then: Some(direction),
                };
                out.push(Progress::Leg {
                    kind: "join",
                    case,
                    direction: Some(direction),
                    from,
                });
            }
            Leg::Shortcut { direction } => {
                self.start_shortcut(direction, pos, case, out);
            }
        }
    }

    fn start_shortcut(
        &mut self,
        direction: UnitDir,
        at: &PathPos,
        case: &'static str,
        out: &mut Vec<Progress>,
    ) {
        let from = at.pos;
        // Fixes near the start are the mapped ground the leg leaves: a fix ends the leg only
        // after leave_m, or half the shortest crossing distance over the drift extremes when
        // the leg is shorter than that.
        let a = self.cfg.drift.alpha_rad();
        let shortest_m = [-a, 0.0, a]
            .iter()
            .filter_map(|&e| first_crossing(&self.map, at, direction.rotated(e)).map(|c| c.dist_m))
            .fold(f64::INFINITY, f64::min);
        let leave_m = self.cfg.leave_m.min(0.5 * shortest_m);
        let cross_m = first_crossing(&self.map, at, direction).map_or(0.0, |c| c.dist_m);
        // The crossing is certain before the ray leaves the map's bounding box; beyond that
        // (with a margin for the turn onto the line), something broke the drift bound.
        let max_m = self.map.reach_from(from) + 2.0 * self.cfg.leave_m + 20.0;
        self.leg = ActiveLeg::Shortcut {
            origin: from,
            origin_seg: at.seg,
            direction,
            flown_m: 0.0,
            max_m,
            leave_m,
            cross_m,
            deferred: None,
        };
        out.push(Progress::Leg {
            kind: "shortcut",
            case,
            direction: Some(direction),
            from,
        });
    }

    /// A relocalization at `fix`: ends a shortcut that has left its start (and plans the
    /// next leg from the fix, snapped onto the map). Otherwise nothing to do.
    ///
    /// A camera relocalizes up to a footprint away from the mapped ground it recognises:
    /// a fix farther than [`JOIN_M`] from the map, before the shortcut's line reaches its
    /// crossing, does not end the leg (issue 15): the fix corrects the estimate and the
    /// vehicle flies on along the committed line to the crossing the planner counted on.
    /// Ending it there and snapping the fix onto the map flew a join leg *back* to the
    /// snapped point (up to 19 m, often nearly reversing) before the next shortcut, which
    /// mostly went on the way the vehicle was already flying. Except when the snapped
    /// point is home: then the last metres straight.
    pub fn on_fix(&mut self, fix: EnuM) -> Vec<Progress> {
        let mut out = Vec::new();
        if !fix.is_finite() {
            return out; // refused at the daemon's boundary already; never planned from
        }
        if let ActiveLeg::Shortcut {
            origin,
            origin_seg,
            direction,
            flown_m,
            leave_m,
            cross_m,
            ..
        } = self.leg
            && flown_m >= leave_m
        {
            let (seg, q, _) = nearest_on_map(&self.map, fix);
            if self.left_behind(origin, origin_seg, seg) {
                // The camera still sees the ground the leg left: the fix corrects the
                // estimate, the leg goes on.
                return out;
            }
            let along_m = (fix - origin).dot(direction.scaled(1.0));
            if fix.dist(q) > JOIN_M
                && along_m < cross_m - JOIN_M
                && q.dist(self.map.goal()) > self.cfg.arrive_m
            {
                // Beside the path, short of the crossing: the leg goes on to it.
                if let ActiveLeg::Shortcut { deferred, .. } = &mut self.leg {
                    *deferred = Some(fix);
                }
                return out;
            }
            self.end_at_fix(seg, q, fix, &mut out);
        }
        out
    }

    /// Ends a shortcut at a fix snapped to `q` on segment `seg`: the next leg planned from
    /// there, flown from `from`.
    fn end_at_fix(&mut self, seg: usize, q: EnuM, from: EnuM, out: &mut Vec<Progress>) {
        match self.map.locate_on_edge(seg, q) {
            Ok(pos) => {
                if let Err(e) = self.plan(&pos, from, out) {
                    out.push(Progress::Fault(format!("planner: {e}")));
                }
            }
            Err(e) => out.push(Progress::Fault(format!("snapping the fix: {e}"))),
        }
    }

    /// Whether mapped segment `seg` is ground a shortcut from `origin` (on segment
    /// `origin_seg`) has left and cannot cross again: a segment through the origin, or one
    /// lying on the straight line of the origin's segment (a straight leg leaves that line
    /// once, at the origin). A camera sees mapped ground well before and after crossing it,
    /// so fixes next to such segments come for a while after every start.
    fn left_behind(&self, origin: EnuM, origin_seg: usize, seg: usize) -> bool {
        let pts = self.map.points();
        let Some(w) = pts.get(seg..seg + 2) else {
            return false;
        };
        if project_on_segment(origin, w[0], w[1]).0.dist(origin) <= START_SEGMENT_M {
            return true;
        }
        let Some(o) = pts.get(origin_seg..origin_seg + 2) else {
            return false;
        };
        let along = o[1] - o[0];
        let len = along.norm();
        if len < 1e-9 {
            return false;
        }
        let off_line = |p: EnuM| {
            let d = p - origin;
            (d.x * along.y - d.y * along.x).abs() / len
        };
        off_line(w[0]) <= ON_LINE_M && off_line(w[1]) <= ON_LINE_M
    }

    /// GPS is back and homing goes on: straight home from here.
    pub fn gps_back(&mut self) -> Vec<Progress> {
        if self.leg == ActiveLeg::Home {
            return Vec::new();
        }
        // Whatever the planner was asked is moot now.
        self.pending = None;
        self.job = None;
        self.leg = ActiveLeg::Direct;
        vec![Progress::Leg {
            kind: "direct (GPS)",
            case: "gps",
            direction: None,
            from: self.last_pos.unwrap_or(EnuM::new(0.0, 0.0)),
        }]
    }

    fn vertical(&self, alt_up_m: f64) -> f64 {
        (self.cfg.alt_gain_1_s * (self.cfg.altitude_m - alt_up_m))
            .clamp(-self.cfg.max_vz_m_s, self.cfg.max_vz_m_s)
    }

    fn towards(&self, pos: EnuM, target: EnuM, slow_down: bool) -> EnuM {
        let d = target - pos;
        let dist = d.norm();
        if dist < 1e-6 {
            return EnuM::new(0.0, 0.0);
        }
        let speed = if slow_down {
            self.cfg.speed_m_s.min(0.6 * dist)
        } else {
            self.cfg.speed_m_s
        };
        d * (speed / dist)
    }

    /// Pure pursuit of the polyline `start, waypoints...` from its segment ending at
    /// `waypoints[next]`: towards the point [`Self::lookahead_m`] further along the path
    /// than the vehicle's projection on it, slowing down for the end. A copter's velocity
    /// loop turns with a lag of seconds (ArduCopter's GUIDED shapes velocity changes by its
    /// acceleration and jerk limits: a reversal at 6 m/s takes about 5 s, measured on
    /// ArduCopter SITL): aiming at the waypoints themselves, 5 m apart with a 3 m acceptance
    /// circle, made it overshoot, turn back and circle them for minutes.
    fn pursue(&self, pos: EnuM, start: EnuM, waypoints: &[EnuM], next: usize) -> EnuM {
        let Some(&last) = waypoints.last() else {
            return EnuM::new(0.0, 0.0);
        };
        let next = next.min(waypoints.len() - 1);
        let from = if next == 0 {
            start
        } else {
            waypoints[next - 1]
        };
        let (proj, _) = closest_on_segment(from, waypoints[next], pos);
        // Walk the look-ahead distance along the path from the projection.
        let mut left_m = self.lookahead_m();
        let mut target = last;
        let mut at = proj;
        let mut remaining_m = 0.0;
        for &w in &waypoints[next..] {
            let seg = at.dist(w);
            if left_m > 0.0 && seg >= left_m {
                target = at + (w - at) * (left_m / seg);
            }
            if left_m > 0.0 {
                left_m -= seg;
            }
            remaining_m += seg;
            at = w;
        }
        let d = target - pos;
        let dist = d.norm();
        if dist < 1e-6 {
            return EnuM::new(0.0, 0.0);
        }
        // Slow down for the end of the path (the vehicle's distance to it along the path).
        let to_end_m = remaining_m + pos.dist(proj);
        let speed = self.cfg.speed_m_s.min(0.6 * to_end_m);
        d * (speed / dist)
    }

    /// How far ahead along a followed path the vehicle aims, metres: two seconds of flight,
    /// at least 8 m.
    fn lookahead_m(&self) -> f64 {
        (2.0 * self.cfg.speed_m_s).max(8.0)
    }

    /// Velocity along the line `origin + t * dir`, steering back onto it: the vehicle turns
    /// and brakes when a leg starts, and the drift bound is about the line, not about a
    /// direction flown from wherever the turn ended.
    fn along_line(&self, pos: EnuM, origin: EnuM, dir: UnitDir) -> EnuM {
        let off = pos - origin;
        let left = EnuM::new(-dir.y, dir.x);
        let cross_m = off.dot(left);
        let speed = self.cfg.speed_m_s;
        let correction = (-self.cfg.line_gain_1_s * cross_m).clamp(-0.8 * speed, 0.8 * speed);
        let along = (speed * speed - correction * correction).sqrt();
        dir.scaled(along) + left * correction
    }

    /// The setpoint for the estimate `pos` (and the height `alt_up_m` above home), with what
    /// happened on the way.
    pub fn step(&mut self, pos: EnuM, alt_up_m: f64) -> (Setpoint, Vec<Progress>) {
        let mut out = Vec::new();
        if !pos.is_finite() || !alt_up_m.is_finite() {
            // Never flown on, never added to the distance flown (a NaN there would disable
            // the fly-away guard below for good): the homing ends.
            self.leg = ActiveLeg::Home;
            out.push(Progress::Fault(format!(
                "non-finite input to the executor: position {pos:?}, height {alt_up_m}"
            )));
            let hold = Setpoint {
                vel_m_s: EnuM::new(0.0, 0.0),
                up_m_s: 0.0,
            };
            return (hold, out);
        }
        if let Some(last) = self.last_pos {
            let d = pos.dist(last);
            self.flown_m += d;
            if let ActiveLeg::Shortcut { flown_m, .. } = &mut self.leg {
                *flown_m += d;
            }
        }
        self.last_pos = Some(pos);
        let home = self.map.goal();
        // Waypoints passed, end of a follow leg: next leg.
        if let ActiveLeg::Follow {
            start,
            waypoints,
            next,
            end,
            then,
        } = &mut self.leg
        {
            *next = nearest_segment_ahead(*start, waypoints, *next, pos);
            let done = match waypoints.last() {
                None => true,
                Some(&w) => {
                    let accept = if w == home {
                        self.cfg.arrive_m
                    } else {
                        self.cfg.waypoint_accept_m
                    };
                    *next + 1 == waypoints.len() && pos.dist(w) <= accept
                }
            };
            if done {
                let (end, then) = (*end, *then);
                match then {
                    // A committed shortcut next to home could only end on home's own few
                    // metres of path, inside the leg's leave distance where fixes do not
                    // count: the last metres straight instead.
                    Some(_) if end.pos.dist(home) <= self.cfg.leave_m => {
                        self.leg = ActiveLeg::Direct;
                        out.push(Progress::Leg {
                            kind: "direct (home in sight)",
                            case: "committed",
                            direction: None,
                            from: pos,
                        });
                    }
                    Some(dir) => self.start_shortcut(dir, &end, "committed", &mut out),
                    None => {
                        if let Err(e) = self.plan(&end, end.pos, &mut out) {
                            out.push(Progress::Fault(format!("planner: {e}")));
                        }
                    }
                }
            }
        }
        // Past the crossing with no fix that ended the leg, after one that was let go beside
        // the path: the leg ends at that one (the camera may not relocalize over the
        // crossing itself), planned from here.
        if let ActiveLeg::Shortcut {
            origin,
            origin_seg,
            direction,
            cross_m,
            deferred: Some(fix),
            ..
        } = self.leg
            && (pos - origin).dot(direction.scaled(1.0)) >= cross_m + JOIN_M
        {
            if let ActiveLeg::Shortcut { deferred, .. } = &mut self.leg {
                *deferred = None;
            }
            // Planned from the crossing (the estimate, corrected by that fix a few tens of
            // metres back, is there); from the fix itself if the line has none.
            let at = PathPos {
                pos: origin,
                seg: origin_seg,
            };
            match first_crossing(&self.map, &at, direction) {
                Some(c) => {
                    if let Err(e) = self.plan(&c.at, pos, &mut out) {
                        out.push(Progress::Fault(format!("planner: {e}")));
                    }
                }
                None => {
                    let (seg, q, _) = nearest_on_map(&self.map, fix);
                    self.end_at_fix(seg, q, pos, &mut out);
                }
            }
        }
        // Past the crossing with no fix on the leg at all (the camera did not relocalize over
        // it: a changed light, ground it matches poorly): the leg ends at the crossing, the
        // estimate's own, planned from there, while the drift bound keeps the truth near it.
        // Flying on, the leg left the map behind: on the SITL hard world (orbit mission, the
        // sun moved) a shortcut that crossed the take-off leg 22 m short of home, its estimate
        // within 1 m of the truth, flew past home to its 109 m bound and landed 69 m away.
        if let ActiveLeg::Shortcut {
            origin,
            origin_seg,
            direction,
            cross_m,
            flown_m,
            deferred: None,
            ..
        } = self.leg
            && cross_m > 0.0
            && (pos - origin).dot(direction.scaled(1.0)) >= cross_m + JOIN_M
            && 2.0 * (0.5 * self.cfg.drift.alpha_rad()).sin() * flown_m
                <= UNFIXED_CROSSING_MAX_ERR_M
        {
            let at = PathPos {
                pos: origin,
                seg: origin_seg,
            };
            if let Some(c) = first_crossing(&self.map, &at, direction)
                && let Err(e) = self.plan(&c.at, pos, &mut out)
            {
                out.push(Progress::Fault(format!("planner: {e}")));
            }
        }
        // Trips on NaN too.
        if let ActiveLeg::Shortcut { flown_m, max_m, .. } = self.leg
            && (flown_m.is_nan() || flown_m > max_m)
        {
            out.push(Progress::Fault(format!(
                "shortcut flown {flown_m:.0} m without crossing the mapped path (bound {max_m:.0} m): the drift bound was broken"
            )));
            self.leg = ActiveLeg::Home;
        }
        if self.leg == ActiveLeg::Direct && pos.dist(home) <= self.cfg.arrive_m {
            self.leg = ActiveLeg::Home;
            out.push(Progress::Arrived);
        }
        let vel = match &self.leg {
            ActiveLeg::Follow {
                start,
                waypoints,
                next,
                ..
            } => self.pursue(pos, *start, waypoints, *next),
            ActiveLeg::Shortcut {
                origin, direction, ..
            } => self.along_line(pos, *origin, *direction),
            ActiveLeg::Direct | ActiveLeg::Home => self.towards(pos, home, true),
        };
        (
            Setpoint {
                vel_m_s: vel,
                up_m_s: self.vertical(alt_up_m),
            },
            out,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ExecutorConfig {
        ExecutorConfig {
            speed_m_s: 5.0,
            altitude_m: 30.0,
            strategy: Strategy::Paper,
            drift: DriftBound::from_deg(10.0).unwrap(),
            waypoint_accept_m: 2.0,
            arrive_m: 1.0,
            leave_m: 5.0,
            alt_gain_1_s: 0.5,
            line_gain_1_s: 0.5,
            max_vz_m_s: 1.5,
        }
    }

    /// Flies the executor with a perfect estimate and a constant heading error `err_rad`
    /// on shortcuts (the true track turned from the commanded one); a fix when the true
    /// track crosses the map. Returns the legs and the final position.
    fn fly(points: Vec<EnuM>, at: EnuM, err_rad: f64) -> (Vec<Progress>, EnuM, Executor) {
        fly_planning(points, at, err_rad, None)
    }

    /// [`fly`], with the planner off the loop when `plan_delay` says after how many steps
    /// its answers come back.
    fn fly_planning(
        points: Vec<EnuM>,
        at: EnuM,
        err_rad: f64,
        plan_delay: Option<usize>,
    ) -> (Vec<Progress>, EnuM, Executor) {
        let (mut ex, mut log) = Executor::start(cfg(), points.clone(), at).unwrap();
        if plan_delay.is_some() {
            ex.offload_plans();
        }
        let mut running: Option<(usize, PlanJob)> = None;
        let mut truth = at;
        let mut est = at;
        let dt = 0.05;
        for _ in 0..20_000 {
            if let Some(job) = ex.take_plan_job() {
                assert!(running.is_none(), "a second question while one is out");
                running = Some((0, job));
            }
            if let (Some((waited, _)), Some(delay)) = (&mut running, plan_delay) {
                *waited += 1;
                if *waited > delay {
                    let (_, job) = running.take().unwrap();
                    log.extend(ex.planned(job.run()));
                }
            }
            let (sp, p) = ex.step(est, 30.0);
            log.extend(p.clone());
            if log
                .iter()
                .any(|p| matches!(p, Progress::Arrived | Progress::Fault(_)))
            {
                break;
            }
            let shortcut = matches!(ex.leg(), ActiveLeg::Shortcut { .. });
            let v = if shortcut {
                let (s, c) = (-err_rad).sin_cos();
                EnuM::new(
                    c * sp.vel_m_s.x - s * sp.vel_m_s.y,
                    s * sp.vel_m_s.x + c * sp.vel_m_s.y,
                )
            } else {
                sp.vel_m_s
            };
            let next = truth + v * dt;
            est = est + sp.vel_m_s * dt;
            if shortcut {
                // A fix when the true step crosses a mapped segment.
                let crosses = ex.map().points().windows(2).any(|w| {
                    let o = crate::planner::geom::orient;
                    o(w[0], w[1], truth) * o(w[0], w[1], next) < 0.0
                        && o(truth, next, w[0]) * o(truth, next, w[1]) < 0.0
                });
                truth = next;
                if crosses {
                    est = truth;
                    log.extend(ex.on_fix(truth));
                }
            } else {
                truth = next;
                est = truth;
            }
        }
        (log, truth, ex)
    }

    #[test]
    fn with_the_planner_off_the_loop_the_same_legs_come_home() {
        // The L of the drift-extremes test, answers 0.5 s late: the leg goes on meanwhile,
        // one question at a time, and the same kinds of legs bring it home.
        let pts = vec![
            EnuM::new(0.0, 0.0),
            EnuM::new(0.0, 100.0),
            EnuM::new(-100.0, 100.0),
        ];
        let at = EnuM::new(-100.0, 100.0);
        for (err_deg, delay) in [(-10.0_f64, 1), (0.0, 1), (10.0, 1), (-10.0, 10), (10.0, 10)] {
            let e = err_deg.to_radians();
            let (inline, truth_inline, ex_inline) = fly_planning(pts.clone(), at, e, None);
            let (late, truth, ex) = fly_planning(pts.clone(), at, e, Some(delay));
            assert!(late.contains(&Progress::Arrived), "{err_deg}: {late:?}");
            if delay == 1 {
                // The usual case: the answer by the next control tick; as good as inline.
                assert!(
                    truth.norm() <= 1.0,
                    "{err_deg}: {truth:?} (inline {truth_inline:?})"
                );
            }
            // (Half a second late, the model's estimate drifts on along the shortcut flown
            // meanwhile, with no fix until the next crossing: metres off, by the model.)
            let kinds = |log: &[Progress]| {
                log.iter()
                    .filter_map(|p| match p {
                        Progress::Leg { kind, .. } => Some(*kind),
                        _ => None,
                    })
                    .collect::<Vec<_>>()
            };
            assert_eq!(kinds(&late), kinds(&inline), "{err_deg}");
            assert!(!ex.planning());
            // Flying on while the planner thinks costs at most a few metres.
            assert!(
                ex.flown_m <= ex_inline.flown_m + 10.0,
                "{err_deg}: {} vs {}",
                ex.flown_m,
                ex_inline.flown_m
            );
        }
    }

    #[test]
    fn an_answer_to_a_question_no_longer_open_is_ignored() {
        let pts = vec![
            EnuM::new(0.0, 0.0),
            EnuM::new(0.0, 100.0),
            EnuM::new(-100.0, 100.0),
        ];
        let (mut ex, _) = Executor::start(cfg(), pts, EnuM::new(-100.0, 100.0)).unwrap();
        ex.offload_plans();
        // Fly the first leg to its end so that a question goes out.
        let mut pos = EnuM::new(-100.0, 100.0);
        let mut job = None;
        for _ in 0..10_000 {
            let (sp, _) = ex.step(pos, 30.0);
            pos = pos + sp.vel_m_s * 0.05;
            if let Some(j) = ex.take_plan_job() {
                job = Some(j);
                break;
            }
            if let ActiveLeg::Shortcut { .. } = ex.leg() {
                // A shortcut ends at a fix: give one on the first leg of the map.
                let _ = ex.on_fix(EnuM::new(0.0, pos.y.min(100.0)));
            }
        }
        let job = job.expect("a planner question");
        assert!(ex.planning());
        // GPS comes back before the answer: the answer must not take over again.
        ex.gps_back();
        let before = ex.leg().clone();
        assert!(ex.planned(job.run()).is_empty());
        assert_eq!(ex.leg(), &before);
    }

    #[test]
    fn follow_legs_reach_home() {
        // A straight map: the planner follows it home (direct case) or shortcuts along it.
        let pts = vec![EnuM::new(0.0, 0.0), EnuM::new(0.0, 50.0)];
        let (log, truth, _) = fly(pts, EnuM::new(0.0, 60.0), 0.0);
        assert!(log.contains(&Progress::Arrived), "{log:?}");
        assert!(truth.norm() <= 1.0, "{truth:?}");
    }

    #[test]
    fn shortcuts_at_the_drift_extremes_come_home() {
        // An L: north 100 m, then west 100 m; GPS lost at the end.
        let pts = vec![
            EnuM::new(0.0, 0.0),
            EnuM::new(0.0, 100.0),
            EnuM::new(-100.0, 100.0),
        ];
        for err_deg in [-10.0f64, -5.0, 0.0, 5.0, 10.0] {
            let (log, truth, ex) = fly(pts.clone(), EnuM::new(-100.0, 100.0), err_deg.to_radians());
            assert!(log.contains(&Progress::Arrived), "{err_deg}: {log:?}");
            assert!(truth.norm() <= 1.0, "{err_deg}: {truth:?}");
            assert!(
                log.iter().any(|p| matches!(
                    p,
                    Progress::Leg {
                        kind: "shortcut",
                        ..
                    }
                )),
                "{err_deg}: {log:?}"
            );
            // Shorter than retracing (200 m).
            assert!(ex.flown_m < 195.0, "{err_deg}: flown {}", ex.flown_m);
        }
    }

    #[test]
    fn a_shortcut_without_crossing_is_a_fault_not_a_fly_away() {
        let pts = vec![
            EnuM::new(0.0, 0.0),
            EnuM::new(0.0, 100.0),
            EnuM::new(-100.0, 100.0),
        ];
        // 60 degrees of heading error: far beyond alpha, so the crossing can be missed.
        let (log, _, _) = fly(pts, EnuM::new(-100.0, 100.0), 60f64.to_radians());
        assert!(
            log.iter()
                .any(|p| matches!(p, Progress::Fault(m) if m.contains("drift bound"))),
            "{log:?}"
        );
    }

    fn the_l() -> Vec<EnuM> {
        vec![
            EnuM::new(0.0, 0.0),
            EnuM::new(0.0, 100.0),
            EnuM::new(-100.0, 100.0),
        ]
    }

    /// Starts at the map's far end and flies the first shortcut for 10 m.
    fn on_a_shortcut_of(pts: Vec<EnuM>) -> (Executor, EnuM) {
        let start = *pts.last().unwrap();
        let (mut ex, log) = Executor::start(cfg(), pts, start).unwrap();
        assert!(
            log.iter().any(|p| matches!(
                p,
                Progress::Leg {
                    kind: "shortcut",
                    ..
                }
            )),
            "{log:?}"
        );
        let mut est = start;
        for _ in 0..40 {
            let (sp, _) = ex.step(est, 30.0);
            est = est + sp.vel_m_s * 0.05;
        }
        (ex, est)
    }

    fn on_a_shortcut() -> (Executor, EnuM) {
        on_a_shortcut_of(the_l())
    }

    #[test]
    fn a_fix_off_the_map_next_to_home_flies_the_last_metres() {
        // A camera fix 12 m east of home: the nearest map point is home, the vehicle is not.
        let (mut ex, _) = on_a_shortcut();
        let fix = EnuM::new(12.0, 0.5);
        let p = ex.on_fix(fix);
        assert!(!p.contains(&Progress::Arrived), "{p:?}");
        assert_eq!(ex.leg(), &ActiveLeg::Direct, "{p:?}");
        let mut est = fix;
        for _ in 0..400 {
            let (sp, p) = ex.step(est, 30.0);
            if p.contains(&Progress::Arrived) {
                assert!(est.norm() <= 1.0, "{est:?}");
                return;
            }
            est = est + sp.vel_m_s * 0.05;
        }
        panic!("never arrived: {est:?}");
    }

    #[test]
    fn a_fix_next_to_the_edge_the_shortcut_left_does_not_end_it() {
        // The camera still sees the L's top edge, 8 m away: the leg goes on (it used to be
        // re-planned from the edge again and again, a few metres of progress each time).
        let (mut ex, _) = on_a_shortcut();
        let before = ex.leg().clone();
        assert!(ex.on_fix(EnuM::new(-90.0, 92.0)).is_empty());
        assert_eq!(ex.leg(), &before);
    }

    #[test]
    fn a_fix_next_to_a_densely_mapped_straight_edge_the_leg_left_does_not_end_it() {
        // Keyframes every 5 m along the top edge: the fix snaps to a segment next to the
        // origin's, on the same straight edge.
        let mut pts = vec![EnuM::new(0.0, 0.0), EnuM::new(0.0, 100.0)];
        pts.extend((1..=20).map(|k| EnuM::new(-5.0 * f64::from(k), 100.0)));
        let (mut ex, _) = on_a_shortcut_of(pts);
        let before = ex.leg().clone();
        assert!(ex.on_fix(EnuM::new(-85.0, 92.0)).is_empty());
        assert_eq!(ex.leg(), &before);
        // The other edge still ends the leg.
        assert!(!ex.on_fix(EnuM::new(-2.0, 50.0)).is_empty());
    }

    #[test]
    fn a_fix_off_the_map_joins_it_before_a_shortcut() {
        // Fixes up to 9 m off an edge the leg did not start on: whatever the planner says
        // from the snapped point, no shortcut starts away from the vehicle, and where it
        // says shortcut, the vehicle first joins the map point.
        // A U: home, north 100 m, west 100 m, south 100 m; the leg starts at its far end.
        let mut u = the_l();
        u.push(EnuM::new(-100.0, 0.0));
        let mut joins = 0;
        for x in [-90.0, -75.0, -60.0, -45.0, -30.0, -15.0] {
            for dy in [-9.0, -5.0, 5.0, 9.0] {
                let (mut ex, _) = on_a_shortcut_of(u.clone());
                let fix = EnuM::new(x, 100.0 + dy);
                for p in ex.on_fix(fix) {
                    if let Progress::Leg { kind, from, .. } = p {
                        assert!(
                            kind != "shortcut" || from.dist(fix) <= JOIN_M,
                            "{kind} from {from:?}, fix {fix:?}"
                        );
                        joins += usize::from(kind == "join");
                    }
                }
                if let ActiveLeg::Follow {
                    waypoints,
                    then: Some(_),
                    ..
                } = ex.leg()
                {
                    assert!(
                        waypoints[0].dist(EnuM::new(x, 100.0)) < 1e-6,
                        "{waypoints:?}"
                    );
                }
            }
        }
        assert!(joins > 0, "no fix needed a join: the test does not test it");
    }

    /// Flies the executor at 8 m/s with a perfect estimate and a camera that relocalizes
    /// every 0.25 s whenever mapped ground is within `footprint_m` of the vehicle (as the
    /// SITL camera does from a footprint away). Returns the legs, the final position and
    /// the executor.
    fn fly_seeing(
        points: Vec<EnuM>,
        at: EnuM,
        footprint_m: f64,
    ) -> (Vec<Progress>, EnuM, Executor) {
        let c = ExecutorConfig {
            speed_m_s: 8.0,
            strategy: Strategy::Homeward,
            waypoint_accept_m: 4.0,
            leave_m: 6.0,
            ..cfg()
        };
        let (mut ex, mut log) = Executor::start(c, points, at).unwrap();
        let mut pos = at;
        let dt = 0.05;
        for i in 0..20_000 {
            let (sp, p) = ex.step(pos, 30.0);
            log.extend(p);
            if log
                .iter()
                .any(|p| matches!(p, Progress::Arrived | Progress::Fault(_)))
            {
                break;
            }
            pos = pos + sp.vel_m_s * dt;
            if i % 5 == 0 && crate::planner::corridor::dist_to_map_m(ex.map(), pos) <= footprint_m {
                log.extend(ex.on_fix(pos));
            }
        }
        (log, pos, ex)
    }

    #[test]
    fn a_fix_beside_the_path_during_a_shortcut_flies_no_join_back() {
        // The fleet benchmark's orbit 1003 (issue 15): a 12-gon of radius 35 m, 90 m from
        // home, flown 1.25 turns, GPS lost at its end. The camera relocalizes from 15 m
        // beside the mapped path: the shortcut used to end there, the fix was snapped onto
        // the path and a join leg flew back to it (nearly reversing) before the next
        // shortcut went on the way the vehicle had been flying.
        let centre = EnuM::new(0.0, 90.0);
        let mut pts = vec![EnuM::new(0.0, 0.0)];
        pts.extend((0..=15).map(|k| {
            let a = -std::f64::consts::FRAC_PI_2 + std::f64::consts::TAU * f64::from(k) / 12.0;
            centre + EnuM::new(35.0 * a.cos(), 35.0 * a.sin())
        }));
        let at = *pts.last().unwrap();
        let straight_m = at.norm();
        let (log, end, ex) = fly_seeing(pts.clone(), at, 15.0);
        assert!(log.contains(&Progress::Arrived), "{log:?}");
        assert!(end.norm() <= 1.0, "{end:?}");
        let joins: Vec<_> = log
            .iter()
            .filter(|p| matches!(p, Progress::Leg { kind: "join", .. }))
            .collect();
        assert!(
            joins.is_empty(),
            "joins back onto the path: {joins:?}, flown {:.1} m for {straight_m:.1} m\n{log:?}",
            ex.flown_m
        );
        let ratio = ex.flown_m / straight_m;
        assert!(
            ratio <= 1.25,
            "flown {:.1} m for {straight_m:.1} m: {log:?}",
            ex.flown_m
        );
    }

    #[test]
    fn the_crossing_a_shortcut_flies_on_to_is_its_first_even_on_ground_it_leaves() {
        // The fleet benchmark's orbit 1008: the path flies an edge twice (segments 1 and 3,
        // 1 m apart, crossing at x = 30) and a shortcut leaves along it from the junction.
        // Its line crosses segment 1 0.2 m from the start: that crossing may be the very
        // barrier that makes the leg safe, so fixes beside the path end the leg from there
        // on. (Waiting for the next crossing instead, 31 m on, failed both runs of 1008:
        // the shortcut flew past the ground it was sure to cross, the camera lost the map
        // and the fault bound tripped.)
        let pts = vec![
            EnuM::new(0.0, 0.0),
            EnuM::new(0.0, 50.0),
            EnuM::new(80.0, 50.0),
            EnuM::new(80.0, 51.0),
            EnuM::new(-20.0, 49.0),
        ];
        let (mut ex, _) = Executor::start(cfg(), pts, EnuM::new(-20.0, 49.0)).unwrap();
        let origin = EnuM::new(31.0, 51.0 - 2.0 * 49.0 / 100.0);
        let dir = EnuM::new(-1.0, 0.0)
            .direction()
            .unwrap()
            .rotated(20f64.to_radians());
        let mut out = Vec::new();
        ex.start_shortcut(
            dir,
            &PathPos {
                pos: origin,
                seg: 3,
            },
            "test",
            &mut out,
        );
        let ActiveLeg::Shortcut {
            cross_m, flown_m, ..
        } = &mut ex.leg
        else {
            panic!("{:?}", ex.leg);
        };
        assert!(*cross_m < 0.5, "{cross_m}");
        *flown_m = 26.0;
        // 6.6 m beside segment 0 (nearer than any other), 7 m short of where the line
        // crosses it: ends the leg.
        let fix = origin + dir.scaled(26.0);
        assert!(fix.x > 6.0 && fix.x < 7.0 && fix.y < 42.0, "{fix:?}");
        assert!(!ex.on_fix(fix).is_empty());
    }

    #[test]
    fn a_shortcut_let_go_past_a_fix_beside_the_path_ends_past_the_crossing_without_a_fix() {
        // The SITL vision test on ArduPilot (the L): a fix 20 m beside the home edge lets
        // the shortcut go on, then the camera gives no fix over the crossing itself. The
        // leg must not fly on to the fault bound: past the crossing it ends at that fix.
        let (mut ex, _) = on_a_shortcut();
        let (origin, direction, cross_m) = shortcut_line(&ex);
        let fix = origin + direction.scaled(cross_m - 12.0);
        let off_m = crate::planner::corridor::dist_to_map_m(ex.map(), fix);
        assert!(off_m > JOIN_M, "{fix:?} {off_m}");
        assert!(ex.on_fix(fix).is_empty(), "{:?}", ex.leg);
        let mut est = fix;
        let mut ended = None;
        for _ in 0..2000 {
            let (sp, p) = ex.step(est, 30.0);
            assert!(!p.iter().any(|p| matches!(p, Progress::Fault(_))), "{p:?}");
            if p.iter().any(|p| matches!(p, Progress::Leg { .. })) {
                ended = Some(est);
                break;
            }
            est = est + sp.vel_m_s * 0.05;
        }
        ended_past_the_crossing(ended, origin, direction, cross_m);
    }

    /// The shortcut being flown: its origin, direction and crossing distance.
    fn shortcut_line(ex: &Executor) -> (EnuM, UnitDir, f64) {
        let ActiveLeg::Shortcut {
            origin,
            direction,
            cross_m,
            ..
        } = ex.leg
        else {
            panic!("not on a shortcut: {:?}", ex.leg);
        };
        (origin, direction, cross_m)
    }

    /// Where a leg ended (`None`: it did not), metres along its line from `origin`, asserted
    /// to be between `cross_m + JOIN_M` and a metre more.
    fn ended_past_the_crossing(
        ended: Option<EnuM>,
        origin: EnuM,
        direction: UnitDir,
        cross_m: f64,
    ) -> f64 {
        let at = ended.expect("the leg never ended");
        let along_m = (at - origin).dot(direction.scaled(1.0));
        assert!(
            along_m >= cross_m + JOIN_M && along_m <= cross_m + JOIN_M + 1.0,
            "ended {along_m:.1} m along, crossing at {cross_m:.1} m"
        );
        along_m
    }

    #[test]
    fn a_shortcut_past_its_crossing_with_no_fix_at_all_ends_there_while_the_bound_is_tight() {
        // As the fleet's hard-world orbit (px4 run 3, 2026-12-25): a shortcut that crosses
        // the take-off leg a few tens of metres from its start, short of home; the camera
        // relocalizes nowhere on it (the sun moved).
        let pts = vec![
            EnuM::new(0.0, 0.0),
            EnuM::new(-60.0, 0.0),
            EnuM::new(-60.0, 30.0),
            EnuM::new(-30.0, 30.0),
        ];
        let (mut ex, _) = on_a_shortcut_of(pts);
        let (origin, direction, cross_m) = shortcut_line(&ex);
        assert!(cross_m > 0.0, "a line with a crossing: {:?}", ex.leg);
        let chord = 2.0 * (0.5 * ex.cfg.drift.alpha_rad()).sin();
        let mut est = origin + direction.scaled(10.0);
        let mut log = Vec::new();
        let mut ended = None;
        for _ in 0..20_000 {
            let (sp, p) = ex.step(est, 30.0);
            assert!(!p.iter().any(|p| matches!(p, Progress::Fault(_))), "{p:?}");
            if ended.is_none() && p.iter().any(|p| matches!(p, Progress::Leg { .. })) {
                ended = Some(est);
            }
            log.extend(p.clone());
            if log.iter().any(|p| matches!(p, Progress::Arrived)) {
                break;
            }
            est = est + sp.vel_m_s * 0.05;
        }
        let along_m = ended_past_the_crossing(ended, origin, direction, cross_m);
        assert!(chord * along_m <= UNFIXED_CROSSING_MAX_ERR_M, "{along_m}");
        assert!(
            log.iter().any(|p| matches!(p, Progress::Arrived)),
            "not home: {log:?}"
        );
        assert!(est.norm() <= 1.0, "{est:?}");
        // A crossing farther out than the bound allows: the leg flies on past it, to its
        // fault bound (a fix would still end it), as before.
        let far: Vec<EnuM> = the_l().iter().map(|p| *p * 3.0).collect();
        let (mut ex, mut est) = on_a_shortcut_of(far);
        let (_, _, cross_m) = shortcut_line(&ex);
        assert!(chord * cross_m > UNFIXED_CROSSING_MAX_ERR_M, "{cross_m}");
        let mut progress = Vec::new();
        for _ in 0..20_000 {
            let (sp, p) = ex.step(est, 30.0);
            progress.extend(p);
            if !progress.is_empty() {
                break;
            }
            est = est + sp.vel_m_s * 0.05;
        }
        assert!(
            matches!(progress.as_slice(), [Progress::Fault(m)] if m.contains("drift bound")),
            "{progress:?}"
        );
    }

    #[test]
    fn a_committed_shortcut_next_to_home_is_flown_as_the_last_metres_straight() {
        // The fleet benchmark's polygon 1016: a follow leg ended 6 cm from home with a
        // committed shortcut, which flew 151 m away and failed. Now: straight home, arrived.
        let pts = vec![
            EnuM::new(0.0, 0.0),
            EnuM::new(0.0, 100.0),
            EnuM::new(-100.0, 100.0),
        ];
        let (mut ex, _) = Executor::start(cfg(), pts, EnuM::new(0.0, 40.0)).unwrap();
        let end = EnuM::new(0.05, 0.05);
        ex.leg = ActiveLeg::Follow {
            start: EnuM::new(0.0, 40.0),
            waypoints: vec![end],
            next: 0,
            end: PathPos { pos: end, seg: 0 },
            then: (EnuM::new(0.93, -0.37)).direction(),
        };
        let (_, p) = ex.step(EnuM::new(0.0, 1.5), 30.0);
        assert!(
            p.iter().any(|p| matches!(
                p,
                Progress::Leg {
                    kind: "direct (home in sight)",
                    ..
                }
            )),
            "{p:?}"
        );
        assert_eq!(*ex.leg(), ActiveLeg::Direct);
        let mut at = EnuM::new(0.0, 1.5);
        let mut arrived = false;
        for _ in 0..100 {
            let (sp, p) = ex.step(at, 30.0);
            if p.contains(&Progress::Arrived) {
                arrived = true;
                break;
            }
            at = at + sp.vel_m_s * 0.05;
        }
        assert!(arrived && at.norm() <= 1.0, "{at:?}");
    }

    #[test]
    fn gps_back_flies_straight_home_and_height_is_held() {
        let pts = vec![
            EnuM::new(0.0, 0.0),
            EnuM::new(0.0, 100.0),
            EnuM::new(-100.0, 100.0),
        ];
        let (mut ex, _) = Executor::start(cfg(), pts, EnuM::new(-100.0, 100.0)).unwrap();
        let p = ex.gps_back();
        assert!(matches!(p[0], Progress::Leg { case: "gps", .. }));
        let (sp, _) = ex.step(EnuM::new(-100.0, 100.0), 20.0);
        let dir = sp.vel_m_s * (1.0 / sp.vel_m_s.norm());
        assert!((dir.x - (-dir.y)).abs() < 1e-9 && dir.x > 0.0, "{sp:?}");
        assert!((sp.vel_m_s.norm() - 5.0).abs() < 1e-9);
        assert!((sp.up_m_s - 1.5).abs() < 1e-12, "climbs to 30 m: {sp:?}");
        let (_, p) = ex.step(EnuM::new(0.5, 0.0), 30.0);
        assert_eq!(p, vec![Progress::Arrived]);
    }

    fn any_f64() -> impl proptest::strategy::Strategy<Value = f64> {
        use proptest::prelude::*;
        prop_oneof![
            8 => -300.0..300.0f64,
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
            1 => Just(f64::NEG_INFINITY),
        ]
    }

    proptest::proptest! {
        /// Whatever the position source delivers, every setpoint is finite, and the first
        /// non-finite input ends the homing with a fault (never flown on, never summed into
        /// the distance that guards against a fly-away).
        #[test]
        fn non_finite_inputs_never_reach_a_setpoint(
            inputs in proptest::collection::vec((any_f64(), any_f64(), any_f64(), proptest::bool::ANY), 1..200)
        ) {
            let (mut ex, _) = Executor::start(cfg(), the_l(), EnuM::new(-60.0, 55.0)).unwrap();
            let mut faulted = false;
            for (x, y, alt, fix) in inputs {
                let pos = EnuM::new(x, y);
                if fix {
                    for p in ex.on_fix(pos) {
                        faulted |= matches!(p, Progress::Fault(_));
                    }
                }
                let (sp, p) = ex.step(pos, alt + 30.0);
                proptest::prop_assert!(sp.vel_m_s.is_finite() && sp.up_m_s.is_finite(), "{sp:?}");
                let fault_now = p.iter().any(|p| matches!(p, Progress::Fault(_)));
                let bad_input = !(pos.is_finite() && alt.is_finite());
                if bad_input && !faulted {
                    proptest::prop_assert!(fault_now, "no fault for {pos:?} / {alt}");
                }
                faulted |= fault_now;
                proptest::prop_assert!(!ex.flown_m.is_nan());
            }
        }
    }

    /// A copter whose velocity follows the command late and gently: 0.4 s of transport
    /// delay, then at most 2.5 m/s^2 (ArduCopter's default WPNAV_ACCEL), like the real
    /// ArduCopter SITL in GUIDED.
    struct LaggedCopter {
        pos: EnuM,
        vel: EnuM,
        queue: std::collections::VecDeque<EnuM>,
    }

    impl LaggedCopter {
        fn step(&mut self, cmd: EnuM, dt: f64) {
            self.queue.push_back(cmd);
            let want = if self.queue.len() > 8 {
                self.queue.pop_front().unwrap_or(cmd)
            } else {
                EnuM::new(self.vel.x, self.vel.y)
            };
            let dv = want - self.vel;
            let max = 2.5 * dt;
            let n = dv.norm();
            self.vel = if n > max {
                self.vel + dv * (max / n)
            } else {
                want
            };
            self.pos = self.pos + self.vel * dt;
        }
    }

    #[test]
    fn a_lagging_copter_follows_a_densely_mapped_path_without_circling_its_waypoints() {
        // The path home: keyframes every 5 m down x = 0 from (0, 100), and the vehicle 17 m
        // west of it doing 6 m/s south-east, as after the shortcut on ArduCopter SITL.
        let mut pts = vec![EnuM::new(0.0, 0.0)];
        for i in 1..=20 {
            pts.push(EnuM::new(0.0, 5.0 * f64::from(i)));
        }
        let at = EnuM::new(-17.0, 82.0);
        let (mut ex, _) = Executor::start(
            ExecutorConfig {
                speed_m_s: 6.0,
                strategy: Strategy::Retrace,
                ..cfg()
            },
            pts,
            at,
        )
        .unwrap();
        let mut copter = LaggedCopter {
            pos: at,
            vel: EnuM::new(3.0, -5.2),
            queue: Default::default(),
        };
        let dt = 0.05;
        let mut t = 0.0;
        let mut arrived = false;
        while t < 120.0 {
            let (sp, p) = ex.step(copter.pos, 30.0);
            if p.iter().any(|p| matches!(p, Progress::Arrived)) {
                arrived = true;
                break;
            }
            assert!(!p.iter().any(|p| matches!(p, Progress::Fault(_))), "{p:?}");
            copter.step(sp.vel_m_s, dt);
            t += dt;
        }
        // 17 m across and 82 m down: at 6 m/s about 15 s; the waypoint-by-waypoint executor
        // circled the first waypoints for the whole two minutes.
        assert!(arrived, "not home after {t:.0} s, at {:?}", copter.pos);
        assert!(t < 30.0, "{t:.1} s");
        assert!(
            ex.flown_m < 1.3 * (82.0 + 17.0),
            "flown {:.0} m",
            ex.flown_m
        );
    }
}
