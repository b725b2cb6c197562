//! Fuzzing of everything that parses input from outside the daemon (issue 11 item 8): the
//! camera frame protocol, the vision map store, the keyframe map file, the configuration, the
//! plan request, and the MAVLink messages the daemon folds into its state (payloads of
//! random bytes parsed as the wire does, so every field takes any value: NaN, infinities,
//! out-of-range enums).
//!
//! Structured mutation fuzzing with proptest: each target starts from valid input (an
//! encoded frame, a written store, the shipped configuration, a real request) and mutates it
//! (flipped bytes, cuts, insertions, duplicated spans), plus pure random bytes. Properties:
//! no panic, memory stays bounded, and where a checksum guards the data, what loads is a
//! subset of what was written (never a corrupted record).
//!
//! In the test command: a short run with the fixed seed CI sets (`PROPTEST_RNG_SEED`). A
//! long run: `PROPTEST_CASES=20000 cargo test --release --test fuzz` (docs/robustness.md).

use homeward::daemon::config;
use homeward::daemon::detector::{Detector, DetectorConfig, GpsSample};
use homeward::daemon::map::KeyframeMap as PathMap;
use homeward::daemon::vehicle::VehicleState;
use homeward::geo::{Enu3M, LatLonDeg, LocalFrame};
use homeward::plan_service;
use homeward::vision::keyframes::MapKeyframe;
use homeward::vision::protocol::{FrameHeader, HEADER_LEN, PixelFormat, StreamDecoder};
use homeward::vision::store::VisionMapStore;
use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavlinkVersion, Message};
use proptest::prelude::*;
use std::path::{Path, PathBuf};

/// One mutation of a byte string.
#[derive(Debug, Clone)]
enum Mutation {
    Flip { at: usize, mask: u8 },
    Cut { at: usize },
    Insert { at: usize, bytes: Vec<u8> },
    Remove { at: usize, len: usize },
    Duplicate { at: usize, len: usize },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        4 => (any::<usize>(), 1u8..=255).prop_map(|(at, mask)| Mutation::Flip { at, mask }),
        1 => any::<usize>().prop_map(|at| Mutation::Cut { at }),
        2 => (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        1 => (any::<usize>(), 1usize..64).prop_map(|(at, len)| Mutation::Remove { at, len }),
        1 => (any::<usize>(), 1usize..64).prop_map(|(at, len)| Mutation::Duplicate { at, len }),
    ]
}

fn mutate(mut data: Vec<u8>, mutations: &[Mutation]) -> Vec<u8> {
    for m in mutations {
        let n = data.len().max(1);
        match m {
            Mutation::Flip { at, mask } => {
                if !data.is_empty() {
                    data[at % n] ^= mask;
                }
            }
            Mutation::Cut { at } => data.truncate(at % n),
            Mutation::Insert { at, bytes } => {
                let at = (at % n).min(data.len());
                data.splice(at..at, bytes.iter().copied());
            }
            Mutation::Remove { at, len } => {
                let at = (at % n).min(data.len());
                let end = (at + len).min(data.len());
                data.drain(at..end);
            }
            Mutation::Duplicate { at, len } => {
                let at = (at % n).min(data.len());
                let end = (at + len).min(data.len());
                let span = data[at..end].to_vec();
                data.splice(end..end, span);
            }
        }
    }
    data
}

fn cases(default: u32) -> ProptestConfig {
    // PROPTEST_CASES (the long run) overrides the short default.
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default);
    ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

struct TmpDir(PathBuf);

impl TmpDir {
    fn new(name: &str) -> Self {
        let d = std::env::temp_dir().join(format!(
            "homeward-fuzz-{name}-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        Self(d)
    }
}

impl Drop for TmpDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

// ---------------------------------------------------------------- camera frame protocol

fn frame(seq: u32, w: u16, h: u16) -> Vec<u8> {
    let payload_len = u32::from(w) * u32::from(h);
    let header = FrameHeader {
        timestamp_us: 1_000_000 + u64::from(seq) * 66_666,
        seq,
        width: w,
        height: h,
        format: PixelFormat::Gray8,
        header_len: HEADER_LEN as u16,
        payload_len,
        intrinsics_px: [400.0, 400.0, f32::from(w) / 2.0, f32::from(h) / 2.0],
        k1_k2: [0.0, 0.0],
        exposure_us: 2000,
    };
    let mut out = header.encode().to_vec();
    out.extend((0..payload_len).map(|i| (i * 7 + seq) as u8));
    out
}

proptest! {
    #![proptest_config(cases(256))]

    /// Any byte stream, in any chunking: no panic, whole frames out have the payload their
    /// header announces, and the decoder holds no more than one frame's worth plus a chunk.
    #[test]
    fn frame_decoder_survives_any_stream(
        mutations in proptest::collection::vec(mutation(), 0..8),
        chunk in 1usize..5000,
        junk in proptest::collection::vec(any::<u8>(), 0..300),
    ) {
        let mut stream = junk;
        for seq in 0..4 {
            stream.extend(frame(seq, 40, 30));
        }
        let stream = mutate(stream, &mutations);
        let mut d = StreamDecoder::new();
        let mut frames = 0;
        for piece in stream.chunks(chunk) {
            d.push(piece);
            while let Some(f) = d.next_frame() {
                prop_assert_eq!(f.pixels.len(), f.header.payload_len as usize);
                frames += 1;
            }
        }
        prop_assert!(frames <= 8);
        prop_assert!(d.recent_errors.len() <= homeward::vision::protocol::RECENT_ERRORS);
    }
}

// ---------------------------------------------------------------- vision map store

const HOME: LatLonDeg = LatLonDeg {
    lat_deg: 47.397742,
    lon_deg: 8.545594,
    alt_m: 488.0,
};

fn store_keyframe(id: u32, n: usize) -> MapKeyframe {
    let s = f64::from(id);
    MapKeyframe {
        id,
        t_us: 1_000_000 + u64::from(id),
        camera_m: [30.0 * s, 5.0],
        ground_center_m: [30.0 * s + 2.0, 5.0],
        footprint_m: 75.0,
        points_m: (0..n).map(|i| [i as f32, id as f32]).collect(),
        descriptors: (0..n)
            .map(|i| std::array::from_fn(|k| (i * 31 + k * 7 + id as usize) as u8))
            .collect(),
        camera_alt_m: 50.0,
        height_m: 50.0,
        point_alt_m: (0..n).map(|i| i as f32 * 0.25).collect(),
    }
}

fn same_keyframe(a: &MapKeyframe, b: &MapKeyframe) -> bool {
    a.id == b.id
        && a.t_us == b.t_us
        && a.camera_m == b.camera_m
        && a.ground_center_m == b.ground_center_m
        && a.footprint_m == b.footprint_m
        && a.points_m == b.points_m
        && a.descriptors == b.descriptors
        && a.camera_alt_m == b.camera_alt_m
        && a.height_m == b.height_m
        && a.point_alt_m == b.point_alt_m
}

fn open_store(dir: &Path) -> std::io::Result<(VisionMapStore, Vec<MapKeyframe>)> {
    VisionMapStore::open(dir, HOME.lat_deg, HOME.lon_deg, true, 1000.0).map(|(s, k, _)| (s, k))
}

proptest! {
    #![proptest_config(cases(64))]

    /// A corrupted `vision_map.bin`: opening never panics, and every keyframe it returns is
    /// one that was written, bit for bit (CRC per record). One flipped byte costs at most
    /// the record it hit.
    #[test]
    fn vision_store_loads_only_good_records(
        mutations in proptest::collection::vec(mutation(), 1..4),
        single_flip in any::<bool>(),
    ) {
        let dir = TmpDir::new("store");
        let written: Vec<MapKeyframe> = (0..6).map(|i| store_keyframe(i, 20 + i as usize)).collect();
        {
            let (mut s, _) = open_store(&dir.0).expect("a fresh store opens");
            for k in &written {
                s.append(k).expect("append");
            }
        }
        let path = dir.0.join("vision_map.bin");
        let bytes = std::fs::read(&path).expect("read");
        let mutations = if single_flip { vec![mutations[0].clone()] } else { mutations };
        let flip_only = mutations.iter().all(|m| matches!(m, Mutation::Flip { .. }));
        std::fs::write(&path, mutate(bytes, &mutations)).expect("write");
        // A corrupt header may make the store archive the file and start afresh: an error
        // or an empty map is fine, a panic or a corrupted keyframe is not.
        if let Ok((_, loaded)) = open_store(&dir.0) {
            for k in &loaded {
                prop_assert!(written.iter().any(|w| same_keyframe(w, k)), "keyframe {} altered", k.id);
            }
            if single_flip && flip_only && !loaded.is_empty() {
                prop_assert!(loaded.len() >= written.len() - 1, "{} of {} kept", loaded.len(), written.len());
            }
        }
    }
}

// ---------------------------------------------------------------- keyframe map (map.jsonl)

fn north_of_home(m: f64) -> LatLonDeg {
    LocalFrame::new(HOME).to_geodetic(&Enu3M {
        east_m: 0.0,
        north_m: m,
        up_m: 30.0,
    })
}

proptest! {
    #![proptest_config(cases(64))]

    /// A corrupted `map.jsonl`: opening never panics, and every keyframe it loads lies on
    /// the path that was flown (CRC per line; ENU recomputed from the stored WGS84).
    #[test]
    fn path_map_loads_only_good_lines(mutations in proptest::collection::vec(mutation(), 1..6)) {
        let dir = TmpDir::new("map");
        {
            let (mut m, _) = PathMap::open(&dir.0, HOME, 5.0, 100.0).expect("a fresh map opens");
            for i in 0..=40 {
                m.offer(north_of_home(f64::from(i)), [0.0; 3], 100.0 + f64::from(i)).expect("offer");
            }
            prop_assert!(m.flush(std::time::Duration::from_secs(5)));
        }
        let path = dir.0.join("map.jsonl");
        let bytes = std::fs::read(&path).expect("read");
        std::fs::write(&path, mutate(bytes, &mutations)).expect("write");
        if let Ok((m, _)) = PathMap::open(&dir.0, HOME, 5.0, 200.0) {
            for k in m.keyframes() {
                prop_assert!(k.enu.east_m.abs() < 0.01, "east {} m", k.enu.east_m);
                prop_assert!((-0.01..=40.01).contains(&k.enu.north_m), "north {} m", k.enu.north_m);
                prop_assert!(k.enu.north_m.is_finite() && k.yaw_rad.is_finite());
            }
        }
    }
}

// ---------------------------------------------------------------- configuration

const SHIPPED_CONFIG: &str = include_str!("../config/homeward.toml");

proptest! {
    #![proptest_config(cases(512))]

    /// Any mutation of the shipped configuration: parsing and the pure checks never panic;
    /// what parses validates to a list of errors or to nothing.
    #[test]
    fn config_parsing_survives_any_text(mutations in proptest::collection::vec(mutation(), 1..6)) {
        let text = mutate(SHIPPED_CONFIG.as_bytes().to_vec(), &mutations);
        let text = String::from_utf8_lossy(&text);
        if let Ok(cfg) = config::parse(&text) {
            let _ = cfg.validate();
        }
    }

    /// Random values in numeric keys: NaN, infinities, absurdly large and negative ones are
    /// refused, by the key's name; what is accepted is finite and not negative; never a
    /// panic.
    #[test]
    fn config_numbers_are_checked(
        key in prop::sample::select(vec![
            ("homing", "speed_m_s"), ("homing", "altitude_m"), ("gps_loss", "debounce_s"),
            ("link", "telemetry_hz"), ("link", "link_timeout_s"), ("mapping", "keyframe_spacing_m"),
        ]),
        value in prop_oneof![
            Just("nan".to_string()), Just("inf".to_string()), Just("-inf".to_string()),
            Just("1e308".to_string()), Just("-1".to_string()), Just("0".to_string()),
            any::<f64>().prop_map(|v| format!("{v:?}")),
        ],
    ) {
        let text = format!("[{}]\n{} = {}\n", key.0, key.1, value);
        let dotted = format!("{}.{}", key.0, key.1);
        let must_refuse = ["nan", "inf", "-inf", "1e308", "-1"].contains(&value.as_str());
        match config::parse(&text) {
            Ok(_) => {
                prop_assert!(!must_refuse, "{dotted} = {value} accepted");
                let v: f64 = value.parse().unwrap_or(f64::NAN);
                prop_assert!(v.is_finite() && v >= 0.0, "{dotted} = {value} accepted");
            }
            Err(errors) => {
                // Named by its dotted key, or (a type error from the TOML reader) in the text.
                prop_assert!(
                    errors.iter().any(|e| e.key == dotted
                        || (e.key == "(file)" && e.problem.contains(key.1))),
                    "{dotted} = {value}: {errors:?}"
                );
            }
        }
    }
}

// ---------------------------------------------------------------- plan request

const REQUEST: &str = r#"{"keyframes":[[0,0],[100,0],[100,100],[0,100],[0,200]],"position":[50,150],"edge":2,"alpha_deg":3.0}"#;

proptest! {
    #![proptest_config(cases(512))]

    /// Any mutation of a plan request: an answer (JSON, one line) that is short when it is an
    /// error, never a panic.
    #[test]
    fn plan_requests_answer_any_line(mutations in proptest::collection::vec(mutation(), 1..6)) {
        let line = mutate(REQUEST.as_bytes().to_vec(), &mutations);
        let line = String::from_utf8_lossy(&line).replace('\n', " ");
        let answer = plan_service::answer(&line);
        let v: serde_json::Value = serde_json::from_str(&answer).expect("the answer is JSON");
        prop_assert!(!answer.contains('\n'));
        if v.get("error").is_some() {
            prop_assert!(answer.len() <= 1024, "error of {} bytes", answer.len());
        }
    }
}

// ---------------------------------------------------------------- MAVLink into the state

/// The messages the daemon folds into its state, by id.
const STATE_MESSAGES: [u32; 7] = [
    0,   // HEARTBEAT
    24,  // GPS_RAW_INT
    30,  // ATTITUDE
    32,  // LOCAL_POSITION_NED
    33,  // GLOBAL_POSITION_INT
    242, // HOME_POSITION
    245, // EXTENDED_SYS_STATE
];

proptest! {
    #![proptest_config(cases(256))]

    /// Sequences of messages with random payloads, parsed as they come off the wire: the
    /// vehicle state and the GPS detector never panic, what they keep is finite, and the
    /// list of refused messages stays bounded.
    #[test]
    fn vehicle_state_survives_any_payloads(
        msgs in proptest::collection::vec(
            (prop::sample::select(STATE_MESSAGES.to_vec()), proptest::collection::vec(any::<u8>(), 0..80)),
            1..200,
        ),
    ) {
        let mut v = VehicleState::default();
        let mut d = Detector::new(DetectorConfig::default());
        for (i, (id, payload)) in msgs.iter().enumerate() {
            let t = i as f64 * 0.05;
            let Ok(msg) = MavMessage::parse(MavlinkVersion::V2, *id, payload) else {
                continue;
            };
            let _ = v.on_message(&msg, t);
            if let MavMessage::GPS_RAW_INT(g) = &msg {
                let _ = d.on_sample(&GpsSample::from_gps_raw(g, t));
            }
            let _ = d.on_tick(t);
        }
        if let Some(g) = &v.global {
            prop_assert!(g.position.is_valid());
        }
        if let Some(e) = v.enu() {
            prop_assert!(e.east_m.is_finite() && e.north_m.is_finite() && e.up_m.is_finite());
        }
        if let Some(a) = &v.attitude {
            prop_assert!(a.roll_rad.is_finite() && a.pitch_rad.is_finite() && a.yaw_rad.is_finite());
        }
        prop_assert!(v.rejected.len() <= 100);
    }
}
