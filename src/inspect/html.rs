//! `homeward inspect --html FILE`: one self-contained file that works offline (inline SVG,
//! CSS and a few lines of JS for zoom and pan; nothing fetched). The SVG is written here by
//! hand: a map in home-local metres, a timeline of phases and events, and line plots.

use super::export::Layers;
use super::read::Record;
use super::summary::{Summary, gps_track};
use serde_json::Value;
use std::fmt::Write as _;

/// Polylines are thinned to at most this many points (a 1-hour GPS track has 18,000).
const MAX_POINTS: usize = 3000;

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn thin<T: Copy>(v: &[T]) -> Vec<T> {
    let step = v.len().div_ceil(MAX_POINTS).max(1);
    let mut out: Vec<T> = v.iter().step_by(step).copied().collect();
    if let (Some(l), true) = (v.last(), step > 1) {
        out.push(*l);
    }
    out
}

fn poly(pts: &[[f64; 2]]) -> String {
    let mut s = String::new();
    for p in thin(pts) {
        let _ = write!(s, "{:.2},{:.2} ", p[0], -p[1]);
    }
    s
}

fn nice_step(range: f64) -> f64 {
    let raw = (range / 5.0).max(1e-9);
    let mag = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag)
}

fn map_svg(l: &Layers) -> String {
    let mut all: Vec<[f64; 2]> = vec![[0.0, 0.0]];
    all.extend(&l.mapped_m);
    all.extend(&l.gps_m);
    all.extend(&l.estimate_m);
    let fin = all.iter().filter(|p| p[0].is_finite() && p[1].is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for p in fin {
        x0 = x0.min(p[0]);
        x1 = x1.max(p[0]);
        y0 = y0.min(p[1]);
        y1 = y1.max(p[1]);
    }
    let pad = 0.08 * (x1 - x0).max(y1 - y0).max(20.0);
    let (vx, vy, vw, vh) = (
        x0 - pad,
        -y1 - pad,
        x1 - x0 + 2.0 * pad,
        y1 - y0 + 2.0 * pad,
    );
    let sw = vw.max(vh) / 400.0; // stroke width: about 2 px at 800 px
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg id="map" xmlns="http://www.w3.org/2000/svg" viewBox="{vx:.2} {vy:.2} {vw:.2} {vh:.2}" data-home="0,0" preserveAspectRatio="xMidYMid meet">"#
    );
    let _ = write!(s, r#"<g id="layer-drift">"#);
    for (i, leg) in l.legs.iter().enumerate() {
        if let Some(t) = leg.drift_m {
            let _ = write!(
                s,
                r#"<polygon class="drift" points="{}"><title>drift area, leg {}: {}</title></polygon>"#,
                poly(&t),
                i + 1,
                esc(&leg.label)
            );
        }
    }
    let _ = write!(s, "</g>");
    let pl = |s: &mut String, id: &str, pts: &[[f64; 2]], title: &str| {
        if pts.len() >= 2 {
            let _ = write!(
                s,
                r#"<polyline id="{id}" points="{}" stroke-width="{sw:.3}"><title>{title}</title></polyline>"#,
                poly(pts)
            );
        }
    };
    pl(
        &mut s,
        "mapped-path",
        &l.mapped_m,
        "mapped path (keyframes)",
    );
    pl(&mut s, "gps-track", &l.gps_m, "GPS track (autopilot)");
    pl(
        &mut s,
        "estimate-track",
        &l.estimate_m,
        "estimate track (outage)",
    );
    let _ = write!(s, r#"<g id="legs">"#);
    for (i, leg) in l.legs.iter().enumerate() {
        if leg.track_m.len() >= 2 {
            let _ = write!(
                s,
                r#"<polyline class="leg" points="{}" stroke-width="{:.3}"><title>leg {}: {}</title></polyline>"#,
                poly(&leg.track_m),
                sw * 1.5,
                i + 1,
                esc(&leg.label)
            );
        }
    }
    let _ = write!(s, r#"</g><g id="keyframes">"#);
    for p in thin(&l.mapped_m) {
        let _ = write!(
            s,
            r#"<circle class="kf" cx="{:.2}" cy="{:.2}" r="{:.3}"/>"#,
            p[0], -p[1], sw
        );
    }
    let _ = write!(s, r#"</g><g id="fixes">"#);
    for (i, (p, sigma)) in l.fixes_m.iter().enumerate() {
        let _ = write!(
            s,
            r#"<circle class="sigma3" cx="{:.2}" cy="{:.2}" r="{:.3}" stroke-width="{:.3}"/><circle class="fix" cx="{:.2}" cy="{:.2}" r="{:.3}"><title>fix {}: sigma {:.2} m (circle: 3 sigma)</title></circle>"#,
            p[0],
            -p[1],
            3.0 * sigma.max(0.0),
            sw * 0.5,
            p[0],
            -p[1],
            sw * 1.5,
            i + 1,
            sigma
        );
    }
    let _ = write!(s, "</g>");
    let _ = write!(
        s,
        r#"<rect id="home" x="{:.3}" y="{:.3}" width="{:.3}" height="{:.3}"><title>home</title></rect>"#,
        -3.0 * sw,
        -3.0 * sw,
        6.0 * sw,
        6.0 * sw
    );
    if let Some(t) = l.touchdown_m {
        let _ = write!(
            s,
            r#"<circle id="touchdown" cx="{:.2}" cy="{:.2}" r="{:.3}"><title>touchdown by the last estimate</title></circle>"#,
            t[0],
            -t[1],
            3.0 * sw
        );
    }
    let bar = nice_step(vw);
    let (bx, by) = (vx + 0.05 * vw, vy + 0.95 * vh);
    let _ = write!(
        s,
        r#"<g id="scale-bar"><line x1="{bx:.2}" y1="{by:.2}" x2="{:.2}" y2="{by:.2}" stroke-width="{:.3}"/><text x="{bx:.2}" y="{:.2}" font-size="{:.2}">{bar} m</text></g>"#,
        bx + bar,
        sw * 1.5,
        by - 2.0 * sw,
        8.0 * sw
    );
    s.push_str("</svg>");
    s
}

/// A line plot: `series` of (name, css class, points (t, y)).
fn plot(id: &str, title: &str, y_label: &str, series: &[(&str, &str, Vec<[f64; 2]>)]) -> String {
    let (w, h, ml, mb) = (760.0, 200.0, 55.0, 28.0);
    let pts = series
        .iter()
        .flat_map(|s| s.2.iter())
        .filter(|p| p[0].is_finite() && p[1].is_finite());
    let (mut t0, mut t1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for p in pts {
        t0 = t0.min(p[0]);
        t1 = t1.max(p[0]);
        y0 = y0.min(p[1]);
        y1 = y1.max(p[1]);
    }
    let mut s = format!(
        r#"<figure class="plot" id="{id}"><figcaption>{}</figcaption>"#,
        esc(title)
    );
    if !t0.is_finite() {
        s.push_str("<p class=\"empty\">no data in this record</p></figure>");
        return s;
    }
    if t1 - t0 < 1e-9 {
        t1 = t0 + 1.0;
    }
    if y1 - y0 < 1e-9 {
        y0 -= 1.0;
        y1 += 1.0;
    }
    let sx = |t: f64| ml + (t - t0) / (t1 - t0) * (w - ml - 10.0);
    let sy = |y: f64| h - mb - (y - y0) / (y1 - y0) * (h - mb - 10.0);
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}">"#
    );
    let _ = write!(
        s,
        r#"<rect class="frame" x="{ml}" y="10" width="{}" height="{}"/>"#,
        w - ml - 10.0,
        h - mb - 10.0
    );
    let ys = nice_step(y1 - y0);
    let mut y = (y0 / ys).ceil() * ys;
    while y <= y1 {
        let _ = write!(
            s,
            r#"<text class="tick" x="{:.1}" y="{:.1}" text-anchor="end">{}</text><line class="grid" x1="{ml}" x2="{:.1}" y1="{:.1}" y2="{:.1}"/>"#,
            ml - 4.0,
            sy(y) + 4.0,
            fmt_tick(y),
            w - 10.0,
            sy(y),
            sy(y)
        );
        y += ys;
    }
    let ts = nice_step(t1 - t0);
    let mut t = (t0 / ts).ceil() * ts;
    while t <= t1 {
        let _ = write!(
            s,
            r#"<text class="tick" x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
            sx(t),
            h - mb + 14.0,
            fmt_tick(t)
        );
        t += ts;
    }
    let _ = write!(
        s,
        r#"<text class="tick" x="{:.1}" y="{:.1}" text-anchor="end">t (s)</text><text class="tick" x="4" y="10">{}</text>"#,
        w - 10.0,
        h - 2.0,
        esc(y_label)
    );
    for (i, (name, class, pts)) in series.iter().enumerate() {
        let mut d = String::new();
        for p in thin(pts) {
            if p[0].is_finite() && p[1].is_finite() {
                let _ = write!(d, "{:.1},{:.1} ", sx(p[0]), sy(p[1]));
            }
        }
        let _ = write!(
            s,
            r#"<polyline class="series {class}" points="{d}"><title>{}</title></polyline>"#,
            esc(name)
        );
        let _ = write!(
            s,
            r#"<text class="legend {class}" x="{:.1}" y="22">{}</text>"#,
            ml + 10.0 + 170.0 * i as f64,
            esc(name)
        );
    }
    s.push_str("</svg></figure>");
    s
}

fn fmt_tick(v: f64) -> String {
    let v = if v.abs() < 1e-9 { 0.0 } else { v };
    if v.abs() >= 100.0 || v == v.round() {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

fn timeline(r: &Record, s: &Summary) -> String {
    let t1 = s.duration_s.max(1.0);
    let t0 = r
        .events
        .iter()
        .filter_map(|e| e.get("t_s")?.as_f64())
        .fold(f64::INFINITY, f64::min);
    let t0 = if t0.is_finite() { t0 } else { 0.0 };
    let (w, ml) = (760.0, 10.0);
    let sx = |t: f64| ml + (t - t0) / t1 * (w - 2.0 * ml);
    let mut out = format!(
        r#"<svg id="timeline" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} 100" width="{w}" height="100">"#
    );
    // Phases as bars.
    let phases: Vec<(f64, String)> = r
        .events
        .iter()
        .filter(|e| e.get("event").and_then(Value::as_str) == Some("phase"))
        .filter_map(|e| {
            Some((
                e.get("t_s")?.as_f64()?,
                e.get("phase")?.as_str()?.to_string(),
            ))
        })
        .collect();
    let mut prev = (t0, "monitoring".to_string());
    for (t, p) in phases
        .iter()
        .cloned()
        .chain(std::iter::once((t0 + t1, String::new())))
    {
        let class = prev.1.replace(' ', "-");
        let _ = write!(
            out,
            r#"<rect class="phase {class}" x="{:.1}" y="10" width="{:.1}" height="22"><title>{} from {:.1} s</title></rect>"#,
            sx(prev.0),
            (sx(t) - sx(prev.0)).max(0.5),
            esc(&prev.1),
            prev.0
        );
        prev = (t, p);
    }
    for e in &r.events {
        let name = e.get("event").and_then(Value::as_str).unwrap_or("");
        if matches!(
            name,
            "gps"
                | "outage"
                | "homing_started"
                | "leg"
                | "over_home"
                | "arrived"
                | "homing_failed"
                | "no_takeover"
                | "warning"
                | "error"
                | "link_lost"
        ) && let Some(t) = e.get("t_s").and_then(Value::as_f64)
        {
            let _ = write!(
                out,
                r#"<line class="ev {name}" x1="{:.1}" x2="{:.1}" y1="36" y2="60"><title>{:.1} s {name}</title></line>"#,
                sx(t),
                sx(t),
                t
            );
        }
    }
    let _ = write!(
        out,
        r#"<text class="tick" x="{ml}" y="84">phases: grey monitoring, light orange requesting control, orange homing, blue handed back, purple yielded</text><text class="tick" x="{ml}" y="97">ticks: GPS verdicts, outage, homing start, legs, over home, arrival, warnings and errors, link losses</text>"#
    );
    let _ = write!(
        out,
        r#"<text class="tick" x="{ml}" y="70">{:.0} s</text><text class="tick" x="{:.0}" y="70" text-anchor="end">{:.0} s</text></svg>"#,
        t0,
        w - ml,
        t0 + t1
    );
    out
}

/// Re-plans each recorded request here (the daemon's own planning time is not recorded):
/// (t_s, milliseconds, whether the answer's leg and case are the ones flown).
pub fn replan(r: &Record) -> Vec<(f64, f64, bool)> {
    r.plans
        .iter()
        .filter_map(|p| {
            let t = p.get("t_s")?.as_f64()?;
            let req = p.get("request")?.to_string();
            let start = std::time::Instant::now();
            let ans: Value = serde_json::from_str(&crate::plan_service::answer(&req)).ok()?;
            let ms = start.elapsed().as_secs_f64() * 1e3;
            let flown = p.get("answer")?;
            let same = ans.get("case") == flown.get("case");
            Some((t, ms, same))
        })
        .collect()
}

const CSS: &str = r#"body{font:14px system-ui,sans-serif;margin:16px;color:#222;max-width:1100px}
h1{font-size:20px} table{border-collapse:collapse} td,th{border:1px solid #ccc;padding:2px 6px;text-align:left}
#mapbox{border:1px solid #999;width:800px;height:600px;cursor:grab;background:#fbfbf8}
#map{width:100%;height:100%} #map polyline{fill:none} #mapped-path{stroke:#888}
#gps-track{stroke:#1f77b4} #estimate-track{stroke:#d62728;stroke-dasharray:4 2} .leg{stroke:#ff7f0e;fill:none;opacity:.8}
.drift{fill:#ff7f0e;opacity:.15} .kf{fill:#555} .fix{fill:#2ca02c} .sigma3{fill:none;stroke:#2ca02c}
#home{fill:#000} #touchdown{fill:none;stroke:#d62728;stroke-width:.5} #scale-bar line{stroke:#000} #scale-bar text{fill:#000}
.plot svg{background:#fff} .frame{fill:none;stroke:#999} .grid{stroke:#eee} .tick{font-size:11px;fill:#444}
polyline.series{fill:none;stroke-width:1.5} .legend{font-size:12px} polyline.s1{stroke:#1f77b4} polyline.s2{stroke:#d62728} polyline.s3{stroke:#2ca02c}
text.s1{fill:#1f77b4} text.s2{fill:#d62728} text.s3{fill:#2ca02c} .phase{fill:#ddd} .phase.homing{fill:#ff7f0e} .phase.requesting-control{fill:#ffbb78} .phase.yielded{fill:#9467bd} .phase.handed-back{fill:#aec7e8}
.ev{stroke:#333} .ev.gps{stroke:#1f77b4} .ev.leg{stroke:#ff7f0e} .ev.warning,.ev.error,.ev.homing_failed{stroke:#d62728}
.notes{color:#a00}"#;

const JS: &str = r#"(function(){
var box=document.getElementById('mapbox'),svg=document.getElementById('map');
if(!box||!svg){return;}
var vb=svg.getAttribute('viewBox').split(' ').map(Number),drag=null;
function set(){svg.setAttribute('viewBox',vb.join(' '));}
box.addEventListener('wheel',function(e){e.preventDefault();var r=box.getBoundingClientRect();
var fx=(e.clientX-r.left)/r.width,fy=(e.clientY-r.top)/r.height,k=e.deltaY>0?1.2:1/1.2;
var nw=vb[2]*k,nh=vb[3]*k;vb=[vb[0]+(vb[2]-nw)*fx,vb[1]+(vb[3]-nh)*fy,nw,nh];set();},{passive:false});
box.addEventListener('mousedown',function(e){drag=[e.clientX,e.clientY];});
window.addEventListener('mouseup',function(){drag=null;});
window.addEventListener('mousemove',function(e){if(!drag){return;}var r=box.getBoundingClientRect();
vb[0]-=(e.clientX-drag[0])*vb[2]/r.width;vb[1]-=(e.clientY-drag[1])*vb[3]/r.height;drag=[e.clientX,e.clientY];set();});
document.body.setAttribute('data-ready','1');
})();"#;

/// The HTML report.
pub fn report(r: &Record, s: &Summary, l: &Layers) -> String {
    let mut h = String::with_capacity(1 << 20);
    let _ = write!(
        h,
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>Homeward flight {}</title><style>{CSS}</style></head><body>",
        esc(&s.dir)
    );
    let _ = write!(h, "<h1>Homeward flight record</h1><p>{}</p>", esc(&s.dir));
    let _ = write!(h, r#"<table id="summary">"#);
    for line in s.text().lines() {
        let (k, v) = line.split_at(line.len().min(28));
        let _ = write!(
            h,
            "<tr><th>{}</th><td>{}</td></tr>",
            esc(k.trim()),
            esc(v.trim())
        );
    }
    h.push_str("</table>");
    h.push_str("<h2>Map (home-local metres; wheel: zoom, drag: pan)</h2><p>grey: mapped path and keyframes; blue: GPS track; red dashed: estimate during the outage; orange: legs and their drift areas; green: fixes with 3-sigma circles; black square: home; red circle: touchdown by the last estimate</p>");
    let _ = write!(h, r#"<div id="mapbox">{}</div>"#, map_svg(l));
    h.push_str("<h2>Timeline</h2>");
    h.push_str(&timeline(r, s));
    let gps = gps_track(r);
    let est_d: Vec<[f64; 2]> = r
        .estimates
        .iter()
        .map(|e| [e.at.t_s, e.at.xy_m[0].hypot(e.at.xy_m[1])])
        .collect();
    let gps_d: Vec<[f64; 2]> = gps.iter().map(|g| [g[0], g[1].hypot(g[2])]).collect();
    let est_err: Vec<[f64; 2]> = r
        .estimates
        .iter()
        .filter_map(|e| {
            let a = e.autopilot_m?;
            Some([e.at.t_s, (e.at.xy_m[0] - a[0]).hypot(e.at.xy_m[1] - a[1])])
        })
        .collect();
    let sigma: Vec<[f64; 2]> = r.estimates.iter().map(|e| [e.at.t_s, e.sigma_m]).collect();
    let corr: Vec<[f64; 2]> = r
        .fixes
        .iter()
        .filter_map(|f| Some([f.at.t_s, f.correction_m.map(|c| c[0].hypot(c[1]))?]))
        .collect();
    let rp = replan(r);
    let lat: Vec<[f64; 2]> = rp.iter().map(|p| [p.0, p.1]).collect();
    h.push_str("<h2>Plots</h2>");
    h.push_str(&plot(
        "plot-distance",
        "Distance to home",
        "m",
        &[("GPS (autopilot)", "s1", gps_d), ("estimate", "s2", est_d)],
    ));
    h.push_str(&plot(
        "plot-height",
        "Height above home",
        "m",
        &[(
            "autopilot",
            "s1",
            gps.iter().map(|g| [g[0], g[3]]).collect(),
        )],
    ));
    h.push_str(&plot(
        "plot-speed",
        "Ground speed",
        "m/s",
        &[(
            "autopilot",
            "s1",
            gps.iter().map(|g| [g[0], g[4]]).collect(),
        )],
    ));
    h.push_str(&plot(
        "plot-estimate",
        "Estimate vs autopilot position (distance) and the estimate's sigma",
        "m",
        &[
            ("|estimate - autopilot|", "s2", est_err),
            ("sigma", "s3", sigma),
        ],
    ));
    h.push_str(&plot(
        "plot-corrections",
        "Fix corrections (how far each fix moved the estimate)",
        "m",
        &[("correction", "s3", corr)],
    ));
    h.push_str(&plot(
        "plot-planning",
        "Planning latency (each recorded request re-planned by inspect on this machine)",
        "ms",
        &[("re-plan", "s1", lat)],
    ));
    let mismatched = rp.iter().filter(|p| !p.2).count();
    let _ = write!(
        h,
        "<p id=\"replan\">{} planner requests re-planned, {} answered with another case than flown</p>",
        rp.len(),
        mismatched
    );
    if !s.notes.is_empty() {
        h.push_str("<h2>Notes</h2><ul class=\"notes\">");
        for n in &s.notes {
            let _ = write!(h, "<li>{}</li>", esc(n));
        }
        h.push_str("</ul>");
    }
    let _ = write!(h, "<script>{JS}</script></body></html>");
    h
}
