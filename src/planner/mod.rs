//! The homing planner: pure geometry, no IO, no clock.
//!
//! The mapped path (the paper's graph G: keyframes in flight order, goal first) lives in a
//! local metric frame ([`EnuM`]: x east, y north, metres). One planning step takes the map,
//! the vehicle's position on it and the drift bound, and returns the next [`Leg`]:
//! * [`Leg::Arrived`]: the position is the goal;
//! * [`Leg::Follow`]: fly localized along mapped edges through the waypoints;
//! * [`Leg::Shortcut`]: fly a unit direction through unmapped area until the mapped path is
//!   crossed, where the camera relocalizes and the next step is planned.
//!
//! Strategies ([`Strategy`]): `homeward` (the default) keeps the paper's guarantee and picks
//! legs by expected cost ([`costed`]); `paper` is section 4 of the seed paper, faithfully
//! ([`paper`]); `retrace` flies the mapped path back, the naive baseline the paper names;
//! `retrace-pruned` flies the shortest route over the junction network ([`network`]).
//!
//! # Layout
//! * [`geom`]: points, directions and the exact orientation predicate.
//! * [`path`]: the mapped path and positions on it.
//! * `cone`: the drift area and the temporary graph G_t, evaluated with exact predicates.
//! * [`paper`]: the paper's three cases (direct, ray-to-ray, rotate).
//! * [`flight`]: where a ray from a position first crosses the mapped path, or first
//!   relocalizes with a footprint corridor (used by the study and by the safety checks).
//! * [`corridor`]: the safety check of a drift area closed by the footprint corridor.

mod cone;
pub mod corridor;
pub mod costed;
pub mod flight;
pub mod geom;
pub mod network;
pub mod paper;
pub mod path;

pub use geom::{EnuM, UnitDir};
pub use path::{MappedPath, PathPos};

use std::fmt;
use std::str::FromStr;

/// Errors of the planner. Every message names the offending field or value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// The map has no keyframe.
    #[error("keyframes: empty; the first keyframe is the goal, at least one is needed")]
    EmptyMap,
    /// A coordinate is NaN, infinite or absurdly large.
    #[error("{field}: coordinate ({}, {}) is not finite or exceeds {} m", value.x, value.y, path::MAX_COORD_M)]
    BadCoordinate {
        /// Which input (e.g. `keyframes[3]`).
        field: String,
        /// The value given.
        value: EnuM,
    },
    /// The maximal angular drift is outside (0, 90) degrees.
    #[error("alpha_deg: {alpha_deg} is outside (0, 90) degrees")]
    BadAlpha {
        /// The value given, degrees.
        alpha_deg: f64,
    },
    /// `edge` names a segment the map does not have.
    #[error("edge: {edge} is out of range; the map has {segments} segment(s), numbered from 0")]
    EdgeOutOfRange {
        /// The value given.
        edge: usize,
        /// Segments in the map.
        segments: usize,
    },
    /// The position given as lying on `edge` is off it.
    #[error(
        "position: {off_m} m off edge {edge} (tolerance {tol_m} m); project it on the edge first"
    )]
    NotOnEdge {
        /// The edge given.
        edge: usize,
        /// Distance from the edge, metres.
        off_m: f64,
        /// Accepted distance, metres.
        tol_m: f64,
    },
    /// No case of the algorithm produced a leg (the convergence proof's claim failed).
    #[error(
        "no safe leg: tried {cones_tried} drift areas without a direct or valid ray-to-ray connection"
    )]
    NoSafeLeg {
        /// Drift areas evaluated.
        cones_tried: usize,
    },
    /// An unknown strategy name.
    #[error("strategy: unknown {0:?}; known: {known}", known = Strategy::NAMES.join(", "))]
    UnknownStrategy(String),
    /// The relocalization radius is negative, NaN or infinite.
    #[error("reloc_radius_m: {reloc_radius_m} is not a finite length >= 0 m")]
    BadRelocRadius {
        /// The value given, metres.
        reloc_radius_m: f64,
    },
}

/// The camera's relocalization footprint: relocalization happens when the vehicle comes
/// within `reloc_radius_m` (w) of a mapped segment it was not already seeing, or crosses a
/// mapped segment (see [`flight::first_reloc`] for the exact definition). w = 0 is the paper's
/// line model: relocalization where the flown line meets a mapped segment.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Footprint {
    /// w, metres, finite and >= 0.
    reloc_radius_m: f64,
}

impl Footprint {
    /// The line model (w = 0).
    pub const LINE: Footprint = Footprint {
        reloc_radius_m: 0.0,
    };

    /// A footprint of radius `reloc_radius_m`; must be finite and >= 0.
    pub fn new(reloc_radius_m: f64) -> Result<Self, PlanError> {
        if !(reloc_radius_m.is_finite() && reloc_radius_m >= 0.0) {
            return Err(PlanError::BadRelocRadius { reloc_radius_m });
        }
        Ok(Self {
            // -0.0 is the line model too.
            reloc_radius_m: reloc_radius_m.max(0.0),
        })
    }

    /// w, metres.
    pub fn radius_m(self) -> f64 {
        self.reloc_radius_m
    }

    /// The line model?
    pub fn is_line(self) -> bool {
        self.reloc_radius_m == 0.0
    }
}

/// The maximal angular drift of visual odometry, alpha: the heading error is bounded by it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftBound {
    alpha_rad: f64,
}

impl DriftBound {
    /// From degrees; must be in (0, 90).
    pub fn from_deg(alpha_deg: f64) -> Result<Self, PlanError> {
        if !(alpha_deg > 0.0 && alpha_deg < 90.0) {
            return Err(PlanError::BadAlpha { alpha_deg });
        }
        Ok(Self {
            alpha_rad: alpha_deg.to_radians(),
        })
    }

    /// From a drift ratio (lateral error per distance flown): alpha = atan(ratio).
    pub fn from_ratio(ratio: f64) -> Result<Self, PlanError> {
        Self::from_deg(ratio.atan().to_degrees())
    }

    /// alpha, radians.
    pub fn alpha_rad(self) -> f64 {
        self.alpha_rad
    }

    /// alpha, degrees.
    pub fn alpha_deg(self) -> f64 {
        self.alpha_rad.to_degrees()
    }

    /// Half-angle of the drift areas the planner evaluates, radians: alpha widened by a
    /// relative 1e-9 plus 1e-12 rad (and kept below pi/2). The margin makes a shortcut safe
    /// *at* the drift extremes: a rotation puts a boundary ray of the true alpha exactly on a
    /// vertex, and the flown ray at exactly +-alpha must still cross the barrier the planner
    /// found, whatever the last bit of the computed directions. It is far above the rounding of
    /// the directions (~1e-16 rad) and far below any physical meaning.
    pub fn planning_half_angle_rad(self) -> f64 {
        let widened = self.alpha_rad * (1.0 + 1e-9) + 1e-12;
        widened.min(0.5 * (self.alpha_rad + std::f64::consts::FRAC_PI_2))
    }
}

/// Which of the algorithm's cases produced a leg.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Case {
    /// At the goal.
    Arrived,
    /// Direct connection: the mapped way home lies in the drift area.
    Direct,
    /// Ray-to-ray connection: a mapped piece closes the drift area.
    RayToRay,
    /// Retrace: the whole mapped way home (the `retrace` strategy).
    Retrace,
    /// No case of the algorithm applied (degenerate geometry the paper's proof does not
    /// cover): the mapped way home is followed instead.
    Fallback,
    /// The shortest localized route home over the junction network.
    Route,
    /// Follow the route home to a better point to leave it from.
    Launch,
    /// A shortcut whose drift area is closed by the footprint corridor: every heading in it
    /// crosses a mapped segment or enters the corridor of one ([`Footprint`]).
    Corridor,
}

impl Case {
    /// Name used in JSON answers.
    pub fn name(self) -> &'static str {
        match self {
            Case::Arrived => "arrived",
            Case::Direct => "direct",
            Case::RayToRay => "ray_to_ray",
            Case::Retrace => "retrace",
            Case::Fallback => "fallback",
            Case::Route => "route",
            Case::Launch => "launch",
            Case::Corridor => "corridor",
        }
    }
}

/// The next leg to fly.
#[derive(Debug, Clone, PartialEq)]
pub enum Leg {
    /// At the goal.
    Arrived,
    /// Fly localized along mapped edges through `waypoints`; the last one is `end`, where the
    /// next step is planned.
    Follow {
        /// Waypoints on the mapped path, in order, not including the current position.
        waypoints: Vec<EnuM>,
        /// Where the leg ends, as a position on the map.
        end: PathPos,
    },
    /// Fly this direction until the mapped path is crossed.
    Shortcut {
        /// Unit direction, ENU.
        direction: UnitDir,
    },
}

/// One planning step's answer: the leg and how it was found.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// What to fly.
    pub leg: Leg,
    /// The case that produced it.
    pub case: Case,
    /// Rotation of the drift area from the goal direction, radians (counter-clockwise
    /// positive); 0 unless the rotate case was needed.
    pub rotation_rad: f64,
    /// Drift areas evaluated to find the leg.
    pub cones_tried: usize,
    /// For a ray-to-ray shortcut: the piece of mapped path that closes the drift area.
    pub barrier: Option<BarrierInfo>,
    /// For a follow leg to a launch point ([`Case::Launch`]): the shortcut to fly from its
    /// end, without planning again. A client that re-plans at the launch point instead may get
    /// a different answer, but one that still makes progress from there (see [`costed`]).
    pub then: Option<UnitDir>,
    /// For a shortcut planned after a corridor relocalization ([`Strategy::step_fix`]): the
    /// point to fly it from, the relocalization point itself (off the map, within w of it),
    /// instead of the map position the step was asked for. `None`: fly from there.
    pub origin: Option<EnuM>,
}

/// The piece of mapped path that closes a shortcut's drift area (diagnostics).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BarrierInfo {
    /// Where it starts along the path (segment index + fraction).
    pub from_t: f64,
    /// Where it ends along the path (segment index + fraction), `>= from_t`.
    pub to_t: f64,
    /// All its vertices are closer to the goal than the start (eq. 6).
    pub close: bool,
    /// It lies in the goal's component of the temporary graph.
    pub goal_connected: bool,
}

impl Step {
    fn new(leg: Leg, case: Case) -> Self {
        Self {
            leg,
            case,
            rotation_rad: 0.0,
            cones_tried: 0,
            barrier: None,
            then: None,
            origin: None,
        }
    }
}

/// A homing strategy, selectable by name (`homeward study --strategy`, `"strategy"` in
/// `homeward plan`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strategy {
    /// The project's planner: the paper's guarantee, legs chosen by expected cost
    /// ([`costed`]).
    Homeward,
    /// Section 4 of the seed paper.
    Paper,
    /// Fly the mapped path back to the goal.
    Retrace,
    /// Fly the shortest localized route back over the junction network (loops pruned where
    /// the path crosses itself, as ArduPilot's SmartRTL prunes loops).
    RetracePruned,
    /// The one-step lookahead of issue 13 ([`costed::reference_step`]): a yardstick for
    /// the study (safe, but with no progress rule), not for flight.
    Lookahead,
}

impl Strategy {
    /// Names accepted by [`FromStr`].
    pub const NAMES: [&'static str; 5] = [
        "homeward",
        "paper",
        "retrace",
        "retrace-pruned",
        "lookahead",
    ];

    /// The project's default strategy.
    pub const DEFAULT: Strategy = Strategy::Homeward;

    /// The strategy's name.
    pub fn name(self) -> &'static str {
        match self {
            Strategy::Homeward => "homeward",
            Strategy::Paper => "paper",
            Strategy::Retrace => "retrace",
            Strategy::RetracePruned => "retrace-pruned",
            Strategy::Lookahead => "lookahead",
        }
    }

    /// One planning step from `at` on `map`, in the line model ([`Footprint::LINE`]).
    pub fn step(
        self,
        map: &MappedPath,
        at: &PathPos,
        drift: DriftBound,
    ) -> Result<Step, PlanError> {
        self.step_in(map, at, drift, Footprint::LINE)
    }

    /// One planning step from `at` on `map` for a camera with relocalization footprint
    /// `footprint`. Only `homeward` counts on the corridor (its safety check and its costs);
    /// the other strategies plan as in the line model, whose legs stay safe with any
    /// footprint (a crossing relocalizes in both).
    pub fn step_in(
        self,
        map: &MappedPath,
        at: &PathPos,
        drift: DriftBound,
        footprint: Footprint,
    ) -> Result<Step, PlanError> {
        if at.pos.dist(map.goal()) <= map.snap_eps_m() {
            return Ok(Step::new(Leg::Arrived, Case::Arrived));
        }
        match self {
            Strategy::Homeward => costed::step_in(map, at, drift, footprint),
            Strategy::Paper => paper::step(map, at, drift),
            Strategy::Retrace => Ok(retrace(map, at)),
            Strategy::RetracePruned => Ok(retrace_pruned(map, at)),
            Strategy::Lookahead => costed::reference_step(map, at, drift),
        }
    }
}

impl Strategy {
    /// One planning step after a corridor relocalization: the vehicle relocalized at
    /// `seen_at`, off the map, within w of the map position `at`. `homeward` may answer a
    /// shortcut to fly from `seen_at` itself ([`Step::origin`]), safe by the corridor
    /// ([`corridor::closes`]) and costed from there, against flying to `at` first and
    /// planning from it; every other answer (and every other strategy's) is planned from
    /// `at`, and the vehicle flies to `at` (or, for a follow leg, straight to its first
    /// waypoint). Equal to [`Strategy::step_in`] when `seen_at` is `at` or w = 0.
    pub fn step_fix(
        self,
        map: &MappedPath,
        at: &PathPos,
        seen_at: EnuM,
        drift: DriftBound,
        footprint: Footprint,
    ) -> Result<Step, PlanError> {
        if self != Strategy::Homeward
            || footprint.is_line()
            || seen_at == at.pos
            || at.pos.dist(map.goal()) <= map.snap_eps_m()
        {
            return self.step_in(map, at, drift, footprint);
        }
        costed::step_from_fix(
            map,
            at,
            seen_at,
            drift,
            footprint,
            &costed::Params::default(),
        )
    }
}

impl FromStr for Strategy {
    type Err = PlanError;
    fn from_str(s: &str) -> Result<Self, PlanError> {
        match s {
            "homeward" => Ok(Strategy::Homeward),
            "paper" => Ok(Strategy::Paper),
            "retrace" => Ok(Strategy::Retrace),
            "retrace-pruned" => Ok(Strategy::RetracePruned),
            "lookahead" => Ok(Strategy::Lookahead),
            other => Err(PlanError::UnknownStrategy(other.to_string())),
        }
    }
}

impl fmt::Display for Strategy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The whole mapped way home as one follow leg.
fn retrace(map: &MappedPath, at: &PathPos) -> Step {
    let goal_pos = PathPos {
        pos: map.goal(),
        seg: 0,
    };
    Step::new(
        Leg::Follow {
            waypoints: map.way_home(at),
            end: goal_pos,
        },
        Case::Retrace,
    )
}

/// The shortest localized route home over the junction network, as one follow leg.
fn retrace_pruned(map: &MappedPath, at: &PathPos) -> Step {
    Step::new(
        Leg::Follow {
            waypoints: map.network().route_home(map, at),
            end: PathPos {
                pos: map.goal(),
                seg: 0,
            },
        },
        Case::Route,
    )
}
