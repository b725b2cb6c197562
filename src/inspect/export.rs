//! The map layers of a flight (home frame) and their GeoJSON and KML exports (WGS84).

use super::read::Record;
use super::summary::{Summary, gps_track, home};
use crate::geo::{Enu3M, LatLonDeg, LocalFrame};
use serde_json::{Map, Value, json};

/// A leg on the map.
#[derive(Debug, Clone, PartialEq)]
pub struct LegLayer {
    /// Leg kind and planner case.
    pub label: String,
    /// The estimate's track over the leg (its start first), home frame, metres.
    pub track_m: Vec<[f64; 2]>,
    /// A shortcut's drift area: the triangle of half-angle alpha over the length flown.
    pub drift_m: Option<[[f64; 2]; 3]>,
}

/// Everything drawn on a map, in the home frame (east, north metres).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Layers {
    /// Keyframes (the mapped path, in order).
    pub mapped_m: Vec<[f64; 2]>,
    /// The autopilot's GPS track.
    pub gps_m: Vec<[f64; 2]>,
    /// The daemon's estimate track during the outage.
    pub estimate_m: Vec<[f64; 2]>,
    /// Fixes and their one-sigma radius, metres.
    pub fixes_m: Vec<([f64; 2], f64)>,
    /// The legs.
    pub legs: Vec<LegLayer>,
    /// Touchdown by the last estimate.
    pub touchdown_m: Option<[f64; 2]>,
    /// Home (WGS84), if known: without it nothing can be exported in WGS84.
    pub home: Option<LatLonDeg>,
}

fn rot(d: [f64; 2], a: f64) -> [f64; 2] {
    let (s, c) = a.sin_cos();
    [d[0] * c - d[1] * s, d[0] * s + d[1] * c]
}

/// The layers of a record (with its summary).
pub fn layers(r: &Record, s: &Summary) -> Layers {
    let alpha = r
        .manifest
        .get("alpha_deg")
        .and_then(Value::as_f64)
        .unwrap_or(10.0)
        .to_radians();
    let legs = s
        .legs
        .iter()
        .map(|l| {
            let end = l.start_s + l.duration_s;
            let mut track_m = vec![l.from_m];
            track_m.extend(
                r.estimates
                    .iter()
                    .filter(|e| e.at.t_s >= l.start_s && e.at.t_s <= end)
                    .map(|e| e.at.xy_m),
            );
            let drift_m = l.direction.filter(|_| l.drift_area_m2.is_some()).map(|d| {
                let reach = l.length_m / alpha.cos().max(1e-9);
                let a = rot(d, alpha);
                let b = rot(d, -alpha);
                [
                    l.from_m,
                    [l.from_m[0] + a[0] * reach, l.from_m[1] + a[1] * reach],
                    [l.from_m[0] + b[0] * reach, l.from_m[1] + b[1] * reach],
                ]
            });
            LegLayer {
                label: format!("{} ({})", l.kind, l.case),
                track_m,
                drift_m,
            }
        })
        .collect();
    Layers {
        mapped_m: r
            .keyframes
            .iter()
            .map(|k| [k.enu_m[0], k.enu_m[1]])
            .collect(),
        gps_m: gps_track(r).iter().map(|g| [g[1], g[2]]).collect(),
        estimate_m: r.estimates.iter().map(|e| e.at.xy_m).collect(),
        fixes_m: r.fixes.iter().map(|f| (f.at.xy_m, f.sigma_m)).collect(),
        legs,
        touchdown_m: s.home_error_m.and(r.estimates.last().map(|e| e.at.xy_m)),
        home: home(r),
    }
}

/// A home-frame point in WGS84: [lon, lat].
fn ll(frame: &LocalFrame, p: [f64; 2]) -> Vec<f64> {
    let g = frame.to_geodetic(&Enu3M {
        east_m: p[0],
        north_m: p[1],
        up_m: 0.0,
    });
    vec![g.lon_deg, g.lat_deg]
}

fn feature(geometry: geojson::Value, props: Value) -> geojson::Feature {
    let properties: Option<Map<String, Value>> = match props {
        Value::Object(m) => Some(m),
        _ => None,
    };
    geojson::Feature {
        bbox: None,
        geometry: Some(geojson::Geometry::new(geometry)),
        id: None,
        properties,
        foreign_members: None,
    }
}

/// The GeoJSON FeatureCollection (WGS84); an error when home is unknown.
pub fn geojson(l: &Layers) -> Result<String, String> {
    let home = l
        .home
        .ok_or("no home position in the record: WGS84 export impossible")?;
    let fr = LocalFrame::new(home);
    let line = |pts: &[[f64; 2]]| pts.iter().map(|p| ll(&fr, *p)).collect::<Vec<_>>();
    let mut fs = Vec::new();
    fs.push(feature(
        geojson::Value::Point(ll(&fr, [0.0, 0.0])),
        json!({"layer": "home"}),
    ));
    for (name, pts) in [
        ("mapped_path", &l.mapped_m),
        ("gps_track", &l.gps_m),
        ("estimate_track", &l.estimate_m),
    ] {
        if pts.len() >= 2 {
            fs.push(feature(
                geojson::Value::LineString(line(pts)),
                json!({"layer": name}),
            ));
        }
    }
    if !l.mapped_m.is_empty() {
        fs.push(feature(
            geojson::Value::MultiPoint(line(&l.mapped_m)),
            json!({"layer": "keyframes", "count": l.mapped_m.len()}),
        ));
    }
    for (i, (p, sigma)) in l.fixes_m.iter().enumerate() {
        fs.push(feature(
            geojson::Value::Point(ll(&fr, *p)),
            json!({"layer": "fix", "n": i + 1, "sigma_m": sigma, "three_sigma_m": 3.0 * sigma}),
        ));
    }
    for (i, leg) in l.legs.iter().enumerate() {
        if leg.track_m.len() >= 2 {
            fs.push(feature(
                geojson::Value::LineString(line(&leg.track_m)),
                json!({"layer": "leg", "n": i + 1, "leg": leg.label}),
            ));
        }
        if let Some(t) = leg.drift_m {
            let mut ring = line(&t);
            ring.push(ll(&fr, t[0]));
            fs.push(feature(
                geojson::Value::Polygon(vec![ring]),
                json!({"layer": "drift_area", "n": i + 1, "leg": leg.label}),
            ));
        }
    }
    if let Some(t) = l.touchdown_m {
        fs.push(feature(
            geojson::Value::Point(ll(&fr, t)),
            json!({"layer": "touchdown_estimate"}),
        ));
    }
    let fc = geojson::FeatureCollection {
        bbox: None,
        features: fs,
        foreign_members: None,
    };
    Ok(geojson::GeoJson::from(fc).to_string())
}

/// The KML document (WGS84); an error when home is unknown.
pub fn kml(l: &Layers) -> Result<String, String> {
    use kml::types::{Coord, Geometry, LineString, LinearRing, Placemark, Point, Polygon};
    use std::collections::HashMap;
    let home = l
        .home
        .ok_or("no home position in the record: WGS84 export impossible")?;
    let fr = LocalFrame::new(home);
    let c = |p: [f64; 2]| {
        let v = ll(&fr, p);
        Coord {
            x: v[0],
            y: v[1],
            z: None,
        }
    };
    let place = |name: String, g: Geometry| {
        kml::Kml::Placemark(Placemark {
            name: Some(name),
            geometry: Some(g),
            ..Default::default()
        })
    };
    let line = |pts: &[[f64; 2]]| {
        Geometry::LineString(LineString {
            coords: pts.iter().map(|p| c(*p)).collect(),
            tessellate: true,
            ..Default::default()
        })
    };
    let point = |p: [f64; 2]| {
        Geometry::Point(Point {
            coord: c(p),
            ..Default::default()
        })
    };
    let mut els = vec![place("home".into(), point([0.0, 0.0]))];
    for (name, pts) in [
        ("mapped path", &l.mapped_m),
        ("GPS track", &l.gps_m),
        ("estimate track", &l.estimate_m),
    ] {
        if pts.len() >= 2 {
            els.push(place(name.into(), line(pts)));
        }
    }
    let kfs: Vec<kml::Kml> = l
        .mapped_m
        .iter()
        .enumerate()
        .map(|(i, p)| place(format!("keyframe {i}"), point(*p)))
        .collect();
    els.push(kml::Kml::Folder(kml::types::Folder {
        name: Some("keyframes".into()),
        elements: kfs,
        ..Default::default()
    }));
    for (i, (p, sigma)) in l.fixes_m.iter().enumerate() {
        els.push(place(
            format!("fix {} (sigma {sigma:.2} m)", i + 1),
            point(*p),
        ));
    }
    for (i, leg) in l.legs.iter().enumerate() {
        if leg.track_m.len() >= 2 {
            els.push(place(
                format!("leg {}: {}", i + 1, leg.label),
                line(&leg.track_m),
            ));
        }
        if let Some(t) = leg.drift_m {
            let mut coords: Vec<Coord> = t.iter().map(|p| c(*p)).collect();
            coords.push(c(t[0]));
            els.push(place(
                format!("drift area of leg {}", i + 1),
                Geometry::Polygon(Polygon {
                    outer: LinearRing {
                        coords,
                        ..Default::default()
                    },
                    ..Default::default()
                }),
            ));
        }
    }
    if let Some(t) = l.touchdown_m {
        els.push(place("touchdown (estimate)".into(), point(t)));
    }
    let doc = kml::Kml::KmlDocument(kml::types::KmlDocument {
        version: kml::KmlVersion::V22,
        attrs: HashMap::from([(
            "xmlns".to_string(),
            "http://www.opengis.net/kml/2.2".to_string(),
        )]),
        elements: vec![kml::Kml::Document {
            attrs: HashMap::new(),
            elements: els,
        }],
    });
    Ok(format!("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n{doc}"))
}
