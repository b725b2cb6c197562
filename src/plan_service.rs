//! `homeward plan`: a JSON-lines planning service. One request per input line, one answer
//! line per request, flushed at once; a bad request gets `{"error": "..."}` and the service
//! keeps answering.
//!
//! Request: `{"keyframes": [[x,y], ...], "position": [x,y], "alpha_deg": a, "edge": k,
//! "strategy": "paper", "reloc_radius_m": 5}` in the local frame (x east, y north, metres). `keyframes[0]` is the
//! goal; consecutive keyframes are joined. With `edge`, the position lies on the segment
//! `keyframes[k]..keyframes[k+1]` (a relocalization point); without it the position is the
//! GPS-loss point, joined to the last keyframe (it may equal it). `reloc_radius_m` (default
//! 0, the line model) is the camera footprint's relocalization radius w, metres: the planner
//! may count on relocalizing when the vehicle comes within w of a mapped segment (see
//! [`crate::planner::flight::first_reloc`]); a `"case": "corridor"` shortcut relies on it.
//! After such a relocalization, `"relocalized_at": [x,y]` (with `edge`; `position` is the
//! closest point of the edge, within w) tells where the vehicle is: the answer may then be
//! a shortcut with `"origin": [x,y]`, to fly from there; any other answer is flown from
//! `position` (a follow leg may go straight from `relocalized_at` to its first waypoint).
//!
//! Answer: `{"leg":"arrived"}`, `{"leg":"follow","waypoints":[[x,y],...],"end_edge":k}`
//! (`end_edge`: the segment the last waypoint lies on, the `edge` to ask again with) or
//! `{"leg":"shortcut","direction":[dx,dy]}`, with diagnostics `strategy`, `case`,
//! `rotation_deg`, `cones_tried`.

use crate::planner::{DriftBound, EnuM, Footprint, Leg, MappedPath, PlanError, Strategy};
use serde::Deserialize;
use serde_json::{Value, json};
use std::io::{self, BufRead, Write};

/// One request line.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Request {
    /// Keyframe positions, goal first, metres.
    keyframes: Vec<[f64; 2]>,
    /// The vehicle's position, metres.
    position: [f64; 2],
    /// Maximal angular drift, degrees, in (0, 90).
    alpha_deg: f64,
    /// The segment the position lies on, if it is a relocalization point.
    #[serde(default)]
    edge: Option<usize>,
    /// Strategy name; the project's default if absent.
    #[serde(default)]
    strategy: Option<String>,
    /// Relocalization radius of the camera footprint, metres; 0 (the line model) if absent.
    #[serde(default, deserialize_with = "named_f64::reloc_radius_m")]
    reloc_radius_m: f64,
    /// Where the vehicle relocalized on entering the corridor of `edge`, metres: within
    /// `reloc_radius_m` of `position` (its closest point on the edge). Needs `edge`.
    #[serde(default)]
    relocalized_at: Option<[f64; 2]>,
}

/// Number fields whose type errors name the field (serde's own message does not).
mod named_f64 {
    use serde::{Deserialize, Deserializer, de::Error};

    pub fn reloc_radius_m<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        f64::deserialize(d).map_err(|e| D::Error::custom(format!("reloc_radius_m: {e}")))
    }
}

fn pt(p: [f64; 2]) -> EnuM {
    EnuM::new(p[0], p[1])
}

fn error(msg: impl std::fmt::Display) -> Value {
    json!({ "error": msg.to_string() })
}

/// Error messages are cut to this many characters (a 100 MB value is not echoed back).
const MAX_ERROR_CHARS: usize = 300;

/// The longest request line read, bytes: a million keyframes written with full precision
/// (~40 bytes each) fit; the rest of a longer line is skipped unread and refused.
pub const MAX_REQUEST_BYTES: usize = 64 << 20;

/// The most keyframes a request may hold.
pub const MAX_KEYFRAMES: usize = 2_000_000;

/// The largest `reloc_radius_m` taken, metres (a camera footprint, not a continent).
const MAX_RELOC_RADIUS_M: f64 = 10_000.0;

/// The request field a parse error at byte `at` of `line` is in: the last `"key":` before it.
fn field_at(line: &str, at: usize) -> Option<&str> {
    let head = line.get(..at.min(line.len()))?;
    let colon = head.rfind("\":")?;
    let open = head[..colon].rfind('"')?;
    Some(&head[open + 1..colon])
}

/// A parse error, naming the field and short.
fn parse_error(line: &str, e: &serde_json::Error) -> String {
    // serde_json counts columns in characters from 1; byte offsets differ only for non-ASCII.
    let at = line
        .char_indices()
        .nth(e.column().saturating_sub(1))
        .map_or(line.len(), |(i, _)| i);
    let rest = line.get(at..).unwrap_or("");
    let what = if ["NaN", "Infinity", "-Infinity", "inf", "nan"]
        .iter()
        .any(|t| rest.starts_with(t))
    {
        "not a number: NaN and Infinity are not JSON".to_string()
    } else {
        e.to_string()
    };
    let msg = match field_at(line, at) {
        Some(f) => format!("bad request: {f}: {what}"),
        None => format!("bad request: {what}"),
    };
    if msg.chars().count() > MAX_ERROR_CHARS {
        let cut: String = msg.chars().take(MAX_ERROR_CHARS).collect();
        format!("{cut}... (cut)")
    } else {
        msg
    }
}

/// The answer to one request line (without the newline).
pub fn answer(line: &str) -> String {
    let value = match serde_json::from_str::<Request>(line) {
        Err(e) if line.trim().is_empty() => error(format!("empty request line ({e})")),
        Err(e) => error(parse_error(line, &e)),
        Ok(req) => match plan(req) {
            Ok(v) => v,
            Err(msg) => error(msg),
        },
    };
    value.to_string()
}

fn plan(req: Request) -> Result<Value, String> {
    let strategy = match &req.strategy {
        Some(name) => name.parse::<Strategy>().map_err(|e| e.to_string())?,
        None => Strategy::DEFAULT,
    };
    let drift = DriftBound::from_deg(req.alpha_deg).map_err(|e| e.to_string())?;
    if req.reloc_radius_m > MAX_RELOC_RADIUS_M {
        return Err(format!(
            "reloc_radius_m: {} m, more than the {MAX_RELOC_RADIUS_M} m allowed",
            req.reloc_radius_m
        ));
    }
    let footprint = Footprint::new(req.reloc_radius_m).map_err(|e| e.to_string())?;
    if req.keyframes.len() > MAX_KEYFRAMES {
        return Err(format!(
            "keyframes: {} given, more than the {MAX_KEYFRAMES} allowed",
            req.keyframes.len()
        ));
    }
    let mut keyframes: Vec<EnuM> = req.keyframes.iter().copied().map(pt).collect();
    drop(req.keyframes);
    let position = pt(req.position);
    // Repeated and collinear keyframes are thinned out (the geometry stays the same); edges
    // in requests and answers are numbered as in the request.
    let (map, thinning, at) = match req.edge {
        None => {
            if !position.is_finite() || position.max_abs() > crate::planner::path::MAX_COORD_M {
                return Err(PlanError::BadCoordinate {
                    field: "position".into(),
                    value: position,
                }
                .to_string());
            }
            if keyframes.last() != Some(&position) && !keyframes.is_empty() {
                keyframes.push(position);
            }
            let (map, thinning) =
                MappedPath::thinned(keyframes.clone()).map_err(|e| e.to_string())?;
            let at = map.end();
            (map, thinning, at)
        }
        Some(edge) => {
            let (map, thinning) =
                MappedPath::thinned(keyframes.clone()).map_err(|e| e.to_string())?;
            let seg = thinning.segment_of(edge).ok_or_else(|| {
                PlanError::EdgeOutOfRange {
                    edge,
                    segments: keyframes.len().saturating_sub(1),
                }
                .to_string()
            })?;
            let at = map.locate_on_edge(seg, position).map_err(|e| match e {
                PlanError::NotOnEdge { off_m, tol_m, .. } => {
                    PlanError::NotOnEdge { edge, off_m, tol_m }.to_string()
                }
                e => e.to_string(),
            })?;
            (map, thinning, at)
        }
    };
    let step = match req.relocalized_at.map(pt) {
        None => strategy.step_in(&map, &at, drift, footprint),
        Some(r) => {
            if req.edge.is_none() {
                return Err("relocalized_at: needs edge (the segment relocalized on)".into());
            }
            let tol_m = 1e-6 * map.extent_m() + 1e3 * map.snap_eps_m();
            let off_m = if r.is_finite() {
                r.dist(at.pos)
            } else {
                f64::INFINITY
            };
            if off_m > footprint.radius_m() + tol_m {
                return Err(format!(
                    "relocalized_at: {off_m} m from position, more than reloc_radius_m {} m",
                    footprint.radius_m()
                ));
            }
            strategy.step_fix(&map, &at, r, drift, footprint)
        }
    }
    .map_err(|e| e.to_string())?;
    let mut v = match &step.leg {
        Leg::Arrived => json!({ "leg": "arrived" }),
        Leg::Follow { waypoints, end } => json!({
            "leg": "follow",
            "waypoints": waypoints.iter().map(|w| [w.x, w.y]).collect::<Vec<_>>(),
            // The segment the last waypoint lies on: the `edge` of the next request there.
            "end_edge": thinning.input_segment(&keyframes, end.seg, end.pos),
        }),
        Leg::Shortcut { direction } => json!({
            "leg": "shortcut",
            "direction": [direction.x, direction.y],
        }),
    };
    v["strategy"] = json!(strategy.name());
    v["case"] = json!(step.case.name());
    v["rotation_deg"] = json!(step.rotation_rad.to_degrees());
    v["cones_tried"] = json!(step.cones_tried);
    if let Some(o) = step.origin {
        // Fly the shortcut from the relocalization point, not from `position`.
        v["origin"] = json!([o.x, o.y]);
    }
    if let Some(d) = step.then {
        // A committed launch: fly this direction from the last waypoint, without asking again.
        v["then_direction"] = json!([d.x, d.y]);
    }
    if at.pos != position {
        v["snap_m"] = json!(at.pos.dist(position));
    }
    Ok(v)
}

/// Serves requests from `input` until end of input, answering on `output`.
pub fn serve(mut input: impl BufRead, mut output: impl Write) -> io::Result<()> {
    let mut buf = Vec::new();
    loop {
        buf.clear();
        let limit = MAX_REQUEST_BYTES as u64 + 1;
        if io::Read::take(&mut input, limit).read_until(b'\n', &mut buf)? == 0 {
            return Ok(());
        }
        if buf.len() > MAX_REQUEST_BYTES && buf.last() != Some(&b'\n') {
            // Too long: skip to the end of the line without keeping it, and refuse it.
            let skipped = skip_line(&mut input)?;
            let msg = format!(
                "request: {} bytes or more, more than the {MAX_REQUEST_BYTES} allowed (at most {MAX_KEYFRAMES} keyframes)",
                buf.len() + skipped
            );
            buf.clear();
            buf.shrink_to(1 << 16);
            output.write_all(error(msg).to_string().as_bytes())?;
            output.write_all(b"\n")?;
            output.flush()?;
            continue;
        }
        let line = match std::str::from_utf8(&buf) {
            Ok(s) => answer(s.trim_end_matches(['\n', '\r'])),
            Err(e) => error(format!("bad request: not UTF-8 ({e})")).to_string(),
        };
        output.write_all(line.as_bytes())?;
        output.write_all(b"\n")?;
        output.flush()?;
    }
}

/// Reads up to and including the next newline (or to the end of input) without keeping
/// it; returns the bytes skipped.
fn skip_line(input: &mut impl BufRead) -> io::Result<usize> {
    let mut skipped = 0;
    loop {
        let chunk = input.fill_buf()?;
        if chunk.is_empty() {
            return Ok(skipped);
        }
        match chunk.iter().position(|&b| b == b'\n') {
            Some(i) => {
                input.consume(i + 1);
                return Ok(skipped + i + 1);
            }
            None => {
                let n = chunk.len();
                input.consume(n);
                skipped += n;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(line: &str) -> Value {
        serde_json::from_str(&answer(line)).unwrap()
    }

    #[test]
    fn answers_each_leg_kind() {
        let v = parse(r#"{"keyframes": [[0,0]], "position": [0,0], "alpha_deg": 3}"#);
        assert_eq!(v["leg"], "arrived");
        let v = parse(r#"{"keyframes": [[0,0],[10,0]], "position": [10,0], "alpha_deg": 3}"#);
        assert_eq!(v["leg"], "follow");
        assert_eq!(v["waypoints"], json!([[0.0, 0.0]]));
        let v = parse(
            r#"{"keyframes": [[0,0],[-50,0],[-50,10],[50,10],[50,100]], "position": [0,100], "alpha_deg": 2.86}"#,
        );
        assert_eq!(v["leg"], "shortcut", "{v}");
        assert_eq!(v["case"], "ray_to_ray");
    }

    #[test]
    fn a_relocalization_point_may_be_the_origin_of_a_corridor_shortcut() {
        // The vehicle relocalized 8 m west of edge 2 (x = 100), 50 m north of the goal's
        // latitude: the 8 m corridor of the goal's edge catches every drifted ray aimed at the
        // goal from there, so it flies from where it is rather than from the edge.
        let v = parse(
            r#"{"keyframes": [[0,0],[0,100],[100,100],[100,0]], "position": [100,50], "edge": 2, "alpha_deg": 2.862, "reloc_radius_m": 8, "relocalized_at": [92,50]}"#,
        );
        assert_eq!(v["leg"], "shortcut", "{v}");
        assert_eq!(v["case"], "corridor", "{v}");
        assert_eq!(v["origin"], json!([92.0, 50.0]), "{v}");
        let v = parse(
            r#"{"keyframes": [[0,0],[0,100],[100,100],[100,0]], "position": [100,50], "edge": 2, "alpha_deg": 2.862, "reloc_radius_m": 8}"#,
        );
        assert!(v.get("origin").is_none(), "{v}");
    }

    #[test]
    fn bad_requests_name_the_problem() {
        let cases = [
            ("{not json", "bad request"),
            (
                r#"{"keyframes": [], "position": [0,0], "alpha_deg": 3}"#,
                "keyframes",
            ),
            (
                r#"{"keyframes": [[0,0]], "position": [0,0], "alpha_deg": 90}"#,
                "alpha_deg",
            ),
            (
                r#"{"keyframes": [[0,0]], "position": [0,0], "alpha_deg": 0}"#,
                "alpha_deg",
            ),
            (
                r#"{"keyframes": [[0,0],[1,0]], "position": [0.5,0], "alpha_deg": 3, "edge": 1}"#,
                "edge",
            ),
            (
                r#"{"keyframes": [[0,0],[1,0]], "position": [0.5,0], "alpha_deg": NaN}"#,
                "alpha_deg: not a number",
            ),
            (
                r#"{"keyframes": [[0,0],[1,0]], "position": [0.5,0], "alpha_deg": 3, "reloc_radius_m": 1e300}"#,
                "reloc_radius_m",
            ),
            (
                // `edge + 1` wrapped here in release builds (a panic in debug).
                r#"{"keyframes": [[0,0],[1,0]], "position": [0.5,0], "alpha_deg": 3, "edge": 18446744073709551615}"#,
                "edge",
            ),
            (
                r#"{"keyframes": [[0,0],[1,1e999]], "position": [0,0], "alpha_deg": 3}"#,
                "bad request",
            ),
            (
                r#"{"keyframes": [[0,0],[1,1e300]], "position": [0,0], "alpha_deg": 3}"#,
                "keyframes[1]",
            ),
            (
                r#"{"keyframes": [[0,0]], "position": [0,0], "alpha_deg": 3, "strategy": "x"}"#,
                "strategy",
            ),
            (
                r#"{"keyframes": [[0,0]], "position": [0,0], "alpha_deg": 3, "typo": 1}"#,
                "typo",
            ),
            (
                r#"{"keyframes": [[0,0]], "position": [0,0], "alpha_deg": 3, "reloc_radius_m": -1}"#,
                "reloc_radius_m",
            ),
            (
                r#"{"keyframes": [[0,0],[0,50]], "position": [0,40], "alpha_deg": 3, "reloc_radius_m": 5, "relocalized_at": [5,40]}"#,
                "relocalized_at",
            ),
            (
                r#"{"keyframes": [[0,0],[0,50]], "position": [0,40], "edge": 0, "alpha_deg": 3, "reloc_radius_m": 5, "relocalized_at": [6,40]}"#,
                "relocalized_at",
            ),
            (
                r#"{"keyframes": [[0,0]], "position": [0,0], "alpha_deg": 3, "reloc_radius_m": "5"}"#,
                "reloc_radius_m",
            ),
            (
                r#"{"keyframes": [[0,0]], "position": [0,0], "alpha_deg": 3, "reloc_radius_m": 1e999}"#,
                "reloc_radius_m",
            ),
            ("", "empty"),
        ];
        for (line, needle) in cases {
            let v = parse(line);
            let e = v["error"]
                .as_str()
                .unwrap_or_else(|| panic!("{line} -> {v}"));
            assert!(e.contains(needle), "{line} -> {e}");
        }
    }

    #[test]
    fn repeated_and_collinear_keyframes_do_not_change_the_answer_and_edges_keep_their_numbers() {
        let plain = parse(
            r#"{"keyframes": [[0,0],[-50,0],[-50,10],[50,10],[50,100]], "position": [0,100], "alpha_deg": 2.86}"#,
        );
        let padded = parse(
            r#"{"keyframes": [[0,0],[0,0],[-25,0],[-50,0],[-50,0],[-50,5],[-50,10],[0,10],[25,10],[50,10],[50,40],[50,100]], "position": [0,100], "alpha_deg": 2.86}"#,
        );
        assert_eq!(plain["direction"], padded["direction"], "{plain} {padded}");
        assert_eq!(plain["case"], padded["case"]);
        // Edge 10 of the padded map is [50,40]..[50,100]: a follow leg from there ends on an
        // edge numbered as in the request.
        let v = parse(
            r#"{"keyframes": [[0,0],[0,0],[-25,0],[-50,0],[-50,0],[-50,5],[-50,10],[0,10],[25,10],[50,10],[50,40],[50,100]], "position": [50,50], "edge": 10, "alpha_deg": 2.86, "strategy": "retrace"}"#,
        );
        assert_eq!(v["leg"], "follow", "{v}");
        assert_eq!(v["end_edge"], 0, "{v}");
        let v = parse(
            r#"{"keyframes": [[0,0],[0,0],[-25,0],[-50,0]], "position": [-30,1], "edge": 2, "alpha_deg": 2.86}"#,
        );
        assert!(
            v["error"].as_str().is_some_and(|e| e.contains("edge 2")),
            "{v}"
        );
        let v = parse(
            r#"{"keyframes": [[0,0],[0,0],[-25,0],[-50,0]], "position": [-30,0], "edge": 3, "alpha_deg": 2.86}"#,
        );
        assert!(
            v["error"].as_str().is_some_and(|e| e.contains("edge: 3")),
            "{v}"
        );
    }

    #[test]
    fn a_request_longer_than_the_cap_is_refused_and_the_next_one_answered() {
        let mut input = Vec::with_capacity(MAX_REQUEST_BYTES + 200);
        input.extend_from_slice(br#"{"keyframes": [[0,0]"#);
        while input.len() <= MAX_REQUEST_BYTES {
            input.extend_from_slice(b",[1,1]");
        }
        input.extend_from_slice(b"], \"position\": [0,0], \"alpha_deg\": 3}\n");
        input.extend_from_slice(br#"{"keyframes": [[0,0]], "position": [0,0], "alpha_deg": 3}"#);
        input.push(b'\n');
        let mut out = Vec::new();
        serve(&input[..], &mut out).unwrap();
        let lines: Vec<Value> = String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 2, "{lines:?}");
        let e = lines[0]["error"].as_str().unwrap_or_default();
        assert!(e.starts_with("request:") && e.contains("allowed"), "{e}");
        assert_eq!(lines[1]["leg"], "arrived");
    }

    #[test]
    fn a_huge_bad_value_is_not_echoed_back() {
        let big = "x".repeat(10_000_000);
        let line =
            format!(r#"{{"keyframes": [[0,0],[1,0]], "position": [0.5,0], "alpha_deg": "{big}"}}"#);
        let a = answer(&line);
        assert!(a.len() < 1000, "{} bytes", a.len());
        assert!(a.contains("alpha_deg"), "{a}");
    }

    #[test]
    fn the_service_keeps_answering_after_bad_input() {
        let input =
            b"garbage\n\xff\xfe\n{\"keyframes\": [[0,0]], \"position\": [0,0], \"alpha_deg\": 3}\n";
        let mut out = Vec::new();
        serve(&input[..], &mut out).unwrap();
        let lines: Vec<Value> = String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 3);
        assert!(lines[0]["error"].is_string() && lines[1]["error"].is_string());
        assert_eq!(lines[2]["leg"], "arrived");
    }
}
