//! The descriptor keyframe map on disk: every keyframe of [`super::keyframes::KeyframeMap`]
//! is appended to `STATE_DIR/vision_map.bin` and `fdatasync`ed as it is made, so a restart
//! mid-flight keeps the map. Same lifecycle as the geometric map ([`crate::daemon::map`]).
//!
//! # File format
//! Little-endian throughout:
//! ```text
//! magic     8 bytes   b"HWVMAP2\n"
//! header    record    home_lat_deg f64, home_lon_deg f64, created_wall_s f64 (24 bytes)
//! keyframe  record    id u32, t_us u64, camera_m 2 x f64, ground_center_m 2 x f64,
//!                     footprint_m f32, camera_alt_m f32, height_m f32, n u32, then
//!                     n x (x_m f32, y_m f32, alt_m f32, descriptor 32 bytes)
//!                                                               (60 + 44 n bytes)
//! ... one keyframe record per keyframe, in the order they were made; a keyframe
//!     georeferenced again (turned by the heading calibration) is appended again, and
//!     on load the last record of an id wins ([`super::keyframes::KeyframeMap::insert`])
//!
//! record    = payload_len u32 | crc32(payload) u32 | payload
//! ```
//! The CRC is CRC-32 (IEEE, `crc32fast`) of the payload alone. On read a record is refused
//! if its length exceeds [`MAX_PAYLOAD_BYTES`] (at most [`MAX_FEATURES`] features) or the
//! bytes left in the file, before anything is allocated for it: a corrupt length cannot
//! make the reader allocate gigabytes.
//!
//! # Crash safety
//! A record is written with one `write_all` and then `fdatasync`ed: when
//! [`VisionMapStore::append`] returns, the keyframe is durable. A crash can only cut the
//! last record short (or leave zeros where it should be); a failed write or sync is
//! truncated back by the writer itself. The reader loads every complete record whose CRC
//! matches, in order. A record that is short, too long, fails its CRC or does not decode is
//! skipped: the reader resynchronises on the next offset that holds a good record (its
//! length agrees with its feature count, its CRC matches and it decodes), so one flipped
//! byte or a bad length loses only its own record, and the bytes skipped stay in the file.
//! Only a tail that holds no good record is cut away (the bytes dropped are reported in
//! `skipped_bytes`), so new records never follow garbage and nothing good is ever cut. A
//! fresh file (magic and header) is written to `vision_map.bin.tmp`, synced and renamed into
//! place, so a crash never leaves a file without a header.
//!
//! Version 2 (issue 14) added the altitudes (the triangulated points, "Points off the
//! ground" in [`super::keyframes`]). A version-1 file is not read: its magic does not match,
//! so it is archived like any unreadable file and a new map begins (a map lives for one
//! flight; a daemon is not upgraded in the air).
//!
//! # Lifecycle
//! The file is reused only if asked to (`reuse`) and its home is within
//! [`SAME_HOME_M`] (horizontally) of the autopilot's. Otherwise (another home, `reuse`
//! false, unreadable magic or header) it is archived as `vision_map-<unix seconds>.bin`
//! (`-1`, `-2`, ... appended if taken) and a fresh one is started; so is the map of a
//! finished flight when the vehicle arms again ([`VisionMapStore::new_flight`]).
//!
//! # Size
//! A record is 68 + 44 n bytes: 500 features -> 22 KiB per keyframe, ~0.7 MiB per km of
//! path at 50 m height (keyframes every 30 m), up to three times that when every keyframe
//! is appended again twice (turned by the heading calibration, and its points triangulated
//! against the next keyframe: at most once each). The file is never compacted: the in-memory
//! map culls keyframes beyond `max_keyframes` (keeping the way home)
//! ([`super::keyframes::KeyframeMap::insert`]), the file keeps every keyframe of the flight
//! until the flight's map is archived. Opening reads the whole file and returns every
//! keyframe in it; the caller inserts them with `KeyframeMap::insert`, which bounds what
//! stays in memory (the returned `Vec` holds the whole file for the time of the load:
//! 65 MiB after 100 km).

use super::keyframes::{Descriptor, MapKeyframe};
use crate::geo::SAME_HOME_M;
use crate::geo::{LatLonDeg, LocalFrame};
use std::fs::{File, OpenOptions};
use std::io::{self, BufReader, Read, Write};
use std::path::{Path, PathBuf};

/// The first 8 bytes of the file (format version 2).
pub const MAGIC: &[u8; 8] = b"HWVMAP2\n";

/// Features per keyframe record, at most (the extractor keeps 50..=5000).
pub const MAX_FEATURES: usize = 100_000;

/// Payload length of a record, at most, bytes.
pub const MAX_PAYLOAD_BYTES: usize = KEYFRAME_FIXED_BYTES + MAX_FEATURES * FEATURE_BYTES;

/// Payload length and CRC in front of every payload, bytes.
const RECORD_HEAD_BYTES: u64 = 8;
/// The header payload: home latitude, longitude, created wall time.
const HEADER_PAYLOAD_BYTES: usize = 24;
/// A keyframe payload before its features.
const KEYFRAME_FIXED_BYTES: usize = 60;
/// One feature: 2 x f32 ground position, f32 altitude and a 32-byte descriptor.
const FEATURE_BYTES: usize = 44;

const FILE_NAME: &str = "vision_map.bin";
const TMP_NAME: &str = "vision_map.bin.tmp";

/// What opening the store (or starting a new flight) did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StoreReport {
    /// Keyframes loaded from disk.
    pub loaded: usize,
    /// Bytes that were not good records: between good ones (skipped over, kept in the file),
    /// plus after the last good one (a crash cuts the last one short; cut away, as they hold
    /// no good record).
    pub skipped_bytes: u64,
    /// Bad records skipped over with good ones after them.
    pub resyncs: usize,
    /// The previous file was archived here (another home, not reused, unreadable, or a new
    /// flight).
    pub archived: Option<PathBuf>,
}

/// The descriptor map's file, open for appending.
#[derive(Debug)]
pub struct VisionMapStore {
    /// The state directory (archives go there too).
    dir: PathBuf,
    /// `dir/vision_map.bin`.
    path: PathBuf,
    /// Home of this file's header (latitude, longitude), degrees.
    home_deg: [f64; 2],
    /// When this file was started, unix seconds.
    created_wall_s: f64,
    /// Open in append mode; `None` after a `new_flight` that archived the old file but could
    /// not open the new one (appends then fail rather than go to the archive).
    file: Option<File>,
    /// Length of the file, bytes: the end of the last good record.
    end_bytes: u64,
    /// Keyframe records in the file.
    records: usize,
}

impl VisionMapStore {
    /// Opens the store of `dir` (created if missing) for the home at `home_lat_deg`,
    /// `home_lon_deg`. If `reuse` and the file's home is within [`SAME_HOME_M`], returns its
    /// keyframes in file order (up to the first bad record; the rest is truncated away).
    /// Otherwise archives any existing file and starts an empty one dated `wall_s` (unix
    /// seconds).
    pub fn open(
        dir: &Path,
        home_lat_deg: f64,
        home_lon_deg: f64,
        reuse: bool,
        wall_s: f64,
    ) -> io::Result<(Self, Vec<MapKeyframe>, StoreReport)> {
        let home = home_position(home_lat_deg, home_lon_deg)?;
        std::fs::create_dir_all(dir)
            .map_err(|e| context(dir, "creating the state directory", e))?;
        let path = dir.join(FILE_NAME);
        let mut report = StoreReport::default();
        let exists = path
            .try_exists()
            .map_err(|e| context(&path, "checking for the map", e))?;
        if exists {
            if reuse {
                match load(&path)? {
                    Found::Map(m) if same_home(m.home_deg, home) => {
                        return Self::resume(dir, path, m);
                    }
                    Found::Map(m) => tracing::info!(
                        file = %path.display(),
                        map_home_lat_deg = m.home_deg[0],
                        map_home_lon_deg = m.home_deg[1],
                        home_lat_deg,
                        home_lon_deg,
                        "vision map belongs to another home: archiving it"
                    ),
                    Found::Unreadable(why) => tracing::warn!(
                        file = %path.display(),
                        reason = %why,
                        "vision map unreadable: archiving it"
                    ),
                }
            }
            report.archived = Some(archive(dir, wall_s)?);
        }
        let tmp = write_fresh(dir, home, wall_s)?;
        let file = install(dir, &tmp, &path)?;
        let store = Self {
            dir: dir.to_path_buf(),
            path,
            home_deg: home,
            created_wall_s: wall_s,
            file: Some(file),
            end_bytes: fresh_len(),
            records: 0,
        };
        Ok((store, Vec::new(), report))
    }

    /// Continues a loaded file: truncates what follows the last good record.
    fn resume(
        dir: &Path,
        path: PathBuf,
        m: Loaded,
    ) -> io::Result<(Self, Vec<MapKeyframe>, StoreReport)> {
        let file = OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(|e| context(&path, "opening for appending", e))?;
        let tail_bytes = m.file_len - m.good_end;
        let skipped_bytes = tail_bytes + m.skipped_inside;
        if tail_bytes > 0 {
            tracing::warn!(
                file = %path.display(),
                offset = m.good_end,
                skipped_bytes,
                reason = m.stop.as_deref().unwrap_or(""),
                "vision map: dropping the bytes after the last good record"
            );
            file.set_len(m.good_end)
                .and_then(|()| file.sync_data())
                .map_err(|e| context(&path, "truncating after the last good record", e))?;
        }
        let report = StoreReport {
            loaded: m.keyframes.len(),
            skipped_bytes,
            resyncs: m.resyncs,
            archived: None,
        };
        let store = Self {
            dir: dir.to_path_buf(),
            path,
            home_deg: m.home_deg,
            created_wall_s: m.created_wall_s,
            file: Some(file),
            end_bytes: m.good_end,
            records: m.keyframes.len(),
        };
        Ok((store, m.keyframes, report))
    }

    /// Appends a keyframe. The record is durable when this returns; on error the file is
    /// truncated back to what it was. Refuses (`InvalidInput`) a keyframe whose points and
    /// descriptors differ in number or that has more than [`MAX_FEATURES`].
    pub fn append(&mut self, kf: &MapKeyframe) -> io::Result<()> {
        let record = encode_keyframe(kf).map_err(|why| {
            io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("{}: keyframe {}: {why}", self.path.display(), kf.id),
            )
        })?;
        let Some(file) = self.file.as_mut() else {
            return Err(io::Error::other(format!(
                "{}: not open (starting the new flight's map failed)",
                self.path.display()
            )));
        };
        match file.write_all(&record).and_then(|()| file.sync_data()) {
            Ok(()) => {
                self.end_bytes += record.len() as u64;
                self.records += 1;
                Ok(())
            }
            Err(e) => {
                // Never leave a partial record for the next one to follow.
                let _ = file.set_len(self.end_bytes);
                Err(context(
                    &self.path,
                    &format!("appending keyframe {}", kf.id),
                    e,
                ))
            }
        }
    }

    /// Starts the map of a new flight: archives the file and starts an empty one, unless it
    /// has no keyframe and the home has not moved (as
    /// [`crate::daemon::map::KeyframeMap::new_flight`]).
    pub fn new_flight(
        &mut self,
        home_lat_deg: f64,
        home_lon_deg: f64,
        wall_s: f64,
    ) -> io::Result<StoreReport> {
        let home = home_position(home_lat_deg, home_lon_deg)?;
        if self.records == 0 && same_home(self.home_deg, home) {
            return Ok(StoreReport::default());
        }
        // The fresh file first: if that fails, nothing has changed.
        let tmp = write_fresh(&self.dir, home, wall_s)?;
        let archived = archive(&self.dir, wall_s)?;
        self.file = None;
        self.records = 0;
        self.home_deg = home;
        self.created_wall_s = wall_s;
        self.end_bytes = fresh_len();
        self.file = Some(install(&self.dir, &tmp, &self.path)?);
        Ok(StoreReport {
            archived: Some(archived),
            ..StoreReport::default()
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Home of the file (latitude, longitude), degrees.
    pub fn home_deg(&self) -> [f64; 2] {
        self.home_deg
    }

    /// When the file was started, unix seconds.
    pub fn created_wall_s(&self) -> f64 {
        self.created_wall_s
    }

    /// Keyframe records in the file (loaded and appended; never culled).
    pub fn records(&self) -> usize {
        self.records
    }

    /// Length of the file, bytes.
    pub fn len_bytes(&self) -> u64 {
        self.end_bytes
    }
}

/// An IO error naming the file and what was being done.
fn context(path: &Path, what: &str, e: io::Error) -> io::Error {
    io::Error::new(e.kind(), format!("{}: {what}: {e}", path.display()))
}

/// The home as a position (the header has no altitude), checked.
fn home_position(lat_deg: f64, lon_deg: f64) -> io::Result<[f64; 2]> {
    let p = LatLonDeg {
        lat_deg,
        lon_deg,
        alt_m: 0.0,
    };
    if !p.is_valid() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "vision map home: latitude {lat_deg} deg, longitude {lon_deg} deg \
                 is not a WGS84 position"
            ),
        ));
    }
    Ok([lat_deg, lon_deg])
}

/// Whether two homes are within [`SAME_HOME_M`] horizontally.
fn same_home(a_deg: [f64; 2], b_deg: [f64; 2]) -> bool {
    let pos = |h: [f64; 2]| LatLonDeg {
        lat_deg: h[0],
        lon_deg: h[1],
        alt_m: 0.0,
    };
    let (a, b) = (pos(a_deg), pos(b_deg));
    LocalFrame::new(a).horizontal_dist_m(&a, &b) <= SAME_HOME_M
}

/// Length prefix and CRC in front of `payload`, in one buffer.
fn record(payload: Vec<u8>) -> Vec<u8> {
    let mut out = Vec::with_capacity(RECORD_HEAD_BYTES as usize + payload.len());
    // Payloads are at most MAX_PAYLOAD_BYTES (checked by the encoders), so this fits.
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    out.extend_from_slice(&payload);
    out
}

/// Magic and header record of a fresh file.
fn fresh_bytes(home_deg: [f64; 2], wall_s: f64) -> Vec<u8> {
    let mut payload = Vec::with_capacity(HEADER_PAYLOAD_BYTES);
    for v in [home_deg[0], home_deg[1], wall_s] {
        payload.extend_from_slice(&v.to_le_bytes());
    }
    let mut out = MAGIC.to_vec();
    out.extend_from_slice(&record(payload));
    out
}

/// Length of a fresh file, bytes.
fn fresh_len() -> u64 {
    (MAGIC.len() + RECORD_HEAD_BYTES as usize + HEADER_PAYLOAD_BYTES) as u64
}

/// A keyframe's record.
fn encode_keyframe(kf: &MapKeyframe) -> Result<Vec<u8>, String> {
    let n = kf.points_m.len();
    if kf.descriptors.len() != n || kf.point_alt_m.len() != n {
        return Err(format!(
            "{n} points but {} descriptors and {} altitudes",
            kf.descriptors.len(),
            kf.point_alt_m.len()
        ));
    }
    if n > MAX_FEATURES {
        return Err(format!("{n} features, more than {MAX_FEATURES}"));
    }
    let mut p = Vec::with_capacity(KEYFRAME_FIXED_BYTES + n * FEATURE_BYTES);
    p.extend_from_slice(&kf.id.to_le_bytes());
    p.extend_from_slice(&kf.t_us.to_le_bytes());
    for v in kf.camera_m.iter().chain(&kf.ground_center_m) {
        p.extend_from_slice(&v.to_le_bytes());
    }
    p.extend_from_slice(&kf.footprint_m.to_le_bytes());
    p.extend_from_slice(&kf.camera_alt_m.to_le_bytes());
    p.extend_from_slice(&kf.height_m.to_le_bytes());
    p.extend_from_slice(&(n as u32).to_le_bytes());
    for ((pt, d), alt) in kf.points_m.iter().zip(&kf.descriptors).zip(&kf.point_alt_m) {
        p.extend_from_slice(&pt[0].to_le_bytes());
        p.extend_from_slice(&pt[1].to_le_bytes());
        p.extend_from_slice(&alt.to_le_bytes());
        p.extend_from_slice(d);
    }
    Ok(record(p))
}

/// Reads a payload field by field.
struct Fields<'a>(&'a [u8]);

impl Fields<'_> {
    fn take<const N: usize>(&mut self, what: &str) -> Result<[u8; N], String> {
        let Some((head, rest)) = self.0.split_first_chunk::<N>() else {
            return Err(format!("payload ends inside {what}"));
        };
        self.0 = rest;
        Ok(*head)
    }

    fn f64(&mut self, what: &str) -> Result<f64, String> {
        self.take(what).map(f64::from_le_bytes)
    }

    fn f32(&mut self, what: &str) -> Result<f32, String> {
        self.take(what).map(f32::from_le_bytes)
    }
}

/// A keyframe from its (CRC-checked) payload.
fn decode_keyframe(payload: &[u8]) -> Result<MapKeyframe, String> {
    let mut f = Fields(payload);
    let id = u32::from_le_bytes(f.take("id")?);
    let t_us = u64::from_le_bytes(f.take("t_us")?);
    let camera_m = [f.f64("camera_m")?, f.f64("camera_m")?];
    let ground_center_m = [f.f64("ground_center_m")?, f.f64("ground_center_m")?];
    let footprint_m = f.f32("footprint_m")?;
    let camera_alt_m = f.f32("camera_alt_m")?;
    let height_m = f.f32("height_m")?;
    // These go into the spatial index and the selection arithmetic: they must be numbers.
    if !(camera_m
        .iter()
        .chain(&ground_center_m)
        .all(|v| v.is_finite())
        && footprint_m.is_finite()
        && footprint_m > 0.0)
    {
        return Err(format!(
            "keyframe {id}: camera_m {camera_m:?}, ground_center_m {ground_center_m:?} or footprint_m {footprint_m} is not a finite position / positive size"
        ));
    }
    let n = u32::from_le_bytes(f.take("the feature count")?) as usize;
    if n > MAX_FEATURES {
        return Err(format!(
            "keyframe {id}: {n} features, more than {MAX_FEATURES}"
        ));
    }
    if f.0.len() != n * FEATURE_BYTES {
        return Err(format!(
            "keyframe {id}: {n} features need {} bytes, the payload has {}",
            n * FEATURE_BYTES,
            f.0.len()
        ));
    }
    let mut points_m = Vec::with_capacity(n);
    let mut descriptors: Vec<Descriptor> = Vec::with_capacity(n);
    let mut point_alt_m = Vec::with_capacity(n);
    for _ in 0..n {
        points_m.push([f.f32("a point")?, f.f32("a point")?]);
        point_alt_m.push(f.f32("a point's altitude")?);
        descriptors.push(f.take("a descriptor")?);
    }
    Ok(MapKeyframe {
        id,
        t_us,
        camera_m,
        ground_center_m,
        footprint_m,
        points_m,
        descriptors,
        camera_alt_m,
        height_m,
        point_alt_m,
    })
}

/// The next record of a file being read.
enum Next {
    /// A payload whose CRC matched.
    Payload(Vec<u8>),
    /// The file ends here, between records.
    End,
    /// What follows is not a good record: why.
    Bad(String),
}

/// Reads the record at the reader's position, `remaining` bytes before the end of the file.
/// Allocates for the payload only once its length is known to be at most `max_payload` and
/// what the file still holds.
fn next_record(r: &mut impl Read, remaining: u64, max_payload: usize) -> io::Result<Next> {
    if remaining == 0 {
        return Ok(Next::End);
    }
    if remaining < RECORD_HEAD_BYTES {
        return Ok(Next::Bad(format!(
            "{remaining} bytes left, less than a record head"
        )));
    }
    let mut head = [0u8; 8];
    r.read_exact(&mut head)?;
    let [l0, l1, l2, l3, c0, c1, c2, c3] = head;
    let len = u32::from_le_bytes([l0, l1, l2, l3]);
    let crc = u32::from_le_bytes([c0, c1, c2, c3]);
    if len as usize > max_payload {
        return Ok(Next::Bad(format!(
            "payload length {len} bytes, more than the {max_payload} allowed"
        )));
    }
    let left = remaining - RECORD_HEAD_BYTES;
    if u64::from(len) > left {
        return Ok(Next::Bad(format!(
            "record cut short: payload length {len} bytes, {left} left in the file"
        )));
    }
    let mut payload = vec![0u8; len as usize];
    r.read_exact(&mut payload)?;
    let actual = crc32fast::hash(&payload);
    if actual != crc {
        return Ok(Next::Bad(format!(
            "CRC mismatch: stored {crc:#010x}, payload {actual:#010x}"
        )));
    }
    Ok(Next::Payload(payload))
}

/// A file read up to its first bad record.
struct Loaded {
    home_deg: [f64; 2],
    created_wall_s: f64,
    keyframes: Vec<MapKeyframe>,
    /// End of the last good record, bytes.
    good_end: u64,
    /// Length of the file, bytes.
    file_len: u64,
    /// The first bad record's offset and why.
    stop: Option<String>,
    /// Bytes of bad records skipped over between good ones (kept in the file).
    skipped_inside: u64,
    /// Times reading resynchronised past a bad record.
    resyncs: usize,
}

/// What reading a file found.
enum Found {
    Map(Loaded),
    /// The magic or header is unreadable: why.
    Unreadable(String),
}

/// Reads a map file. IO errors (other than the file's contents) are errors.
fn load(path: &Path) -> io::Result<Found> {
    let ctx = |e| context(path, "reading", e);
    let file = File::open(path).map_err(ctx)?;
    let file_len = file.metadata().map_err(ctx)?.len();
    let mut r = BufReader::with_capacity(64 * 1024, file);
    let mut magic = [0u8; 8];
    if file_len < magic.len() as u64 {
        return Ok(Found::Unreadable(format!(
            "{file_len} bytes, shorter than the magic"
        )));
    }
    r.read_exact(&mut magic).map_err(ctx)?;
    if &magic != MAGIC {
        return Ok(Found::Unreadable(format!(
            "magic \"{}\", expected \"{}\"",
            magic.escape_ascii(),
            MAGIC.escape_ascii()
        )));
    }
    let mut pos = magic.len() as u64;
    let header = match next_record(&mut r, file_len - pos, HEADER_PAYLOAD_BYTES).map_err(ctx)? {
        Next::Payload(p) => p,
        Next::End => return Ok(Found::Unreadable("no header record".into())),
        Next::Bad(why) => return Ok(Found::Unreadable(format!("header: {why}"))),
    };
    pos += RECORD_HEAD_BYTES + header.len() as u64;
    let mut h = Fields(&header);
    let (Ok(lat), Ok(lon), Ok(created_wall_s)) = (h.f64("lat"), h.f64("lon"), h.f64("wall_s"))
    else {
        return Ok(Found::Unreadable(format!(
            "header payload is {} bytes, expected {HEADER_PAYLOAD_BYTES}",
            header.len()
        )));
    };
    // The keyframe records, read whole: a bad record is skipped over by resynchronising on
    // the next position that holds a good one, so one flipped byte or a bad length loses
    // only its own record (peak memory: the file once more during the load).
    let mut rest = Vec::new();
    r.read_to_end(&mut rest).map_err(ctx)?;
    let base = pos;
    let mut at = 0usize;
    let mut keyframes = Vec::new();
    let mut stop = None;
    let mut skipped_inside = 0u64;
    let mut resyncs = 0usize;
    let mut good_end = base;
    while at < rest.len() {
        match record_at(&rest, at) {
            Ok((kf, next)) => {
                keyframes.push(kf);
                at = next;
                good_end = base + at as u64;
            }
            Err(why) => {
                let offset = base + at as u64;
                match (at + 1..rest.len()).find(|&q| record_at(&rest, q).is_ok()) {
                    Some(q) => {
                        tracing::warn!(offset, skipped = q - at, reason = %why, "vision map: bad record skipped, resynchronised on the next good one");
                        stop.get_or_insert(format!("at byte {offset}: {why}"));
                        skipped_inside += (q - at) as u64;
                        resyncs += 1;
                        at = q;
                    }
                    None => {
                        stop = Some(format!("at byte {offset}: {why}"));
                        break;
                    }
                }
            }
        }
    }
    Ok(Found::Map(Loaded {
        home_deg: [lat, lon],
        created_wall_s,
        keyframes,
        good_end,
        file_len,
        stop,
        skipped_inside,
        resyncs,
    }))
}

/// The keyframe record starting at `at` of `buf` and where the next one starts; why not.
/// Cheap to refuse: the length must fit, and match the feature count in the payload, before
/// the CRC is computed.
fn record_at(buf: &[u8], at: usize) -> Result<(MapKeyframe, usize), String> {
    let word = |i: usize| -> Option<u32> {
        let b = buf.get(i..i.checked_add(4)?)?;
        Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    };
    let (Some(len), Some(crc)) = (word(at), word(at + 4)) else {
        return Err(format!(
            "{} bytes left, less than a record head",
            buf.len() - at
        ));
    };
    let len = len as usize;
    if len > MAX_PAYLOAD_BYTES {
        return Err(format!(
            "payload length {len} bytes, more than the {MAX_PAYLOAD_BYTES} allowed"
        ));
    }
    let start = at + RECORD_HEAD_BYTES as usize;
    let left = buf.len() - start.min(buf.len());
    if len > left {
        return Err(format!(
            "record cut short: payload length {len} bytes, {left} left in the file"
        ));
    }
    // The feature count sits after the fixed fields: the length must agree with it.
    let n = word(start + KEYFRAME_FIXED_BYTES - 4).map(|n| n as usize);
    if len < KEYFRAME_FIXED_BYTES
        || n.is_none_or(|n| n > MAX_FEATURES || KEYFRAME_FIXED_BYTES + n * FEATURE_BYTES != len)
    {
        return Err(format!(
            "payload length {len} bytes does not match its feature count"
        ));
    }
    let payload = &buf[start..start + len];
    let actual = crc32fast::hash(payload);
    if actual != crc {
        return Err(format!(
            "CRC mismatch: stored {crc:#010x}, payload {actual:#010x}"
        ));
    }
    let kf = decode_keyframe(payload)?;
    Ok((kf, start + len))
}

/// Moves `dir/vision_map.bin` to `dir/vision_map-<unix seconds>[-N].bin`.
fn archive(dir: &Path, wall_s: f64) -> io::Result<PathBuf> {
    let secs = wall_s as u64;
    let mut to = dir.join(format!("vision_map-{secs}.bin"));
    let mut n = 1;
    while to.exists() {
        to = dir.join(format!("vision_map-{secs}-{n}.bin"));
        n += 1;
    }
    let from = dir.join(FILE_NAME);
    std::fs::rename(&from, &to)
        .map_err(|e| context(&from, &format!("archiving to {}", to.display()), e))?;
    sync_dir(dir);
    Ok(to)
}

/// Writes a fresh file (magic, header) to `dir/vision_map.bin.tmp`, synced.
fn write_fresh(dir: &Path, home_deg: [f64; 2], wall_s: f64) -> io::Result<PathBuf> {
    let tmp = dir.join(TMP_NAME);
    let mut f = OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .open(&tmp)
        .map_err(|e| context(&tmp, "creating", e))?;
    f.write_all(&fresh_bytes(home_deg, wall_s))
        .and_then(|()| f.sync_all())
        .map_err(|e| context(&tmp, "writing the header", e))?;
    Ok(tmp)
}

/// Renames the fresh file into place and opens it for appending.
fn install(dir: &Path, tmp: &Path, path: &Path) -> io::Result<File> {
    std::fs::rename(tmp, path)
        .map_err(|e| context(tmp, &format!("renaming to {}", path.display()), e))?;
    sync_dir(dir);
    OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(|e| context(path, "opening for appending", e))
}

fn sync_dir(dir: &Path) {
    // Makes a created or renamed file's directory entry durable; not all filesystems allow it.
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Records the largest allocation made by the current thread, so a test can check that a
/// corrupt length is refused before anything is allocated for it (only in this crate's unit
/// test binary).
#[cfg(test)]
mod alloc_probe {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    thread_local! {
        // Const-initialised and without a destructor: using it does not allocate.
        static LARGEST_BYTES: Cell<usize> = const { Cell::new(0) };
    }

    struct Probe;

    fn note(bytes: usize) {
        let _ = LARGEST_BYTES.try_with(|c| c.set(c.get().max(bytes)));
    }

    // SAFETY: every call is forwarded unchanged to the system allocator.
    unsafe impl GlobalAlloc for Probe {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            note(layout.size());
            unsafe { System.alloc(layout) }
        }

        unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
            note(layout.size());
            unsafe { System.alloc_zeroed(layout) }
        }

        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            note(new_size);
            unsafe { System.realloc(ptr, layout, new_size) }
        }

        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    #[global_allocator]
    static GLOBAL: Probe = Probe;

    /// Forgets what this thread allocated so far.
    pub fn reset() {
        LARGEST_BYTES.with(|c| c.set(0));
    }

    /// The largest allocation this thread asked for since [`reset`], bytes.
    pub fn largest_bytes() -> usize {
        LARGEST_BYTES.with(Cell::get)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geo::Enu3M;

    const HOME: [f64; 2] = [47.397742, 8.545594];

    /// A unique directory, removed when dropped.
    struct TmpDir(PathBuf);

    impl TmpDir {
        fn new(name: &str) -> Self {
            let d = std::env::temp_dir().join(format!(
                "homeward-vision-store-{name}-{}",
                std::process::id()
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

    /// `n` features, every field distinct, some floats unusual (-0.0, subnormal, NaN).
    fn kf(id: u32, n: usize) -> MapKeyframe {
        let s = f64::from(id);
        MapKeyframe {
            id,
            t_us: 1_700_000_000_123_456 + u64::from(id),
            camera_m: [30.0 * s + 0.1, -12.345_678_9 * s],
            ground_center_m: [30.0 * s + 7.25, f64::MIN_POSITIVE],
            footprint_m: 75.125 + id as f32,
            points_m: (0..n)
                .map(|i| match i {
                    0 => [-0.0, f32::from_bits(1)],
                    1 => [f32::from_bits(0x7fc0_1234), 1e30],
                    _ => [i as f32 * 0.37 - 50.0, id as f32 * 1.5 + i as f32],
                })
                .collect(),
            descriptors: (0..n)
                .map(|i| std::array::from_fn(|k| (i * 31 + k * 7 + id as usize) as u8))
                .collect(),
            camera_alt_m: 50.5 + id as f32,
            height_m: 48.25,
            point_alt_m: (0..n)
                .map(|i| match i {
                    0 => f32::NAN,
                    _ => i as f32 * 0.5 - 3.0,
                })
                .collect(),
        }
    }

    /// Every field as bits, so -0.0 and NaN compare exactly.
    #[allow(clippy::type_complexity)]
    fn bits(k: &MapKeyframe) -> (u32, u64, [u64; 4], [u32; 3], Vec<[u32; 3]>, Vec<Descriptor>) {
        (
            k.id,
            k.t_us,
            [
                k.camera_m[0].to_bits(),
                k.camera_m[1].to_bits(),
                k.ground_center_m[0].to_bits(),
                k.ground_center_m[1].to_bits(),
            ],
            [
                k.footprint_m.to_bits(),
                k.camera_alt_m.to_bits(),
                k.height_m.to_bits(),
            ],
            k.points_m
                .iter()
                .zip(&k.point_alt_m)
                .map(|(p, a)| [p[0].to_bits(), p[1].to_bits(), a.to_bits()])
                .collect(),
            k.descriptors.clone(),
        )
    }

    fn assert_same(a: &[MapKeyframe], b: &[MapKeyframe]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert_eq!(bits(x), bits(y), "keyframe {}", x.id);
        }
    }

    fn open(
        dir: &Path,
        home: [f64; 2],
        reuse: bool,
    ) -> (VisionMapStore, Vec<MapKeyframe>, StoreReport) {
        VisionMapStore::open(dir, home[0], home[1], reuse, 1000.0).unwrap()
    }

    fn north_of_home(m: f64) -> [f64; 2] {
        let f = LocalFrame::new(LatLonDeg {
            lat_deg: HOME[0],
            lon_deg: HOME[1],
            alt_m: 0.0,
        });
        let p = f.to_geodetic(&Enu3M {
            east_m: 0.0,
            north_m: m,
            up_m: 0.0,
        });
        [p.lat_deg, p.lon_deg]
    }

    #[test]
    fn keyframes_round_trip_bit_exact() {
        let dir = TmpDir::new("round-trip");
        let (mut s, kfs, r) = open(&dir.0, HOME, true);
        assert!(kfs.is_empty());
        assert_eq!(r, StoreReport::default());
        let written: Vec<MapKeyframe> = [(0, 500), (1, 0), (2, 3), (7, 1)]
            .into_iter()
            .map(|(id, n)| kf(id, n))
            .collect();
        for k in &written {
            s.append(k).unwrap();
        }
        let len = s.len_bytes();
        assert_eq!(len, std::fs::metadata(s.path()).unwrap().len());
        drop(s);
        let (s, kfs, r) = open(&dir.0, HOME, true);
        assert_eq!(
            r,
            StoreReport {
                loaded: 4,
                skipped_bytes: 0,
                resyncs: 0,
                archived: None
            }
        );
        assert_same(&kfs, &written);
        assert_eq!(s.records(), 4);
        assert_eq!(s.len_bytes(), len);
        assert_eq!(s.home_deg(), HOME);
        // 500 features: 20 060 bytes on disk.
        assert_eq!(len, fresh_len() + 22_068 + 68 + (68 + 132) + (68 + 44));
    }

    #[test]
    fn a_record_cut_at_any_byte_loses_only_itself_and_appending_goes_on() {
        let dir = TmpDir::new("cut");
        let (mut s, _, _) = open(&dir.0, HOME, true);
        let written = vec![kf(0, 4), kf(1, 2), kf(2, 3)];
        for k in &written {
            s.append(k).unwrap();
        }
        let full = std::fs::read(s.path()).unwrap();
        let path = s.path().to_path_buf();
        drop(s);
        let last_start = full.len() - (68 + 3 * 44);
        for cut in last_start..full.len() {
            std::fs::write(&path, &full[..cut]).unwrap();
            let (mut s, kfs, r) = open(&dir.0, HOME, true);
            assert_eq!(
                (r.loaded, r.skipped_bytes, r.archived.clone()),
                (2, (cut - last_start) as u64, None),
                "cut at {cut}"
            );
            assert_same(&kfs, &written[..2]);
            assert_eq!(std::fs::metadata(&path).unwrap().len(), last_start as u64);
            s.append(&kf(9, 5)).unwrap();
            drop(s);
            let (_, kfs, r) = open(&dir.0, HOME, true);
            assert_eq!((r.loaded, r.skipped_bytes), (3, 0), "cut at {cut}");
            assert_same(&kfs[2..], &[kf(9, 5)]);
        }
    }

    #[test]
    fn a_flipped_payload_byte_loses_only_its_record() {
        let dir = TmpDir::new("crc");
        let (mut s, _, _) = open(&dir.0, HOME, true);
        let written: Vec<MapKeyframe> = (0..8).map(|i| kf(i, 4)).collect();
        for k in &written {
            s.append(k).unwrap();
        }
        let path = s.path().to_path_buf();
        drop(s);
        let mut bytes = std::fs::read(&path).unwrap();
        let rec = 68 + 4 * 44;
        let second = fresh_len() as usize + rec;
        // The last byte of the second record: a descriptor byte, only the CRC can tell.
        bytes[second + rec - 1] ^= 0x01;
        std::fs::write(&path, &bytes).unwrap();
        // Before: loading stopped there and the file was cut: 7 of 8 keyframes lost.
        let (mut s, kfs, r) = open(&dir.0, HOME, true);
        assert_eq!((r.loaded, r.skipped_bytes, r.resyncs), (7, rec as u64, 1));
        let mut expect = written.clone();
        expect.remove(1);
        assert_same(&kfs, &expect);
        // Nothing with good data in it was cut; appending goes on after the last record.
        assert_eq!(std::fs::metadata(&path).unwrap().len(), bytes.len() as u64);
        s.append(&kf(8, 4)).unwrap();
        drop(s);
        let (_, kfs, r) = open(&dir.0, HOME, true);
        assert_eq!((r.loaded, r.resyncs), (8, 1));
        assert_eq!(kfs.last().map(|k| k.id), Some(8));
    }

    #[test]
    fn a_bad_length_loses_only_its_record() {
        let dir = TmpDir::new("badlen");
        let (mut s, _, _) = open(&dir.0, HOME, true);
        let written: Vec<MapKeyframe> = (0..6).map(|i| kf(i, 3)).collect();
        for k in &written {
            s.append(k).unwrap();
        }
        let path = s.path().to_path_buf();
        drop(s);
        let mut bytes = std::fs::read(&path).unwrap();
        let rec = 68 + 3 * 44;
        let third = fresh_len() as usize + 2 * rec;
        bytes[third..third + 4].copy_from_slice(&1_000_000u32.to_le_bytes());
        std::fs::write(&path, &bytes).unwrap();
        let (_, kfs, r) = open(&dir.0, HOME, true);
        assert_eq!((r.loaded, r.resyncs), (5, 1));
        assert_eq!(
            kfs.iter().map(|k| k.id).collect::<Vec<_>>(),
            [0, 1, 3, 4, 5]
        );
    }

    #[test]
    fn a_zero_filled_tail_is_dropped() {
        // Zeros pass the CRC (CRC-32 of nothing is 0) but are not a keyframe.
        let dir = TmpDir::new("zeros");
        let (mut s, _, _) = open(&dir.0, HOME, true);
        s.append(&kf(0, 2)).unwrap();
        let path = s.path().to_path_buf();
        let good = s.len_bytes();
        drop(s);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes.extend_from_slice(&[0; 4096]);
        std::fs::write(&path, &bytes).unwrap();
        let (_, kfs, r) = open(&dir.0, HOME, true);
        assert_eq!((kfs.len(), r.skipped_bytes), (1, 4096));
        assert_eq!(std::fs::metadata(&path).unwrap().len(), good);
    }

    #[test]
    fn a_corrupt_huge_length_is_refused_without_allocating_it() {
        let dir = TmpDir::new("huge");
        let (mut s, _, _) = open(&dir.0, HOME, true);
        s.append(&kf(0, 2)).unwrap();
        let path = s.path().to_path_buf();
        let good = s.len_bytes();
        drop(s);
        // Over the cap; within the cap but beyond the end of the file.
        for len in [u32::MAX - 7, MAX_PAYLOAD_BYTES as u32] {
            let mut bytes = std::fs::read(&path).unwrap();
            bytes.truncate(good as usize);
            bytes.extend_from_slice(&len.to_le_bytes());
            bytes.extend_from_slice(&[0xAB; 4 + 100]);
            std::fs::write(&path, &bytes).unwrap();
            alloc_probe::reset();
            let (_, kfs, r) = open(&dir.0, HOME, true);
            let largest = alloc_probe::largest_bytes();
            assert!(largest < 1 << 20, "length {len}: allocated {largest} bytes");
            assert_eq!((kfs.len(), r.skipped_bytes), (1, 108), "length {len}");
        }
    }

    #[test]
    fn another_home_archives_and_starts_empty() {
        let dir = TmpDir::new("home");
        let (mut s, _, _) = open(&dir.0, HOME, true);
        s.append(&kf(0, 3)).unwrap();
        let old = std::fs::read(s.path()).unwrap();
        drop(s);
        // 1.5 m away is the same home.
        let (_, kfs, r) = open(&dir.0, north_of_home(1.5), true);
        assert_eq!((kfs.len(), r.archived), (1, None));
        let elsewhere = north_of_home(2.5);
        let (s, kfs, r) = open(&dir.0, elsewhere, true);
        assert!(kfs.is_empty() && r.loaded == 0 && s.records() == 0);
        let archived = r.archived.unwrap();
        assert_eq!(archived, dir.0.join("vision_map-1000.bin"));
        assert_eq!(std::fs::read(&archived).unwrap(), old);
        drop(s);
        let (s, kfs, r) = open(&dir.0, elsewhere, true);
        assert!(kfs.is_empty() && r == StoreReport::default());
        assert_eq!(s.home_deg(), elsewhere);
    }

    #[test]
    fn reuse_false_archives() {
        let dir = TmpDir::new("no-reuse");
        let (mut s, _, _) = open(&dir.0, HOME, false);
        s.append(&kf(0, 3)).unwrap();
        drop(s);
        let (mut s, kfs, r) = open(&dir.0, HOME, false);
        assert!(kfs.is_empty() && s.records() == 0);
        assert_eq!(r.archived, Some(dir.0.join("vision_map-1000.bin")));
        s.append(&kf(0, 3)).unwrap();
        drop(s);
        // Same second: the name takes a suffix, the first archive stays.
        let (_, kfs, r) = open(&dir.0, HOME, false);
        assert!(kfs.is_empty());
        assert_eq!(r.archived, Some(dir.0.join("vision_map-1000-1.bin")));
        assert!(dir.0.join("vision_map-1000.bin").exists());
    }

    #[test]
    fn an_unreadable_header_archives() {
        let dir = TmpDir::new("header");
        let (s, _, _) = open(&dir.0, HOME, true);
        let path = s.path().to_path_buf();
        drop(s);
        let fresh = std::fs::read(&path).unwrap();
        for cut in 0..fresh.len() {
            std::fs::write(&path, &fresh[..cut]).unwrap();
            let (_, _, r) = open(&dir.0, HOME, true);
            let archived = r.archived.expect("a cut header is archived");
            std::fs::remove_file(archived).unwrap();
            assert_eq!(std::fs::read(&path).unwrap(), fresh, "cut at {cut}");
        }
    }

    #[test]
    fn new_flight_archives_and_starts_empty() {
        let dir = TmpDir::new("new-flight");
        let (mut s, _, _) = open(&dir.0, HOME, true);
        // Nothing recorded, same home: nothing to archive (as the geometric map).
        assert_eq!(
            s.new_flight(HOME[0], HOME[1], 1500.0).unwrap(),
            StoreReport::default()
        );
        s.append(&kf(0, 3)).unwrap();
        let r = s.new_flight(HOME[0], HOME[1], 2000.0).unwrap();
        assert_eq!(r.archived, Some(dir.0.join("vision_map-2000.bin")));
        assert_eq!((s.records(), s.created_wall_s()), (0, 2000.0));
        s.append(&kf(1, 2)).unwrap();
        drop(s);
        let (_, kfs, r) = open(&dir.0, HOME, true);
        assert_same(&kfs, &[kf(1, 2)]);
        assert_eq!(r.archived, None);
    }

    #[test]
    fn a_keyframe_that_could_not_be_read_back_is_refused() {
        let dir = TmpDir::new("refuse");
        let (mut s, _, _) = open(&dir.0, HOME, true);
        let mut bad = kf(0, 3);
        bad.descriptors.pop();
        let e = s.append(&bad).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
        assert!(e.to_string().contains("3 points but 2 descriptors"), "{e}");
        assert_eq!(s.len_bytes(), fresh_len());
        assert_eq!(std::fs::metadata(s.path()).unwrap().len(), fresh_len());
    }
}
