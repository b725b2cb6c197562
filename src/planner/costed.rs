//! The project's default strategy: the paper's guarantee, chosen by cost.
//!
//! Every shortcut it flies is safe by the paper's argument: its drift area is closed by a
//! ray-to-ray connection (exact predicates, planning margin, as in [`super::paper`]), so every
//! heading error in [-alpha, alpha] crosses the mapped path. The paper's *validity* rule
//! (eq. 6 or connected to the goal) served its convergence proof; here convergence comes from
//! the progress rule below instead, which admits pieces of path the paper would not use (a
//! goal edge crossed steeply from a launch point next to it). The candidates are
//! * the paper's own leg from the current position;
//! * following the shortest localized route home over the junction network
//!   ([`super::network`]): the mapped path, with branch switches where it crosses itself;
//! * following that route to a later *launch point* (one of its first nodes) and leaving the
//!   path there (the paper's own suggested fix for long direct connections);
//! * shortcuts aimed at *interim goals*: points of the goal's edge near the goal and the nodes
//!   nearest home along the network, from the current position and from each launch point;
//!   from the current position also the points nearest the goal of the [`SEGMENT_AIMS`]
//!   segments nearest it (a linear scan of the segments per step that is not accepted at once);
//! * the closed drift areas of the paper's rotation list (the one-step lookahead, issue 13).
//!
//! Each shortcut candidate is scored by its **expected** total distance over the heading
//! error, uniform in [-alpha, alpha], sampled at [`SAMPLES`] evenly spaced errors: the
//! distance flown to the first crossing plus a cost-to-go from there, `min(U, 1.01 d)`, where
//! `U` is the localized route distance home (a cost that can certainly be achieved) and `d` the
//! straight distance (scaled by the median ratio the study measures for the rest of a homing, ~1.01). The
//! expectation, not the worst case, because the study's yardstick (and a user's fuel) is the
//! mean distance; the worst case stays bounded because every candidate is safe and the route
//! home is always a candidate. When the paper's leg is already within [`ACCEPT_RATIO`] of
//! the direct distance, the search is skipped: that keeps the median step as fast as the
//! paper's.
//!
//! **Progress rule** (convergence): except for the paper's own leg from the current position,
//! a shortcut candidate counts only if every sampled landing is strictly closer to the goal
//! than the vehicle is when it decides. A launch (follow to a later point, then a shortcut) is
//! one decision: the step answers the follow leg with the shortcut in [`Step::then`], and the
//! vehicle flies it from the launch point without planning again. So every decision either
//! follows the shortest route home, or ends strictly closer to the goal, or is the paper's.
//!
//! **Stateless clients** (issue 13): a client that drops [`Step::then`] flies the follow
//! leg and asks again at the launch point. Launches are therefore restricted so that such a
//! re-plan is an ordinary decision that keeps the progress: the follow leg has positive
//! length (a zero-length leg would be answered again, forever), and the launch point is no
//! farther from the goal than the decision point. Along any sequence of answers, each asked
//! wherever the previous one left the vehicle, the straight distance to the goal never grows,
//! every shortcut shrinks it by [`PROGRESS_FRACTION`], and every follow leg shortens the
//! route home. (Launch points farther from the goal let a stateless client cycle: shortcut
//! to an edge, launch back out to the same farther point, the same shortcut again; the
//! property test in `tests/planner_stateless.rs` finds such a 2-cycle when they are allowed.)

use super::cone::{AngleTable, Cone, ConeFilter, ConeVerdict, scan};
use super::flight::first_reloc;
use super::{
    BarrierInfo, Case, DriftBound, EnuM, Footprint, Leg, MappedPath, PathPos, PlanError, Step,
    UnitDir, corridor, paper,
};

/// Heading errors sampled per shortcut candidate (evenly spaced, both extremes included).
pub const SAMPLES: usize = 7;

/// The paper's leg is taken without search when its expected distance is within this factor
/// of the direct distance.
pub const ACCEPT_RATIO: f64 = 1.02;

/// Share of the straight distance to the goal every shortcut must win, at every sampled
/// heading error (see the progress rule in [`step_with`]). It was 1e-3 until issue 13: on
/// dense maps that margin rejected the cheapest candidates, whose drifted rays cross a
/// neighbouring edge within a few tenths of a metre at one sampled error (set 3, 200 graphs
/// x 10 runs, seed 777: p99 1.080 with 1e-3, 1.061 with 1e-4, 1.061 with 1e-5; 1e-5 let the
/// orbit of `orbit_junction_creep_regression` creep beyond its 100 legs).
pub const PROGRESS_FRACTION: f64 = 1e-4;

/// Launch points considered along the route home (its first nodes).
pub const LAUNCH_POINTS: usize = 4;

/// No launch point this close to the goal, metres: a committed shortcut from there can only
/// close its drift area on the goal's own few metres of path, which an executor cannot tell
/// from the ground it leaves (the daemon ignores fixes in a shortcut's first 5 m), and
/// following the route the last metres is as short. Found by the fleet benchmark (polygon
/// mission 1016): a launch 6 cm from home, then a committed shortcut flown 151 m away.
pub const LAUNCH_MIN_FROM_GOAL_M: f64 = 5.0;

/// Nodes nearest home (by route distance) used as interim goals.
pub const AIM_NODES: usize = 4;

/// Drift areas the paper's leg may try, per start (its rotation list has up to two entries
/// per keyframe, so this binds only on maps with more than ~127 keyframes near the line home;
/// the Table 1 maps have at most 101 keyframes).
pub const PAPER_MAX_CONES: usize = 256;

/// Drift areas of the rotation list the one-step lookahead costs from the current position
/// (in the list's order, smallest rotation first). On set 3 (100 keyframes), 200 graphs x 10
/// runs, seeds 777 and 3, 32 and 256 gave the same ratios to the fourth decimal.
pub const LOOKAHEAD_CONES: usize = 32;

/// Segments whose points nearest the goal are interim goals from the current position (the
/// nearest such segments closer to the goal than the vehicle; issue 13). On sparse maps the
/// goal's own edges can run along the line home, so that no shortcut towards them lands
/// closer to the goal at every heading error; a segment beside the goal is a stepping stone
/// (set 2, seed 2, graph 534: 8.05 -> 1.7).
pub const SEGMENT_AIMS: usize = 4;

/// Cost-to-go factor on the straight distance from a crossing point.
const SHORTCUT_RATIO_ESTIMATE: f64 = 1.01;

/// Fractions of the goal's first edge used as interim goals.
const GOAL_EDGE_FRACTIONS: [f64; 4] = [0.05, 0.15, 0.3, 0.6];

/// Tunables of the strategy (the defaults are what `homeward` flies).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// See [`ACCEPT_RATIO`].
    pub accept_ratio: f64,
    /// Cost-to-go factor on the straight distance from a crossing point.
    pub shortcut_ratio_estimate: f64,
    /// See [`LAUNCH_POINTS`].
    pub launch_points: usize,
    /// See [`AIM_NODES`].
    pub aim_nodes: usize,
    /// Heading errors sampled per candidate.
    pub samples: usize,
    /// Also cost the closed drift areas of the paper's rotation list from the current
    /// position (a one-step lookahead, the first [`LOOKAHEAD_CONES`]), not only the paper's
    /// first valid one.
    pub lookahead: bool,
    /// Drift areas of the rotation list the lookahead costs (see [`LOOKAHEAD_CONES`]).
    pub lookahead_cones: usize,
    /// Cost-to-go from a crossing point.
    pub cost_to_go: CostToGo,
    /// Extra interim goals from the current position: the points nearest the goal of this
    /// many segments (the nearest ones, except those through the goal and the current one;
    /// see [`SEGMENT_AIMS`]).
    pub segment_aims: usize,
}

/// What a shortcut candidate is charged from its crossing point home.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CostToGo {
    /// `min(U, r d)`: the route distance home `U` or the straight distance `d` scaled by
    /// [`Params::shortcut_ratio_estimate`], whichever is smaller.
    RouteOrStraight,
    /// `r d` only (the issue-13 reference lookahead, with r = 1).
    Straight,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            accept_ratio: ACCEPT_RATIO,
            shortcut_ratio_estimate: SHORTCUT_RATIO_ESTIMATE,
            launch_points: LAUNCH_POINTS,
            aim_nodes: AIM_NODES,
            samples: SAMPLES,
            lookahead: true,
            lookahead_cones: LOOKAHEAD_CONES,
            cost_to_go: CostToGo::RouteOrStraight,
            segment_aims: SEGMENT_AIMS,
        }
    }
}

struct Candidate {
    /// Expected total distance, metres.
    cost_m: f64,
    step: Step,
}

/// Expected cost-to-go from a map position, metres.
fn cost_to_go(map: &MappedPath, at: &PathPos, p: &Params) -> f64 {
    let straight_m = p.shortcut_ratio_estimate * at.pos.dist(map.goal());
    match p.cost_to_go {
        CostToGo::RouteOrStraight => map.network().dist_home_m(map, at).min(straight_m),
        CostToGo::Straight => straight_m,
    }
}

/// Scores a shortcut from `launch` along `dir`: `None` unless its drift area is closed, by a
/// ray-to-ray connection or (with a footprint, w > 0) by the corridor ([`corridor::closes`]),
/// and every sampled ray relocalizes. The barrier is `None` when the corridor closes it.
#[allow(clippy::too_many_arguments)]
fn score(
    map: &MappedPath,
    launch: &PathPos,
    dir: UnitDir,
    drift: DriftBound,
    fp: Footprint,
    p: &Params,
    progress_m: f64,
    bound_m: f64,
) -> Option<(f64, Option<BarrierInfo>)> {
    let cone = Cone::new(
        launch.pos,
        dir,
        drift.planning_half_angle_rad(),
        map.far_m(launch.pos),
        map.snap_eps_m(),
    );
    let info = match scan(map, launch, &cone, false, None) {
        ConeVerdict::RayToRay(b) => Some(BarrierInfo {
            from_t: b.from_t.min(b.to_t),
            to_t: b.from_t.max(b.to_t),
            close: b.close,
            goal_connected: b.goal_connected,
        }),
        _ if !fp.is_line()
            && corridor::closes(
                map,
                launch,
                dir,
                drift.planning_half_angle_rad(),
                fp.radius_m(),
            ) =>
        {
            None
        }
        _ => return None,
    };
    Some((
        expected_m(map, launch, dir, drift, fp, p, progress_m, bound_m)?,
        info,
    ))
}

/// Expected distance of a shortcut already known to be safe: flown distance to the first
/// crossing plus cost-to-go, averaged over evenly spaced heading errors. `None` if a sampled
/// landing is not strictly closer to the goal than `progress_m` (the progress rule), or if
/// the expectation is sure to exceed `bound_m` (the best candidate so far). Flown with the
/// footprint `fp` ([`first_reloc`]; the line model for w = 0).
#[allow(clippy::too_many_arguments)]
fn expected_m(
    map: &MappedPath,
    launch: &PathPos,
    dir: UnitDir,
    drift: DriftBound,
    fp: Footprint,
    p: &Params,
    progress_m: f64,
    bound_m: f64,
) -> Option<f64> {
    let alpha = drift.alpha_rad();
    let mut sum = 0.0;
    let n = p.samples.max(2);
    for k in 0..n {
        let e = alpha * (2.0 * k as f64 / (n - 1) as f64 - 1.0);
        let c = first_reloc(map, launch, dir.rotated(e), fp.radius_m())?;
        // After a corridor relocalization the next decision is taken at the nearer of the
        // relocalization point and the map point ([`step_from_fix`]): that is the landing.
        let landing_m = if c.snap_m > 0.0 {
            c.at.pos.dist(map.goal()).min(c.seen_at.dist(map.goal()))
        } else {
            c.at.pos.dist(map.goal())
        };
        if landing_m >= progress_m {
            return None;
        }
        sum += c.dist_m + cost_to_go(map, &c.at, p);
        if sum >= bound_m * n as f64 {
            return None; // every sample costs >= 0: the mean cannot come back under the bound
        }
    }
    Some(sum / n as f64)
}

/// One planning step of the default strategy from `at` (not the goal), line model.
pub fn step(map: &MappedPath, at: &PathPos, drift: DriftBound) -> Result<Step, PlanError> {
    step_with(map, at, drift, Footprint::LINE, &Params::default())
}

/// One planning step of the default strategy from `at` (not the goal) with the footprint
/// `fp`: shortcuts may be closed by its corridor, and are costed as flown with it.
pub fn step_in(
    map: &MappedPath,
    at: &PathPos,
    drift: DriftBound,
    fp: Footprint,
) -> Result<Step, PlanError> {
    step_with(map, at, drift, fp, &Params::default())
}

/// [`step_in`] with explicit tunables.
pub fn step_with(
    map: &MappedPath,
    at: &PathPos,
    drift: DriftBound,
    fp: Footprint,
    p: &Params,
) -> Result<Step, PlanError> {
    plan(map, at, drift, fp, p, None).map(|c| c.step)
}

/// The interim goals: the goal, points of its first edge, the nodes nearest home.
fn aims(map: &MappedPath, p: &Params) -> Vec<EnuM> {
    let pts = map.points();
    let net = map.network();
    let mut aims: Vec<EnuM> = vec![map.goal()];
    if pts.len() > 1 {
        aims.extend(
            GOAL_EDGE_FRACTIONS
                .iter()
                .map(|&f| pts[0] + (pts[1] - pts[0]) * f),
        );
    }
    aims.extend(
        net.nodes_by_dist()
            .iter()
            .take(p.aim_nodes)
            .map(|&u| net.node_at(u).pos),
    );
    aims
}

/// The points nearest the goal of the `k` segments nearest it that are closer than
/// `direct_m`, other than `at`'s own segment and the segments through the goal.
fn segment_aims(map: &MappedPath, at: &PathPos, direct_m: f64, k: usize) -> Vec<EnuM> {
    if k == 0 {
        return Vec::new();
    }
    let goal = map.goal();
    let pts = map.points();
    let mut near: Vec<(f64, EnuM)> = pts
        .windows(2)
        .enumerate()
        .filter(|&(i, w)| i != at.seg && w[0] != goal && w[1] != goal)
        .map(|(_, w)| {
            let (q, _) = super::geom::project_on_segment(goal, w[0], w[1]);
            (q.dist(goal), q)
        })
        .filter(|&(d, _)| d < direct_m)
        .collect();
    if near.len() > k {
        near.select_nth_unstable_by(k, |a, b| a.0.total_cmp(&b.0));
        near.truncate(k);
    }
    near.into_iter().map(|(_, q)| q).collect()
}

/// One planning step after a corridor relocalization at `seen_at`, off the map within w of
/// `at` (see [`super::Strategy::step_fix`]). The candidates: the best step planned from `at`,
/// costed as flown from `seen_at` (to `at` first, or for a follow leg straight to its first
/// waypoint), and shortcuts from `seen_at` itself at the interim goals, safe when the
/// corridor closes their drift area ([`corridor::closes`]). Progress rule: every sampled
/// landing closer to the goal than both `at` and `seen_at` by [`PROGRESS_FRACTION`], for
/// every candidate, so that the distance of the nearer of the two decreases at every
/// shortcut decision.
pub fn step_from_fix(
    map: &MappedPath,
    at: &PathPos,
    seen_at: EnuM,
    drift: DriftBound,
    fp: Footprint,
    p: &Params,
) -> Result<Step, PlanError> {
    let goal = map.goal();
    let snap_m = seen_at.dist(at.pos);
    let decide_m = at.pos.dist(goal).min(seen_at.dist(goal));
    let progress_m = decide_m * (1.0 - PROGRESS_FRACTION);
    let mut best = plan(map, at, drift, fp, p, Some(progress_m))?;
    best.cost_m = match &best.step.leg {
        Leg::Follow { waypoints, .. } if !waypoints.is_empty() => {
            best.cost_m - at.pos.dist(waypoints[0]) + seen_at.dist(waypoints[0])
        }
        _ => best.cost_m + snap_m,
    };
    let from = PathPos {
        pos: seen_at,
        seg: usize::MAX, // off the map: no segment of its own
    };
    let half_rad = drift.planning_half_angle_rad();
    let goal_dir = (goal - seen_at).direction();
    for aim in aims(map, p) {
        let Some(dir) = (aim - seen_at).direction() else {
            continue;
        };
        best.step.cones_tried += 1;
        if !corridor::closes(map, &from, dir, half_rad, fp.radius_m()) {
            continue;
        }
        if let Some(cost_m) = expected_m(map, &from, dir, drift, fp, p, progress_m, best.cost_m)
            && cost_m < best.cost_m
        {
            let cones_tried = best.step.cones_tried;
            best = Candidate {
                cost_m,
                step: Step {
                    leg: Leg::Shortcut { direction: dir },
                    case: Case::Corridor,
                    rotation_rad: goal_dir.map_or(0.0, |g| g.angle_to(dir.scaled(1.0))),
                    cones_tried,
                    barrier: None,
                    then: None,
                    origin: Some(seen_at),
                },
            };
        }
    }
    Ok(best.step)
}

/// The best candidate from `at` with its expected cost. `progress_override`: the progress
/// threshold (distance to the goal every sampled landing must beat), if not the default.
fn plan(
    map: &MappedPath,
    at: &PathPos,
    drift: DriftBound,
    fp: Footprint,
    p: &Params,
    progress_override: Option<f64>,
) -> Result<Candidate, PlanError> {
    let goal = map.goal();
    let s = at.pos;
    let net = map.network();
    let route_m = net.dist_home_m(map, at);
    let route = net.route_nodes(map, at);
    let follow_route = |upto: usize| -> (Vec<EnuM>, PathPos) {
        let waypoints: Vec<EnuM> = route[..=upto].iter().map(|&u| net.node_at(u).pos).collect();
        (waypoints, net.node_at(route[upto]))
    };
    let home = {
        let (waypoints, _) = if route.is_empty() {
            (Vec::new(), *at)
        } else {
            follow_route(route.len() - 1)
        };
        Candidate {
            cost_m: route_m,
            step: Step {
                leg: Leg::Follow {
                    waypoints,
                    end: PathPos { pos: goal, seg: 0 },
                },
                case: Case::Route,
                rotation_rad: 0.0,
                cones_tried: 0,
                barrier: None,
                then: None,
                origin: None,
            },
        }
    };
    let mut best = home;
    let mut cones_tried = 0;
    let goal_dir = (goal - s).direction();
    let rotation_from_goal = |dir: UnitDir| goal_dir.map_or(0.0, |g| g.angle_to(dir.scaled(1.0)));

    // Progress rule, for every shortcut (the paper's own leg included): each sampled landing
    // must be closer to the goal than the vehicle is now by PROGRESS_FRACTION of the distance.
    // Follow legs shorten the route home, shortcuts the straight distance by a fixed share: no
    // leg sequence can cycle, nor creep towards a junction in ever smaller steps (as the
    // paper's rule alone does between two crossing edges).
    let direct_m = s.dist(goal);
    let progress_m = progress_override.unwrap_or(direct_m * (1.0 - PROGRESS_FRACTION));
    // The distance to the goal the decision is taken at (after a corridor relocalization,
    // the nearer of the map point and the relocalization point).
    let decide_m = progress_m / (1.0 - PROGRESS_FRACTION);

    // The paper's leg.
    let paper_step = paper::step_capped(map, at, drift, PAPER_MAX_CONES)?;
    cones_tried += paper_step.cones_tried;
    match &paper_step.leg {
        Leg::Arrived => {
            return Ok(Candidate {
                cost_m: 0.0,
                step: paper_step,
            });
        }
        Leg::Shortcut { direction } => {
            // Safe by construction (possibly with pinned vertices): only its cost is needed.
            if let Some(cost_m) =
                expected_m(map, at, *direction, drift, fp, p, progress_m, best.cost_m)
                && cost_m < best.cost_m
            {
                best = Candidate {
                    cost_m,
                    step: paper_step.clone(),
                };
            }
        }
        Leg::Follow { .. } => {} // the route home is never longer than the paper's way home
    }
    if best.cost_m <= p.accept_ratio * direct_m {
        best.step.cones_tried = cones_tried;
        return Ok(best);
    }
    if p.lookahead
        && let Some((cost_m, step)) = cheapest_rotation(
            map,
            at,
            drift,
            fp,
            p,
            progress_m,
            best.cost_m,
            &mut cones_tried,
        )
    {
        best = Candidate { cost_m, step };
    }

    // Interim goals: the goal, points of its first edge, the nodes nearest home.
    let aims = aims(map, p);
    let seg_aims = segment_aims(map, at, direct_m, p.segment_aims);

    // One candidate list of launch points, in this order: here; the first nodes of the route
    // home; points between nodes, a short way along the route, where leaving it may cross the
    // goal's edges at a better angle (the paper's suggested re-plan after a distance). Each
    // group is in increasing follow distance, so a launch whose follow distance alone is no
    // better than the best candidate ends its group.
    let mut node_follow_m = Vec::with_capacity(p.launch_points);
    let mut last = s;
    let mut acc_m = 0.0;
    for &u in route.iter().take(p.launch_points) {
        let pos = net.node_at(u).pos;
        acc_m += last.dist(pos);
        last = pos;
        node_follow_m.push(acc_m);
    }
    let launches = std::iter::once(LaunchPoint::Here)
        .chain((1..=node_follow_m.len()).map(LaunchPoint::Node))
        .chain(LAUNCH_FRACTIONS.iter().map(|&f| LaunchPoint::Along(f)));
    let mut group_done = [false; 3];
    for spec in launches {
        let group = spec.group();
        if group_done[group] {
            continue;
        }
        let follow_m = match spec {
            LaunchPoint::Here => 0.0,
            LaunchPoint::Node(k) => node_follow_m[k - 1],
            LaunchPoint::Along(f) => f * direct_m,
        };
        if follow_m >= best.cost_m {
            group_done[group] = true;
            continue;
        }
        // Where the vehicle leaves the route, and the follow leg that takes it there.
        let (launch, waypoints) = match spec {
            LaunchPoint::Here => (*at, Vec::new()),
            LaunchPoint::Node(k) => {
                let (waypoints, end) = follow_route(k - 1);
                (end, waypoints)
            }
            LaunchPoint::Along(_) => {
                let Some((launch, passed)) = net.point_along(map, at, follow_m) else {
                    group_done[group] = true;
                    continue;
                };
                let mut waypoints: Vec<EnuM> = passed.iter().map(|&u| net.node_at(u).pos).collect();
                waypoints.push(launch.pos);
                (launch, waypoints)
            }
        };
        // Stateless safety: a client that ignores `then` asks again at the launch point.
        // A launch must move the vehicle (no zero-length follow leg, which a re-plan there
        // would answer again, forever), and must not take it farther from the goal than it
        // is when it decides: the straight distance never grows from one answer to the next.
        let launch_m = launch.pos.dist(goal);
        // "Move" is up to a millionth of the map's extent: a position reported on an edge
        // is accepted that far off it (`MappedPath::locate_on_edge`), so a client cannot tell
        // a shorter follow leg from none (a creep towards a junction ended in a launch
        // 1.2e-9 m long, found by `a_client_ignoring_then_direction_arrives`).
        let min_follow_m = map.snap_eps_m().max(1e-6 * map.extent_m());
        if spec != LaunchPoint::Here
            && (launch.pos.dist(s) <= min_follow_m || follow_m <= min_follow_m)
        {
            continue;
        }
        if spec != LaunchPoint::Here && (launch_m > decide_m || launch_m < LAUNCH_MIN_FROM_GOAL_M) {
            continue;
        }
        if matches!(spec, LaunchPoint::Node(_)) {
            if launch_m <= map.snap_eps_m() {
                group_done[group] = true;
                continue;
            }
            // The paper's own leg from the launch node (rotations included).
            if let Ok(Step {
                leg: Leg::Shortcut { direction },
                cones_tried: tried,
                ..
            }) = paper::step_capped(map, &launch, drift, PAPER_MAX_CONES)
            {
                cones_tried += tried;
                if let Some(cost_m) = expected_m(
                    map,
                    &launch,
                    direction,
                    drift,
                    fp,
                    p,
                    progress_m,
                    best.cost_m - follow_m,
                ) && follow_m + cost_m < best.cost_m
                {
                    best = Candidate {
                        cost_m: follow_m + cost_m,
                        step: launch_step(waypoints.clone(), launch, None, direction),
                    };
                }
            }
        }
        let extra: &[EnuM] = if spec == LaunchPoint::Here {
            &seg_aims
        } else {
            &[]
        };
        for &aim in aims.iter().chain(extra) {
            let Some(dir) = (aim - launch.pos).direction() else {
                continue;
            };
            cones_tried += 1;
            let Some((cost_m, barrier)) = score(
                map,
                &launch,
                dir,
                drift,
                fp,
                p,
                progress_m,
                best.cost_m - follow_m,
            ) else {
                continue;
            };
            let total = follow_m + cost_m;
            if total < best.cost_m {
                best = Candidate {
                    cost_m: total,
                    step: if spec == LaunchPoint::Here {
                        Step {
                            leg: Leg::Shortcut { direction: dir },
                            case: if barrier.is_some() {
                                Case::RayToRay
                            } else {
                                Case::Corridor
                            },
                            rotation_rad: rotation_from_goal(dir),
                            cones_tried: 0,
                            barrier,
                            then: None,
                            origin: None,
                        }
                    } else {
                        launch_step(waypoints.clone(), launch, barrier, dir)
                    },
                };
            }
        }
    }
    best.step.cones_tried = cones_tried;
    Ok(best)
}

/// A follow leg to a launch point, with the shortcut committed from there.
fn launch_step(
    waypoints: Vec<EnuM>,
    end: PathPos,
    barrier: Option<BarrierInfo>,
    then: UnitDir,
) -> Step {
    Step {
        leg: Leg::Follow { waypoints, end },
        case: Case::Launch,
        rotation_rad: 0.0,
        cones_tried: 0,
        barrier,
        then: Some(then),
        origin: None,
    }
}

/// Launch points between route nodes, as fractions of the direct distance along the route.
const LAUNCH_FRACTIONS: [f64; 4] = [0.1, 0.25, 0.5, 1.0];

/// One entry of the launch candidate list of [`step_with`].
#[derive(Debug, Clone, Copy, PartialEq)]
enum LaunchPoint {
    /// The current position.
    Here,
    /// Route node `k - 1` (the k-th node of the route home), `k >= 1`.
    Node(usize),
    /// The point this fraction of the direct distance along the route home.
    Along(f64),
}

impl LaunchPoint {
    /// The group the entry belongs to (each group is ordered by follow distance).
    fn group(self) -> usize {
        match self {
            LaunchPoint::Here => 0,
            LaunchPoint::Node(_) => 1,
            LaunchPoint::Along(_) => 2,
        }
    }
}

/// The cheapest closed drift area of the paper's rotation list from `from` (the unrotated
/// one first, at most [`Params::lookahead_cones`]), valid by eq. 6 or not, costed like any
/// shortcut and subject to the same progress threshold `progress_m`; `None` unless one costs
/// less than `bound_m`. A one-step lookahead (issue 13): the paper takes the first *valid*
/// one, which on dense maps is often not the cheapest.
#[allow(clippy::too_many_arguments)]
fn cheapest_rotation(
    map: &MappedPath,
    from: &PathPos,
    drift: DriftBound,
    fp: Footprint,
    p: &Params,
    progress_m: f64,
    bound_m: f64,
    cones_tried: &mut usize,
) -> Option<(f64, Step)> {
    let s = from.pos;
    let axis0 = (map.goal() - s).direction()?;
    let half_rad = drift.planning_half_angle_rad();
    let table = AngleTable::new(map.points(), s, axis0, map.snap_eps_m());
    let far_m = map.far_m(s);
    let list = std::iter::once(paper::Rotation {
        beta_rad: 0.0,
        pins: Default::default(),
    })
    .chain(paper::rotations(
        map.points(),
        &table.phi,
        s,
        axis0,
        half_rad,
    ))
    .take(p.lookahead_cones);
    let mut best: Option<(f64, Step)> = None;
    for rot in list {
        let filter = ConeFilter::new(&table, rot.beta_rad, half_rad);
        let axis = axis0.rotated(rot.beta_rad);
        let cone = Cone::new(s, axis, half_rad, far_m, map.snap_eps_m()).with_pins(rot.pins);
        *cones_tried += 1;
        let ConeVerdict::RayToRay(b) = scan(map, from, &cone, false, Some(&filter)) else {
            continue;
        };
        let bound = best.as_ref().map_or(bound_m, |b| b.0);
        if let Some(cost_m) = expected_m(map, from, axis, drift, fp, p, progress_m, bound)
            && cost_m < bound
        {
            best = Some((
                cost_m,
                Step {
                    leg: Leg::Shortcut { direction: axis },
                    case: Case::RayToRay,
                    rotation_rad: rot.beta_rad,
                    cones_tried: 0,
                    barrier: Some(BarrierInfo {
                        from_t: b.from_t.min(b.to_t),
                        to_t: b.from_t.max(b.to_t),
                        close: b.close,
                        goal_connected: b.goal_connected,
                    }),
                    then: None,
                    origin: None,
                },
            ));
        }
    }
    best
}

/// The one-step lookahead of issue 13, the yardstick the default is measured against (not
/// for flight: it has no progress rule, so nothing bounds its number of legs): every drift
/// area of the paper's rotation list that a piece of path closes, and the paper's own leg,
/// costed by the mean over [`SAMPLES`] heading errors of the flight to the first crossing
/// plus the straight line home from there; the cheapest is flown. When none is closed, the
/// paper's answer (its way home).
pub fn reference_step(
    map: &MappedPath,
    at: &PathPos,
    drift: DriftBound,
) -> Result<Step, PlanError> {
    let paper_step = paper::step(map, at, drift)?;
    let p = Params {
        shortcut_ratio_estimate: 1.0,
        cost_to_go: CostToGo::Straight,
        lookahead_cones: usize::MAX,
        samples: SAMPLES,
        ..Params::default()
    };
    let fp = Footprint::LINE;
    let mut cones_tried = paper_step.cones_tried;
    let mut best = match paper_step.leg {
        Leg::Arrived => return Ok(paper_step),
        Leg::Shortcut { direction } => expected_m(
            map,
            at,
            direction,
            drift,
            fp,
            &p,
            f64::INFINITY,
            f64::INFINITY,
        )
        .map(|c| (c, paper_step.clone())),
        Leg::Follow { .. } => None,
    };
    let bound_m = best.as_ref().map_or(f64::INFINITY, |b| b.0);
    if let Some(c) = cheapest_rotation(
        map,
        at,
        drift,
        fp,
        &p,
        f64::INFINITY,
        bound_m,
        &mut cones_tried,
    ) {
        best = Some(c);
    }
    let mut step = best.map_or(paper_step, |b| b.1);
    step.cones_tried = cones_tried;
    Ok(step)
}
