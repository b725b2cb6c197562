//! The Monte-Carlo study of the paper's section 5.1 (Table 1).
//!
//! Random graphs: `n` vertices drawn uniformly in a square of side `x` metres, joined in the
//! order drawn; the first vertex is the goal, the last the GPS-loss point. Each graph is flown
//! `runs` times: follow legs exactly; each shortcut leg with a constant heading error drawn
//! uniformly from [-alpha, alpha], until the first crossing of any mapped segment, where the
//! vehicle relocalizes and plans again. Per graph, the travel distance ratio `r_d` of eq. 7 is
//! the mean distance flown over the runs divided by the direct distance; the study reports its
//! quantiles over the graphs.
//!
//! Determinism: graph `i` draws everything (its vertices, then its runs' heading errors) from
//! its own ChaCha8 stream `i` of the seed, so results do not depend on the thread count.

use crate::planner::flight::{Crossing, first_crossing, first_reloc_where};
use crate::planner::{
    Case, DriftBound, EnuM, Footprint, Leg, MappedPath, PathPos, PlanError, Step, Strategy, UnitDir,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::time::Instant;

/// Legs after which a run counts as not converging.
pub const MAX_LEGS: usize = 1000;

/// How the heading error of a flown shortcut behaves. The planner's guarantee covers every
/// one of them: each keeps the flown path inside the drift area (the bearing of the
/// displacement from the leg's start stays within [-alpha, alpha]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DriftModel {
    /// A constant heading error per leg, uniform in [-alpha, alpha] (the study's yardstick).
    Constant,
    /// Per leg, +alpha or -alpha with equal chance: every shortcut at a drift extreme.
    Extremes,
    /// Every leg at +alpha (counter-clockwise extreme).
    ExtremeLeft,
    /// Every leg at -alpha (clockwise extreme).
    ExtremeRight,
    /// A constant heading error per leg, normal with sigma = alpha / 3, clipped to +-alpha
    /// (a sensitivity check: errors concentrated near zero).
    Gaussian,
    /// The heading error wanders along the leg: it starts uniform in [-alpha, alpha] and
    /// takes a normal step of sigma = alpha / 5 every 1 % of the map's extent flown,
    /// reflected at +-alpha. The flown path is a curve, not a ray.
    RandomWalk,
}

impl DriftModel {
    /// Names accepted by [`DriftModel::parse`].
    pub const NAMES: [&'static str; 6] = [
        "constant",
        "extremes",
        "extreme-left",
        "extreme-right",
        "gaussian",
        "random-walk",
    ];

    /// From a name (see [`DriftModel::NAMES`]).
    pub fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "constant" => Self::Constant,
            "extremes" => Self::Extremes,
            "extreme-left" => Self::ExtremeLeft,
            "extreme-right" => Self::ExtremeRight,
            "gaussian" => Self::Gaussian,
            "random-walk" => Self::RandomWalk,
            _ => return None,
        })
    }

    /// The model's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Constant => "constant",
            Self::Extremes => "extremes",
            Self::ExtremeLeft => "extreme-left",
            Self::ExtremeRight => "extreme-right",
            Self::Gaussian => "gaussian",
            Self::RandomWalk => "random-walk",
        }
    }

    /// The heading error at the start of a leg, radians.
    fn initial_error_rad(self, alpha: f64, rng: &mut impl Rng) -> f64 {
        match self {
            Self::Constant | Self::RandomWalk => rng.gen_range(-alpha..=alpha),
            Self::Extremes => {
                if rng.gen_bool(0.5) {
                    alpha
                } else {
                    -alpha
                }
            }
            Self::ExtremeLeft => alpha,
            Self::ExtremeRight => -alpha,
            Self::Gaussian => (standard_normal(rng) * alpha / 3.0).clamp(-alpha, alpha),
        }
    }
}

/// A standard normal draw (Box-Muller).
fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.gen_range(f64::MIN_POSITIVE..1.0);
    let u2: f64 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Which contact with the map relocalizes a flown shortcut.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum CrossingRule {
    /// The first crossing of any mapped segment (what a camera sees; the yardstick).
    First,
    /// Only the piece of path that closed the drift area counts; other crossings on the way
    /// are flown through (a reading of the paper's text, for the tail analysis).
    Barrier,
}

impl CrossingRule {
    /// From a name: `first` or `barrier`.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "first" => Some(Self::First),
            "barrier" => Some(Self::Barrier),
            _ => None,
        }
    }

    /// The rule's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::First => "first",
            Self::Barrier => "barrier",
        }
    }
}

/// How a study flies its shortcuts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FlightModel {
    /// Heading error behaviour.
    pub drift: DriftModel,
    /// What relocalizes.
    pub crossing: CrossingRule,
    /// Relocalization radius w of the camera footprint, metres (finite, >= 0; 0 is the line
    /// model, the yardstick). With w > 0 a shortcut also relocalizes on entering within w of
    /// a mapped segment ([`crate::planner::flight::first_reloc`]) and the planner is told w
    /// ([`Strategy::step_in`]).
    pub reloc_radius_m: f64,
}

impl Default for FlightModel {
    fn default() -> Self {
        Self {
            drift: DriftModel::Constant,
            crossing: CrossingRule::First,
            reloc_radius_m: 0.0,
        }
    }
}

/// What one study runs.
#[derive(Debug, Clone)]
pub struct StudyConfig {
    /// Vertices per graph (>= 2).
    pub vertices: usize,
    /// Side of the square the vertices are drawn in, metres.
    pub side_m: f64,
    /// Number of random graphs.
    pub graphs: usize,
    /// Monte-Carlo runs per graph.
    pub runs: usize,
    /// The maximal angular drift.
    pub drift: DriftBound,
    /// Seed of every random draw.
    pub seed: u64,
    /// The strategy flown.
    pub strategy: Strategy,
    /// How shortcuts are flown.
    pub flight: FlightModel,
    /// What kind of mapped paths are drawn.
    pub family: GraphFamily,
}

/// Why a run did not reach the goal.
#[derive(Debug, Clone, PartialEq)]
pub enum RunFailure {
    /// A shortcut never crossed the mapped path.
    MissedMap {
        /// Legs flown before.
        legs: usize,
    },
    /// More than [`MAX_LEGS`] legs.
    NoConvergence,
    /// The planner returned an error.
    Planner(PlanError),
}

/// A run that reached the goal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunOutcome {
    /// Distance flown, metres.
    pub dist_m: f64,
    /// Legs flown (follow and shortcut).
    pub legs: usize,
    /// Shortcut legs among them.
    pub shortcuts: usize,
    /// Legs where no case of the algorithm applied and the way home was followed instead.
    pub fallbacks: usize,
}

/// Flies one homing from `start`, drawing each shortcut's constant heading error uniformly
/// from [-alpha, alpha] with `rng`.
pub fn fly_home(
    map: &MappedPath,
    start: PathPos,
    strategy: Strategy,
    drift: DriftBound,
    rng: &mut impl Rng,
) -> Result<RunOutcome, RunFailure> {
    fly_home_model(map, start, strategy, drift, FlightModel::default(), rng)
}

/// Flies one homing from `start` with the given flight model.
pub fn fly_home_model(
    map: &MappedPath,
    start: PathPos,
    strategy: Strategy,
    drift: DriftBound,
    model: FlightModel,
    rng: &mut impl Rng,
) -> Result<RunOutcome, RunFailure> {
    fly_home_traced(map, start, strategy, drift, model, rng, None)
}

/// [`fly_home_model`], recording every point flown through (start, waypoints, crossings)
/// in `trace` when given.
pub fn fly_home_traced(
    map: &MappedPath,
    start: PathPos,
    strategy: Strategy,
    drift: DriftBound,
    model: FlightModel,
    rng: &mut impl Rng,
    trace: Option<&mut Vec<EnuM>>,
) -> Result<RunOutcome, RunFailure> {
    let alpha = drift.alpha_rad();
    let fp = Footprint::new(model.reloc_radius_m).map_err(RunFailure::Planner)?;
    let w = fp.radius_m();
    fly_legs(
        map,
        start,
        strategy,
        drift,
        fp,
        trace,
        |at, step, direction| {
            let error_rad = model.drift.initial_error_rad(alpha, rng);
            let counts = |j: usize| match (model.crossing, step.barrier) {
                (CrossingRule::Barrier, Some(b)) => {
                    j + 1 > b.from_t.floor() as usize && (j as f64) <= b.to_t
                }
                _ => true,
            };
            if model.drift == DriftModel::RandomWalk {
                fly_wandering(map, at, direction, error_rad, alpha, w, rng, counts)
            } else {
                first_reloc_where(map, at, at.pos, direction.rotated(error_rad), w, counts)
            }
        },
    )
}

/// Flies one homing from `start`; `heading_error_rad` gives the constant heading error of
/// each shortcut leg in turn (it should stay within [-alpha, alpha]).
pub fn fly_home_with(
    map: &MappedPath,
    start: PathPos,
    strategy: Strategy,
    drift: DriftBound,
    mut heading_error_rad: impl FnMut() -> f64,
) -> Result<RunOutcome, RunFailure> {
    fly_legs(
        map,
        start,
        strategy,
        drift,
        Footprint::LINE,
        None,
        |at, _, direction| first_crossing(map, at, direction.rotated(heading_error_rad())),
    )
}

/// A shortcut whose heading error wanders (see [`DriftModel::RandomWalk`]), relocalizing
/// with a footprint of radius `w` (the neighbourhood left from is the leg's start).
#[allow(clippy::too_many_arguments)]
fn fly_wandering(
    map: &MappedPath,
    at: &PathPos,
    direction: UnitDir,
    mut error_rad: f64,
    alpha: f64,
    w: f64,
    rng: &mut impl Rng,
    counts: impl Fn(usize) -> bool,
) -> Option<Crossing> {
    let step_m = (map.extent_m() / 100.0).max(f64::MIN_POSITIVE);
    let max_steps = (4.0 * map.far_m(at.pos) / step_m).min(1e6) as usize;
    let mut from = *at;
    let mut flown_m = 0.0;
    for _ in 0..max_steps {
        let heading = direction.rotated(error_rad);
        if let Some(c) = first_reloc_where(map, &from, at.pos, heading, w, &counts)
            && c.dist_m - c.snap_m <= step_m
        {
            return Some(Crossing {
                dist_m: flown_m + c.dist_m,
                ..c
            });
        }
        from = PathPos {
            pos: from.pos + heading.scaled(step_m),
            seg: usize::MAX, // off the map: no segment to ignore
        };
        flown_m += step_m;
        error_rad += standard_normal(rng) * alpha / 5.0;
        // Reflect at the bounds.
        if error_rad > alpha {
            error_rad = 2.0 * alpha - error_rad;
        }
        if error_rad < -alpha {
            error_rad = -2.0 * alpha - error_rad;
        }
        error_rad = error_rad.clamp(-alpha, alpha);
    }
    None
}

/// The homing loop: plans, flies follow legs exactly and shortcuts with `fly_shortcut`.
fn fly_legs(
    map: &MappedPath,
    start: PathPos,
    strategy: Strategy,
    drift: DriftBound,
    fp: Footprint,
    mut trace: Option<&mut Vec<EnuM>>,
    mut fly_shortcut: impl FnMut(&PathPos, &Step, UnitDir) -> Option<Crossing>,
) -> Result<RunOutcome, RunFailure> {
    let mut at = start;
    if let Some(t) = trace.as_deref_mut() {
        t.push(at.pos);
    }
    let mut out = RunOutcome {
        dist_m: 0.0,
        legs: 0,
        shortcuts: 0,
        fallbacks: 0,
    };
    // After a corridor relocalization at `r` (snap `snap_m` > 0 to the map point `at`): a
    // follow leg's first piece runs along the relocalizing segment from `at`, so the vehicle
    // flies from `r` straight to its first waypoint instead of via `at`: the triangle
    // `r`, `at`, waypoint lies within w of that segment (localized all the way).
    // The planner is told where the vehicle relocalized (`Strategy::step_fix`): `homeward`
    // may answer a shortcut flown from `r` itself (`Step::origin`).
    let mut corner: Option<(EnuM, f64)> = None;
    while out.legs <= MAX_LEGS {
        let cut = corner.take();
        let step = match cut {
            Some((r, _)) => strategy.step_fix(map, &at, r, drift, fp),
            None => strategy.step_in(map, &at, drift, fp),
        }
        .map_err(RunFailure::Planner)?;
        if step.case == Case::Fallback {
            out.fallbacks += 1;
        }
        let shortcut = match &step.leg {
            Leg::Arrived => return Ok(out),
            Leg::Follow { waypoints, end } => {
                let mut last = at.pos;
                for (i, &w) in waypoints.iter().enumerate() {
                    match cut {
                        Some((r, snap_m)) if i == 0 => {
                            // Replaces the snap already counted and the piece from `at`.
                            out.dist_m += r.dist(w) - snap_m;
                            if let Some(t) = trace.as_deref_mut() {
                                t.pop();
                            }
                        }
                        _ => out.dist_m += last.dist(w),
                    }
                    last = w;
                    if let Some(t) = trace.as_deref_mut() {
                        t.push(w);
                    }
                }
                at = *end;
                if step.then.is_some() {
                    // A committed launch: its shortcut is flown without planning again, as a
                    // leg of its own.
                    out.legs += 1;
                }
                step.then
            }
            Leg::Shortcut { direction } => {
                if let (Some(o), Some((r, snap_m))) = (step.origin, cut)
                    && o == r
                {
                    // Flown from the relocalization point: no flight to the map first.
                    out.dist_m -= snap_m;
                    at = PathPos {
                        pos: r,
                        seg: usize::MAX,
                    };
                    if let Some(t) = trace.as_deref_mut() {
                        t.pop();
                    }
                }
                Some(*direction)
            }
        };
        if let Some(direction) = shortcut {
            let Some(c) = fly_shortcut(&at, &step, direction) else {
                return Err(RunFailure::MissedMap { legs: out.legs });
            };
            out.dist_m += c.dist_m;
            out.shortcuts += 1;
            at = c.at;
            if c.snap_m > 0.0 {
                corner = Some((c.seen_at, c.snap_m));
            }
            if let Some(t) = trace.as_deref_mut() {
                if c.seen_at != at.pos {
                    t.push(c.seen_at);
                }
                t.push(at.pos);
            }
        }
        out.legs += 1;
    }
    Err(RunFailure::NoConvergence)
}

/// Graph `index` of a study: its vertices (goal first, GPS-loss point last).
pub fn random_graph(seed: u64, index: usize, vertices: usize, side_m: f64) -> Vec<EnuM> {
    let mut rng = graph_rng(seed, index);
    draw_vertices(&mut rng, vertices, side_m)
}

/// A random-walk flight path of `vertices` keyframes `step_m` apart, the heading changing by
/// up to `turn_rad` (uniform) between keyframes: a flight with turns rather than the paper's
/// chaotic graphs. Starts at the origin (the goal) heading in a random direction.
pub fn random_walk_path(seed: u64, vertices: usize, step_m: f64, turn_rad: f64) -> Vec<EnuM> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut heading_rad = rng.gen_range(0.0..std::f64::consts::TAU);
    let mut p = EnuM::new(0.0, 0.0);
    let mut out = Vec::with_capacity(vertices);
    out.push(p);
    for _ in 1..vertices {
        heading_rad += rng.gen_range(-turn_rad..=turn_rad);
        p = p + EnuM::new(heading_rad.sin(), heading_rad.cos()) * step_m;
        out.push(p);
    }
    out
}

/// Kinds of keyframe maps `homeward bench-step` times (goal first, GPS-loss point last).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BenchMap {
    /// [`random_walk_path`]: 5 m keyframe spacing, turns up to 0.3 rad.
    Walk,
    /// A random walk on a 5 m lattice (north, south, east or west at each keyframe): many
    /// repeated and collinear keyframes, edges flown again and again, junctions everywhere.
    Grid,
    /// A survey: back-and-forth passes 1 km long, 20 m apart, a keyframe every 5 m.
    Lawnmower,
    /// A straight line away from home, a keyframe every 5 m.
    Line,
}

impl BenchMap {
    /// Names accepted by [`BenchMap::parse`].
    pub const NAMES: [&'static str; 4] = ["walk", "grid", "lawnmower", "line"];

    /// From a name.
    pub fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "walk" => Self::Walk,
            "grid" => Self::Grid,
            "lawnmower" => Self::Lawnmower,
            "line" => Self::Line,
            _ => return None,
        })
    }

    /// The kind's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Walk => "walk",
            Self::Grid => "grid",
            Self::Lawnmower => "lawnmower",
            Self::Line => "line",
        }
    }

    /// Map `seed` of this kind with `vertices` keyframes (>= 2).
    pub fn path(self, seed: u64, vertices: usize) -> Vec<EnuM> {
        const STEP_M: f64 = 5.0;
        let vertices = vertices.max(2);
        match self {
            Self::Walk => random_walk_path(seed, vertices, STEP_M, 0.3),
            Self::Grid => {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let mut p = EnuM::new(0.0, 0.0);
                let mut out = Vec::with_capacity(vertices);
                out.push(p);
                for _ in 1..vertices {
                    let d = match rng.gen_range(0..4) {
                        0 => EnuM::new(STEP_M, 0.0),
                        1 => EnuM::new(-STEP_M, 0.0),
                        2 => EnuM::new(0.0, STEP_M),
                        _ => EnuM::new(0.0, -STEP_M),
                    };
                    p = p + d;
                    out.push(p);
                }
                out
            }
            Self::Lawnmower => {
                const ROW_M: f64 = 1000.0;
                const GAP_M: f64 = 20.0;
                let per_row = (ROW_M / STEP_M) as usize; // keyframes per pass
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let home = EnuM::new(rng.gen_range(-200.0..0.0), rng.gen_range(-200.0..0.0));
                let mut out = Vec::with_capacity(vertices);
                out.push(home);
                let mut k = 0usize;
                while out.len() < vertices {
                    let row = k / (per_row + 1);
                    let i = k % (per_row + 1);
                    let x = if row % 2 == 0 {
                        i as f64
                    } else {
                        (per_row - i) as f64
                    } * STEP_M;
                    out.push(EnuM::new(x, row as f64 * GAP_M));
                    k += 1;
                }
                out
            }
            Self::Line => (0..vertices)
                .map(|i| EnuM::new(i as f64 * STEP_M, 0.0))
                .collect(),
        }
    }
}

fn graph_rng(seed: u64, index: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index as u64);
    rng
}

fn draw_vertices(rng: &mut impl Rng, vertices: usize, side_m: f64) -> Vec<EnuM> {
    (0..vertices)
        .map(|_| EnuM::new(rng.gen_range(0.0..side_m), rng.gen_range(0.0..side_m)))
        .collect()
}

/// Kinds of mapped paths the study draws. The first keyframe is home (the goal), the last
/// the GPS-loss point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum GraphFamily {
    /// The paper's: `vertices` points uniform in the square, joined in the order drawn.
    Random,
    /// A survey: out from home to a random rectangle in the square, back-and-forth passes
    /// over it (`vertices / 2` passes), the GPS lost at a random point of the last pass.
    Lawnmower,
    /// A waypoint mission with turns: legs of 10-30 % of the side, heading changing by up to
    /// 120 degrees at each waypoint, kept inside the square; lost at the last waypoint.
    Mission,
    /// An orbit: out to a point of interest, then around it on a circle of 10-25 % of the
    /// side (`vertices - 2` keyframes on up to 1.5 turns); lost on the circle.
    Orbit,
}

impl GraphFamily {
    /// Names accepted by [`GraphFamily::parse`].
    pub const NAMES: [&'static str; 4] = ["random", "lawnmower", "mission", "orbit"];

    /// From a name.
    pub fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "random" => Self::Random,
            "lawnmower" => Self::Lawnmower,
            "mission" => Self::Mission,
            "orbit" => Self::Orbit,
            _ => return None,
        })
    }

    /// The family's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Random => "random",
            Self::Lawnmower => "lawnmower",
            Self::Mission => "mission",
            Self::Orbit => "orbit",
        }
    }

    /// Draws one path of about `vertices` keyframes in a square of side `side_m`.
    pub fn draw(self, rng: &mut impl Rng, vertices: usize, side_m: f64) -> Vec<EnuM> {
        let vertices = vertices.max(2);
        let inside = |p: EnuM| EnuM::new(p.x.clamp(0.0, side_m), p.y.clamp(0.0, side_m));
        match self {
            Self::Random => draw_vertices(rng, vertices, side_m),
            Self::Lawnmower => {
                let home = EnuM::new(rng.gen_range(0.0..side_m), rng.gen_range(0.0..side_m));
                let w = rng.gen_range(0.3..0.7) * side_m;
                let h = rng.gen_range(0.3..0.7) * side_m;
                let corner = EnuM::new(
                    rng.gen_range(0.0..side_m - w),
                    rng.gen_range(0.0..side_m - h),
                );
                let passes = (vertices / 2).max(2);
                let mut out = vec![home];
                for k in 0..passes {
                    let y = corner.y + h * k as f64 / (passes - 1) as f64;
                    let (x0, x1) = if k % 2 == 0 {
                        (corner.x, corner.x + w)
                    } else {
                        (corner.x + w, corner.x)
                    };
                    out.push(EnuM::new(x0, y));
                    if k + 1 == passes {
                        out.push(EnuM::new(x0 + (x1 - x0) * rng.gen_range(0.1..1.0), y));
                    } else {
                        out.push(EnuM::new(x1, y));
                    }
                }
                out
            }
            Self::Mission => {
                let mut p = EnuM::new(rng.gen_range(0.0..side_m), rng.gen_range(0.0..side_m));
                let mut heading = rng.gen_range(0.0..std::f64::consts::TAU);
                let mut out = vec![p];
                for _ in 1..vertices {
                    heading += rng.gen_range(-120f64.to_radians()..120f64.to_radians());
                    let len = rng.gen_range(0.1..0.3) * side_m;
                    let next = inside(p + EnuM::new(heading.sin(), heading.cos()) * len);
                    if next == p {
                        heading += std::f64::consts::PI;
                        continue;
                    }
                    p = next;
                    out.push(p);
                }
                if out.len() < 2 {
                    out.push(inside(p + EnuM::new(1.0, 1.0) * (0.1 * side_m)));
                }
                out
            }
            Self::Orbit => {
                let home = EnuM::new(rng.gen_range(0.0..side_m), rng.gen_range(0.0..side_m));
                let r = rng.gen_range(0.1..0.25) * side_m;
                let centre = EnuM::new(rng.gen_range(r..side_m - r), rng.gen_range(r..side_m - r));
                let n = vertices.saturating_sub(2).max(3);
                let turns = rng.gen_range(0.5..1.5);
                let a0 = rng.gen_range(0.0..std::f64::consts::TAU);
                let sense = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
                let mut out = vec![home];
                for k in 0..=n {
                    let a = a0 + sense * std::f64::consts::TAU * turns * k as f64 / n as f64;
                    out.push(centre + EnuM::new(a.cos(), a.sin()) * r);
                }
                out
            }
        }
    }
}

/// Graph `index` of a study of `family` (see [`random_graph`] for the paper's family).
pub fn family_graph(
    family: GraphFamily,
    seed: u64,
    index: usize,
    vertices: usize,
    side_m: f64,
) -> Vec<EnuM> {
    let mut rng = graph_rng(seed, index);
    family.draw(&mut rng, vertices, side_m)
}

/// The flights of graph `index` of a study, as flown by [`run_study`] (same random draws):
/// for each of the first `runs` runs, the points flown through and the distance.
pub fn trace_graph(cfg: &StudyConfig, index: usize, runs: usize) -> Vec<(Vec<EnuM>, Option<f64>)> {
    let mut rng = graph_rng(cfg.seed, index);
    let pts = cfg.family.draw(&mut rng, cfg.vertices, cfg.side_m);
    let Ok(map) = MappedPath::new(pts) else {
        return Vec::new();
    };
    (0..runs.min(cfg.runs))
        .map(|_| {
            let mut trace = Vec::new();
            let r = fly_home_traced(
                &map,
                map.end(),
                cfg.strategy,
                cfg.drift,
                cfg.flight,
                &mut rng,
                Some(&mut trace),
            );
            (trace, r.ok().map(|o| o.dist_m))
        })
        .collect()
}

/// One graph's result.
#[derive(Debug, Clone, Serialize)]
pub struct GraphResult {
    /// Index of the graph (regenerate it with [`random_graph`]).
    pub graph: usize,
    /// Direct distance GPS-loss point to goal, metres.
    pub direct_m: f64,
    /// Travel distance ratio r_d (eq. 7) over the successful runs; `None` if none succeeded.
    pub ratio: Option<f64>,
    /// Runs that reached the goal.
    pub ok_runs: usize,
    /// Runs whose shortcut missed the map.
    pub missed_map: usize,
    /// Runs that did not converge (or whose planner failed).
    pub no_convergence: usize,
    /// Mean legs per successful run.
    pub mean_legs: f64,
    /// Mean shortcut legs per successful run.
    pub mean_shortcuts: f64,
    /// Fallback legs over all runs (see [`Case::Fallback`]).
    pub fallbacks: usize,
}

fn run_graph(cfg: &StudyConfig, index: usize) -> GraphResult {
    let mut rng = graph_rng(cfg.seed, index);
    let pts = cfg.family.draw(&mut rng, cfg.vertices, cfg.side_m);
    let direct_m = pts[0].dist(pts[pts.len() - 1]);
    let mut res = GraphResult {
        graph: index,
        direct_m,
        ratio: None,
        ok_runs: 0,
        missed_map: 0,
        no_convergence: 0,
        mean_legs: 0.0,
        mean_shortcuts: 0.0,
        fallbacks: 0,
    };
    let map = match MappedPath::new(pts) {
        Ok(m) => m,
        Err(_) => {
            res.no_convergence = cfg.runs;
            return res;
        }
    };
    let (mut sum_m, mut legs, mut shortcuts) = (0.0, 0usize, 0usize);
    for _ in 0..cfg.runs {
        match fly_home_model(
            &map,
            map.end(),
            cfg.strategy,
            cfg.drift,
            cfg.flight,
            &mut rng,
        ) {
            Ok(o) => {
                res.ok_runs += 1;
                sum_m += o.dist_m;
                legs += o.legs;
                shortcuts += o.shortcuts;
                res.fallbacks += o.fallbacks;
            }
            Err(RunFailure::MissedMap { .. }) => res.missed_map += 1,
            Err(_) => res.no_convergence += 1,
        }
    }
    if res.ok_runs > 0 {
        let n = res.ok_runs as f64;
        res.ratio = Some(if direct_m > 0.0 {
            sum_m / n / direct_m
        } else {
            1.0
        });
        res.mean_legs = legs as f64 / n;
        res.mean_shortcuts = shortcuts as f64 / n;
    }
    res
}

/// The study's summary.
#[derive(Debug, Clone, Serialize)]
pub struct StudyReport {
    /// Strategy name.
    pub strategy: String,
    /// Graph family.
    pub family: String,
    /// Heading-error model of the flown shortcuts.
    pub drift_model: String,
    /// What relocalizes a flown shortcut.
    pub crossing: String,
    /// Relocalization radius w, metres (0: the line model).
    pub reloc_radius_m: f64,
    /// Vertices per graph.
    pub vertices: usize,
    /// Square side, metres.
    pub side_m: f64,
    /// Graphs.
    pub graphs: usize,
    /// Runs per graph.
    pub runs: usize,
    /// alpha, degrees.
    pub alpha_deg: f64,
    /// Seed.
    pub seed: u64,
    /// Median of r_d over graphs (linear interpolation between order statistics).
    pub p50: f64,
    /// 95 % quantile of r_d.
    pub p95: f64,
    /// 99 % quantile of r_d.
    pub p99: f64,
    /// Mean of r_d.
    pub mean: f64,
    /// Largest r_d.
    pub max: f64,
    /// Failed runs in all (missed map + no convergence).
    pub failures: usize,
    /// Runs whose shortcut missed the map.
    pub missed_map: usize,
    /// Runs that did not converge.
    pub no_convergence: usize,
    /// Mean legs per run.
    pub mean_legs: f64,
    /// Mean shortcut legs per run.
    pub mean_shortcuts: f64,
    /// Fallback legs in all runs (no case of the algorithm applied; see [`Case::Fallback`]).
    pub fallbacks: usize,
    /// Indices of the graphs with the largest r_d, worst first (up to 5).
    pub worst_graphs: Vec<usize>,
    /// Wall time of the study, seconds.
    pub wall_s: f64,
    /// Worker threads used.
    pub threads: usize,
}

/// Quantile `q` in [0, 1] of sorted data, linear interpolation (Hyndman-Fan type 7, as
/// numpy's default). NaN for empty data.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let h = (sorted.len() - 1) as f64 * q;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Runs the study on `threads` worker threads (0: all cores), calling `tick` after each graph.
pub fn run_study(
    cfg: &StudyConfig,
    threads: usize,
    tick: &(dyn Fn() + Sync),
) -> Result<(StudyReport, Vec<GraphResult>), rayon::ThreadPoolBuildError> {
    let started = Instant::now();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let per_graph: Vec<GraphResult> = pool.install(|| {
        (0..cfg.graphs)
            .into_par_iter()
            .map(|i| {
                let r = run_graph(cfg, i);
                tick();
                r
            })
            .collect()
    });
    let wall_s = started.elapsed().as_secs_f64();
    let mut ratios: Vec<f64> = per_graph.iter().filter_map(|g| g.ratio).collect();
    ratios.sort_by(f64::total_cmp);
    let mut by_ratio: Vec<&GraphResult> = per_graph.iter().filter(|g| g.ratio.is_some()).collect();
    by_ratio.sort_by(|a, b| b.ratio.unwrap_or(0.0).total_cmp(&a.ratio.unwrap_or(0.0)));
    let missed_map = per_graph.iter().map(|g| g.missed_map).sum();
    let no_convergence = per_graph.iter().map(|g| g.no_convergence).sum();
    let ok: usize = per_graph.iter().map(|g| g.ok_runs).sum();
    let legs: f64 = per_graph
        .iter()
        .map(|g| g.mean_legs * g.ok_runs as f64)
        .sum();
    let shortcuts: f64 = per_graph
        .iter()
        .map(|g| g.mean_shortcuts * g.ok_runs as f64)
        .sum();
    let report = StudyReport {
        strategy: cfg.strategy.name().to_string(),
        family: cfg.family.name().to_string(),
        drift_model: cfg.flight.drift.name().to_string(),
        crossing: cfg.flight.crossing.name().to_string(),
        reloc_radius_m: cfg.flight.reloc_radius_m,
        vertices: cfg.vertices,
        side_m: cfg.side_m,
        graphs: cfg.graphs,
        runs: cfg.runs,
        alpha_deg: cfg.drift.alpha_deg(),
        seed: cfg.seed,
        p50: quantile(&ratios, 0.50),
        p95: quantile(&ratios, 0.95),
        p99: quantile(&ratios, 0.99),
        mean: ratios.iter().sum::<f64>() / ratios.len().max(1) as f64,
        max: ratios.last().copied().unwrap_or(f64::NAN),
        failures: missed_map + no_convergence,
        missed_map,
        no_convergence,
        mean_legs: legs / ok.max(1) as f64,
        mean_shortcuts: shortcuts / ok.max(1) as f64,
        fallbacks: per_graph.iter().map(|g| g.fallbacks).sum(),
        worst_graphs: by_ratio.iter().take(5).map(|g| g.graph).collect(),
        wall_s,
        threads: pool.current_num_threads(),
    };
    Ok((report, per_graph))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate_like_numpy() {
        let d = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile(&d, 0.5), 2.5);
        assert_eq!(quantile(&d, 0.0), 1.0);
        assert_eq!(quantile(&d, 1.0), 4.0);
        assert!((quantile(&d, 0.95) - 3.85).abs() < 1e-12);
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let cfg = StudyConfig {
            vertices: 10,
            side_m: 500.0,
            graphs: 40,
            runs: 5,
            drift: DriftBound::from_ratio(0.05).unwrap(),
            seed: 7,
            strategy: Strategy::Paper,
            flight: FlightModel::default(),
            family: GraphFamily::Random,
        };
        let (a, ga) = run_study(&cfg, 1, &|| {}).unwrap();
        let (b, gb) = run_study(&cfg, 2, &|| {}).unwrap();
        assert_eq!(
            (a.p50, a.p95, a.p99, a.failures),
            (b.p50, b.p95, b.p99, b.failures)
        );
        let ra: Vec<_> = ga.iter().map(|g| g.ratio).collect();
        let rb: Vec<_> = gb.iter().map(|g| g.ratio).collect();
        assert_eq!(ra, rb);
    }

    #[test]
    fn a_corridor_relocalization_cuts_the_corner_to_the_next_waypoint() {
        // Goal (0, 0), its edge north; start 100 m east. With w = 5.1 m `homeward` flies west
        // (the corridor closes the drift area). At -alpha (towards the north-west) the ray
        // enters the goal edge's corridor at r = (5.1, y), relocalizes, and the follow leg to
        // the goal is flown from r straight to the goal: 100 m-ish + |r|, not + 5.1 + y.
        let map = MappedPath::new(vec![
            EnuM::new(0., 0.),
            EnuM::new(0., 50.),
            EnuM::new(100., 50.),
            EnuM::new(100., 0.),
        ])
        .unwrap();
        let drift = DriftBound::from_deg(2.862).unwrap();
        let model = FlightModel {
            drift: DriftModel::ExtremeRight,
            reloc_radius_m: 5.1,
            ..FlightModel::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut trace = Vec::new();
        let o = fly_home_traced(
            &map,
            map.end(),
            Strategy::Homeward,
            drift,
            model,
            &mut rng,
            Some(&mut trace),
        )
        .unwrap();
        let s = map.end().pos;
        let a = drift.alpha_rad();
        let r = EnuM::new(5.1, (100.0 - 5.1) * a.tan());
        let want = s.dist(r) + r.norm();
        assert!(
            (o.dist_m - want).abs() < 1e-9,
            "{} vs {want}; {trace:?}",
            o.dist_m
        );
        assert_eq!(trace.len(), 3, "{trace:?}");
        assert!(
            trace[1].dist(r) < 1e-9 && trace[2] == map.goal(),
            "{trace:?}"
        );
    }

    #[test]
    fn no_flight_is_shorter_than_the_straight_line_with_a_corridor() {
        for graph in 0..40 {
            let map = MappedPath::new(random_graph(5, graph, 10, 500.0)).unwrap();
            let direct = map.goal().dist(map.end().pos);
            for w in [0.0, 1.0, 5.0, 20.0, 80.0] {
                for strategy in [Strategy::Homeward, Strategy::Paper] {
                    let model = FlightModel {
                        reloc_radius_m: w,
                        ..FlightModel::default()
                    };
                    let mut rng = ChaCha8Rng::seed_from_u64(graph as u64);
                    let drift = DriftBound::from_ratio(0.05).unwrap();
                    if let Ok(o) = fly_home_model(&map, map.end(), strategy, drift, model, &mut rng)
                    {
                        assert!(
                            o.dist_m >= direct * (1.0 - 1e-12),
                            "graph {graph}, w {w}, {strategy}: {} < {direct}",
                            o.dist_m
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn retrace_flies_exactly_the_mapped_path() {
        let pts = random_graph(3, 0, 10, 500.0);
        let map = MappedPath::new(pts).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let o = fly_home(
            &map,
            map.end(),
            Strategy::Retrace,
            DriftBound::from_deg(3.0).unwrap(),
            &mut rng,
        )
        .unwrap();
        let along = map.way_home_length_m(&map.end());
        assert!((o.dist_m - along).abs() < 1e-9 * along);
        assert_eq!((o.legs, o.shortcuts, o.fallbacks), (1, 0, 0));
    }
}
