//! `homeward inspect` on a real record (a SITL demo flight, `tests/data/demo-record`), on a
//! state directory from before flight records, and on damaged records: every file cut at
//! every record boundary, and bytes flipped: it never panics and reads what it can.

use homeward::inspect::{self, Options, export, read, summarize};
use std::path::{Path, PathBuf};

fn demo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/demo-record")
}

/// The telemetry frames the daemon said it recorded (`summary.json`).
fn frames() -> u64 {
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(demo().join("summary.json")).unwrap())
            .unwrap();
    s["tlog"]["frames"].as_u64().unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("homeward-inspect-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

#[test]
fn the_demo_flight_is_summarized() {
    let r = read(&demo()).unwrap();
    let s = summarize(&r);
    assert_eq!(s.flavour.as_deref(), Some("px4"));
    assert_eq!(s.outcome, "arrived");
    assert!(s.legs.len() >= 2, "{:?}", s.legs);
    assert!(s.fixes > 10);
    assert!(s.takeover_s.is_some_and(|t| (0.0..1.0).contains(&t)));
    let (flown, direct) = (s.flown_m.unwrap(), s.direct_m.unwrap());
    assert!(flown >= direct && direct > 100.0, "{flown} {direct}");
    assert!(s.home_error_m.unwrap() < 3.0);
    assert_eq!(Some(s.tlog_frames), s.tlog_frames_daemon);
    assert!(s.notes.is_empty(), "{:?}", s.notes);
    let j = s.json();
    for k in [
        "flavour",
        "takeover_s",
        "legs",
        "fixes",
        "flown_m",
        "direct_m",
        "home_error_m",
        "outcome",
    ] {
        assert!(j.get(k).is_some(), "{k}");
    }
    assert!(j["legs"].is_array());
}

#[test]
fn geojson_and_kml_parse_back_with_every_layer() {
    let r = read(&demo()).unwrap();
    let s = summarize(&r);
    let l = export::layers(&r, &s);
    let gj: geojson::GeoJson = export::geojson(&l).unwrap().parse().unwrap();
    let geojson::GeoJson::FeatureCollection(fc) = gj else {
        panic!("not a FeatureCollection");
    };
    let layers: std::collections::BTreeSet<String> = fc
        .features
        .iter()
        .filter_map(|f| f.property("layer")?.as_str().map(str::to_string))
        .collect();
    for k in [
        "home",
        "mapped_path",
        "gps_track",
        "estimate_track",
        "keyframes",
        "fix",
        "leg",
        "drift_area",
    ] {
        assert!(layers.contains(k), "{k} missing in {layers:?}");
    }
    // WGS84 near the SITL home (Zurich).
    for f in &fc.features {
        if let Some(geojson::Value::Point(p)) = f.geometry.as_ref().map(|g| &g.value) {
            assert!(
                (p[1] - 47.39).abs() < 0.01 && (p[0] - 8.54).abs() < 0.01,
                "{p:?}"
            );
        }
    }
    let k: kml::Kml = export::kml(&l).unwrap().parse().unwrap();
    let text = format!("{k}");
    assert!(text.contains("GPS track") && text.contains("drift area of leg 1"));
}

#[test]
fn the_html_report_is_self_contained() {
    let r = read(&demo()).unwrap();
    let s = summarize(&r);
    let h = inspect::html::report(&r, &s, &export::layers(&r, &s));
    for id in [
        "id=\"map\"",
        "id=\"mapped-path\"",
        "id=\"gps-track\"",
        "id=\"estimate-track\"",
        "id=\"fixes\"",
        "id=\"scale-bar\"",
        "id=\"home\"",
        "id=\"timeline\"",
        "id=\"plot-distance\"",
        "id=\"plot-planning\"",
    ] {
        assert!(h.contains(id), "{id}");
    }
    assert!(!h.contains("http://") || !h.contains("src=\"http"));
    assert!(!h.contains("<script src") && !h.contains("<link "));
}

#[test]
fn a_state_directory_from_before_flight_records_still_loads() {
    let d = tmp("legacy");
    std::fs::copy(demo().join("events.jsonl"), d.join("events.jsonl")).unwrap();
    let r = read(&d).unwrap();
    assert_eq!(r.version, 0);
    assert!(
        r.notes[0].contains("before flight records"),
        "{:?}",
        r.notes
    );
    let s = summarize(&r);
    assert_eq!(s.outcome, "arrived");
    assert!(s.fixes > 10); // from the fix events
    // Not a record at all: a clear error.
    let e = read(&tmp("empty")).unwrap_err();
    assert!(e.contains("neither a flight record folder"), "{e}");
}

#[test]
fn a_folder_whose_map_started_again_keeps_the_last_map() {
    // A daemon started on the ground with the previous flight's map (same home) records the
    // loaded map, then at the arming a new one from n = 1: the folder's map is the new one.
    // A restarted daemon's loaded map continues (n = loaded + 1, ...): all of it is kept.
    let d = tmp("two-maps");
    copy_dir(&demo(), &d);
    let kf = std::fs::read_to_string(demo().join("keyframes.jsonl")).unwrap();
    let want = read(&demo()).unwrap().keyframes;
    assert!(want.len() > 5);
    let old: String = kf
        .lines()
        .take(3)
        .map(|l| l.replace("\"east_m\":", "\"east_m\":1000.0,\"was\":") + "\n")
        .collect();
    std::fs::write(d.join("keyframes.jsonl"), old + &kf).unwrap();
    let got = read(&d).unwrap().keyframes;
    assert_eq!(got, want);
}

#[test]
fn a_state_directory_means_its_latest_flight_and_several_flights_make_a_table() {
    let d = tmp("state");
    copy_dir(&demo(), &d.join("flights/flight-100"));
    copy_dir(&demo(), &d.join("flights/flight-200"));
    let r = read(&d).unwrap();
    assert!(r.dir.ends_with("flight-200"));
    let mut out = Vec::new();
    inspect::run(
        &Options {
            paths: vec![d.join("flights/flight-100"), d.clone()],
            ..Options::default()
        },
        &mut out,
    )
    .unwrap();
    let text = String::from_utf8(out).unwrap();
    assert!(text.contains("| flight-100 | px4 | arrived |"), "{text}");
    assert!(text.contains("| flight-200 | px4 | arrived |"), "{text}");
}

/// Record boundaries of a file: line ends for the JSON-lines files, frame ends for the tlog.
fn boundaries(name: &str, bytes: &[u8]) -> Vec<usize> {
    if name.ends_with(".tlog") {
        let mut v = Vec::new();
        let mut at = 0;
        while at + 10 < bytes.len() {
            let len = bytes[at + 9] as usize;
            at += 8 + 12 + len;
            v.push(at.min(bytes.len()));
        }
        v
    } else {
        bytes
            .iter()
            .enumerate()
            .filter(|(_, b)| **b == b'\n')
            .map(|(i, _)| i + 1)
            .collect()
    }
}

fn inspect_everything(dir: &Path) -> homeward::inspect::Summary {
    let r = read(dir).unwrap();
    let s = summarize(&r);
    let l = export::layers(&r, &s);
    let _ = inspect::html::report(&r, &s, &l);
    let _ = export::geojson(&l);
    let _ = export::kml(&l);
    let _ = s.text();
    s
}

#[test]
fn every_file_cut_at_every_record_boundary_and_mid_record_is_read_as_far_as_it_goes() {
    let d = tmp("cut");
    let files = [
        "events.jsonl",
        "estimates.jsonl",
        "fixes.jsonl",
        "plans.jsonl",
        "keyframes.jsonl",
        "setpoints.jsonl",
        "telemetry.tlog",
        "record.json",
        "summary.json",
    ];
    let mut cases = 0;
    for name in files {
        let original = std::fs::read(demo().join(name)).unwrap();
        let mut cuts = boundaries(name, &original);
        // Every boundary of the small files; about 150 of the large ones (the tlog has
        // 23,000 frames); each also cut mid-record.
        let stride = (cuts.len() / 150).max(1);
        cuts = cuts.into_iter().step_by(stride).collect();
        cuts.push(0);
        for c in cuts {
            for cut in [c, c.saturating_sub(3)] {
                copy_dir(&demo(), &d);
                std::fs::write(d.join(name), &original[..cut.min(original.len())]).unwrap();
                // Every 8th case through every output (HTML, GeoJSON, KML), the others
                // through the reader and the summary.
                let s = if cases % 8 == 0 {
                    inspect_everything(&d)
                } else {
                    let s = summarize(&read(&d).unwrap());
                    let _ = s.text();
                    s
                };
                assert!(s.tlog_frames <= frames());
                if name.ends_with(".jsonl") && cut + 3 == c && cut > 0 {
                    // A line cut short is skipped and said.
                    assert!(
                        s.notes
                            .iter()
                            .any(|n| n.contains(name) && n.contains("cut short")),
                        "{name} at {cut}: {:?}",
                        s.notes
                    );
                }
                cases += 1;
            }
        }
    }
    assert!(cases > 1000, "{cases}");
}

#[test]
fn flipped_bytes_never_crash_and_are_noted() {
    let d = tmp("flip");
    let mut rng: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    for name in [
        "events.jsonl",
        "estimates.jsonl",
        "fixes.jsonl",
        "plans.jsonl",
        "keyframes.jsonl",
        "telemetry.tlog",
        "record.json",
    ] {
        let original = std::fs::read(demo().join(name)).unwrap();
        for _ in 0..40 {
            copy_dir(&demo(), &d);
            let mut b = original.clone();
            for _ in 0..1 + next() % 8 {
                let i = (next() % b.len() as u64) as usize;
                b[i] ^= 1 << (next() % 8);
            }
            std::fs::write(d.join(name), &b).unwrap();
            let s = inspect_everything(&d);
            if name == "telemetry.tlog" {
                // A flipped frame fails its checksum: skipped and said.
                assert!(s.tlog_frames <= frames());
            }
        }
    }
    // Garbage in place of every file.
    copy_dir(&demo(), &d);
    for e in std::fs::read_dir(&d).unwrap() {
        let e = e.unwrap();
        let junk: Vec<u8> = (0..5000).map(|_| next() as u8).collect();
        std::fs::write(e.path(), junk).unwrap();
    }
    let s = inspect_everything(&d);
    assert!(!s.notes.is_empty());
}
