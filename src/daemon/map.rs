//! The keyframe map, geometric part: where the vehicle was while GPS was good, in the local
//! ENU frame anchored at home, kept on disk so a restart mid-flight keeps it.
//!
//! # Storage
//! `STATE_DIR/map.jsonl`: a header line (`{"homeward_map":1,"home":{...}}`), then one line
//! per keyframe, appended and `fdatasync`ed as it is made (at 5 m spacing and 10 m/s, two
//! small writes a second) by a writer thread ([`super::writer`]), never by the control loop.
//! A keyframe is in memory the moment it is made, whatever the disk does: when the disk
//! fails (full, I/O error) the write is retried every second, and lines the writer's queue
//! cannot take wait in [`KeyframeMap`] until it can ([`KeyframeMap::pump`]). A crash can only cut the last line short; the reader skips a line
//! it cannot parse (and says so), and the writer starts a fresh line after a cut one. A map
//! whose home differs from the autopilot's by more than [`SAME_HOME_M`] is archived
//! (`map-<unix seconds>.jsonl`) rather than reused, and so is the map of a finished flight
//! when the vehicle arms again.
//!
//! # Memory
//! A keyframe is 80 bytes in memory (the vision part adds its descriptors elsewhere) and a
//! line of about 300 bytes on disk (full-precision JSON plus its checksum; ~57 KB per km was
//! measured at 5 m spacing, 200 keyframes per km): 100 km of flight is 1.6 MB in memory and
//! about 6 MB on disk.
//!
//! # Culling
//! The planner's network costs about 300 bytes a point (1e6 points took 330 MiB in
//! `homeward plan`), more than the unit's `MemoryMax`, so the map in memory holds at most
//! `mapping.max_keyframes` ([`KeyframeMap::set_max_keyframes`]; 0 = no limit). Beyond it the
//! map is culled to 90 % of it by a rule that keeps the way home ([`cull`]): the first
//! keyframe (at home) and the most recent tenth stay as they are; the older path is
//! simplified (Ramer-Douglas-Peucker, the tolerance doubled from 0.5 m until the count
//! fits), which removes keyframes along straight runs and keeps corners, junctions and the
//! shape within the tolerance; only past a tolerance of twice the spacing is the older path
//! thinned evenly (every other keyframe). The file is not rewritten: a culled keyframe stays
//! on disk, and a map loaded from disk is culled the same way.

use super::writer::{AppendWriter, Push, Sink, Status};
use crate::geo::{Enu3M, LatLonDeg, LocalFrame};
use crate::planner::EnuM;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::fs::{File, OpenOptions};
use std::io::{self, BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Culls `kfs` (flight order) to at most `target` keyframes, keeping the way home (see the
/// module docs): the first one and the newest tenth of `target` untouched, the older path
/// simplified with a tolerance doubled from 0.5 m, then thinned evenly once the tolerance
/// would pass `2 x spacing_m`. A map of `target` or fewer is left as it is.
pub fn cull(kfs: &mut Vec<Keyframe>, target: usize, spacing_m: f64) {
    let tail = (target / 10).max(1);
    if kfs.len() <= target || target < tail + 2 {
        return;
    }
    let max_tol_m = (2.0 * spacing_m).max(1.0);
    let mut tol_m: f64 = 0.5;
    while kfs.len() > target {
        // The older part: from the first keyframe to the first of the tail (both kept).
        let end = kfs.len() - tail;
        let keep = if tol_m <= max_tol_m {
            // In pieces of SIMPLIFY_PIECE (their ends kept): the simplification costs the
            // piece's length per split, and a lawnmower's corners split it unevenly (one
            // piece of 50 000 took 220 ms, in the control loop).
            let mut keep = Vec::with_capacity(end);
            let mut a = 0;
            while a + 1 < end {
                let b = (a + SIMPLIFY_PIECE).min(end - 1);
                let piece = simplify(&kfs[a..=b], tol_m);
                keep.extend_from_slice(&piece[..piece.len() - 1]);
                a = b;
            }
            keep.push(true);
            keep
        } else {
            (0..end).map(|i| i % 2 == 0 || i == end - 1).collect()
        };
        let mut i = 0;
        kfs.retain(|_| {
            let k = i >= end || keep[i];
            i += 1;
            k
        });
        tol_m *= 2.0;
    }
}

/// Keyframes simplified at a time by [`cull`].
const SIMPLIFY_PIECE: usize = 128;

/// Ramer-Douglas-Peucker on the horizontal positions: which keyframes to keep so that every
/// removed one lies within `tol_m` of the simplified line (first and last kept). Iterative
/// (an explicit stack: a 1e6-keyframe straight run must not overflow the thread's stack).
fn simplify(kfs: &[Keyframe], tol_m: f64) -> Vec<bool> {
    let n = kfs.len();
    let mut keep = vec![false; n];
    if n == 0 {
        return keep;
    }
    keep[0] = true;
    keep[n - 1] = true;
    let p = |i: usize| kfs[i].enu.horizontal();
    let mut stack = vec![(0, n - 1)];
    while let Some((a, b)) = stack.pop() {
        if b <= a + 1 {
            continue;
        }
        let (pa, pb) = (p(a), p(b));
        let (far, far_m) = (a + 1..b)
            .map(|i| (i, dist_to_segment_m(p(i), pa, pb)))
            .fold((a, -1.0), |m, x| if x.1 > m.1 { x } else { m });
        if far_m > tol_m {
            keep[far] = true;
            stack.push((a, far));
            stack.push((far, b));
        }
    }
    keep
}

fn dist_to_segment_m(q: EnuM, a: EnuM, b: EnuM) -> f64 {
    let (dx, dy) = (b.x - a.x, b.y - a.y);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((q.x - a.x) * dx + (q.y - a.y) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (q.x - (a.x + t * dx)).hypot(q.y - (a.y + t * dy))
}

/// Keyframe lines the writer thread may hold queued.
const WRITER_QUEUE: usize = 4096;

pub use crate::geo::SAME_HOME_M;

/// A stored keyframe's `enu` may differ this much from the one recomputed from its WGS84
/// position (the same computation, so only corruption differs), metres.
pub const ENU_TOLERANCE_M: f64 = 0.01;

/// One keyframe line: JSON, a tab, the CRC-32 of the JSON in hex.
fn keyframe_line(k: &Keyframe) -> io::Result<Vec<u8>> {
    let json = serde_json::to_string(k)?;
    let crc = crc32fast::hash(json.as_bytes());
    Ok(format!("{json}\t{crc:08x}\n").into_bytes())
}

/// A keyframe from a line, checked (see [`KeyframeMap::read`]); `None` if it fails.
fn parse_line(line: &str, frame: &LocalFrame) -> Option<Keyframe> {
    let json = match line.rsplit_once('\t') {
        Some((json, crc)) => {
            let stored = u32::from_str_radix(crc.trim(), 16).ok()?;
            (crc32fast::hash(json.as_bytes()) == stored).then_some(json)?
        }
        None => line, // a map from before the checksum
    };
    let mut k: Keyframe = serde_json::from_str(json).ok()?;
    if !k.position.is_valid() {
        return None;
    }
    let enu = frame.to_enu(&k.position);
    let off = (enu.east_m - k.enu.east_m)
        .hypot(enu.north_m - k.enu.north_m)
        .hypot(enu.up_m - k.enu.up_m);
    if off.is_nan() || off > ENU_TOLERANCE_M {
        return None;
    }
    k.enu = enu;
    Some(k)
}

/// One keyframe: a pose while GPS was good.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Keyframe {
    /// Unix time, seconds.
    pub wall_s: f64,
    /// WGS84 position (altitude AMSL).
    pub position: LatLonDeg,
    /// The same in the home frame.
    pub enu: Enu3M,
    /// Attitude (yaw 0 = north, clockwise), radians.
    pub roll_rad: f64,
    /// Pitch, radians.
    pub pitch_rad: f64,
    /// Yaw, radians.
    pub yaw_rad: f64,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    homeward_map: u32,
    home: LatLonDeg,
    created_wall_s: f64,
}

/// What opening the store found.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OpenReport {
    /// Keyframes loaded from disk.
    pub loaded: usize,
    /// Lines skipped as unreadable (a crash cuts the last one short).
    pub skipped_lines: usize,
    /// A previous map was archived here (different home, or a new flight).
    pub archived: Option<PathBuf>,
    /// Why it was archived.
    pub archived_why: Option<String>,
}

/// The keyframe map and its file.
#[derive(Debug)]
pub struct KeyframeMap {
    frame: LocalFrame,
    spacing_m: f64,
    keyframes: Vec<Keyframe>,
    /// At most this many in memory (0 = no limit; [`cull`]).
    max_keyframes: usize,
    /// Keyframes culled from memory so far.
    culled: usize,
    /// Keyframes numbered so far: those loaded, then one more for each made (the flight
    /// record's keyframe number, unique whatever the culling).
    numbered: usize,
    dir: PathBuf,
    writer: AppendWriter,
    /// Lines the writer's queue could not take yet, oldest first.
    unsaved: VecDeque<Vec<u8>>,
    /// Lines handed to the writer.
    queued: u64,
}

/// How the map's file is doing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DiskState {
    /// The writer's counters and current error.
    pub writer: Status,
    /// Keyframes in memory not yet handed to the writer.
    pub unsaved: usize,
    /// Keyframes handed over and not yet written.
    pub pending: u64,
}

fn map_path(dir: &Path) -> PathBuf {
    dir.join("map.jsonl")
}

fn archive(dir: &Path, wall_s: f64) -> io::Result<PathBuf> {
    let mut to = dir.join(format!("map-{}.jsonl", wall_s as u64));
    let mut n = 1;
    while to.exists() {
        to = dir.join(format!("map-{}-{n}.jsonl", wall_s as u64));
        n += 1;
    }
    std::fs::rename(map_path(dir), &to)?;
    Ok(to)
}

/// Deletes all but the newest `keep` archives of each kind in `dir` (`map-<unix s>*.jsonl`,
/// `vision_map-<unix s>*.bin`, newest by modification time). Returns the files deleted.
pub fn prune_archives(dir: &Path, keep: usize) -> io::Result<Vec<PathBuf>> {
    let mut kinds: [Vec<(std::time::SystemTime, PathBuf)>; 2] = [Vec::new(), Vec::new()];
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        let kind = if name.starts_with("map-") && name.ends_with(".jsonl") {
            0
        } else if name.starts_with("vision_map-") && name.ends_with(".bin") {
            1
        } else {
            continue;
        };
        let modified = entry
            .metadata()
            .and_then(|m| m.modified())
            .unwrap_or(std::time::UNIX_EPOCH);
        kinds[kind].push((modified, entry.path()));
    }
    let mut deleted = Vec::new();
    for mut files in kinds {
        files.sort_by(|a, b| b.0.cmp(&a.0).then_with(|| b.1.cmp(&a.1)));
        for (_, path) in files.into_iter().skip(keep) {
            std::fs::remove_file(&path)?;
            deleted.push(path);
        }
    }
    Ok(deleted)
}

fn sync_dir(dir: &Path) {
    // Makes a created or renamed file's directory entry durable; not all filesystems allow it.
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

impl KeyframeMap {
    /// Opens the map of `dir` for `home`: loads it if it belongs to the same home, else
    /// archives it and starts an empty one. Creates `dir` if missing.
    pub fn open(
        dir: &Path,
        home: LatLonDeg,
        spacing_m: f64,
        wall_s: f64,
    ) -> io::Result<(Self, OpenReport)> {
        std::fs::create_dir_all(dir)?;
        let frame = LocalFrame::new(home);
        let path = map_path(dir);
        let mut report = OpenReport::default();
        let mut keyframes = Vec::new();
        if path.exists() {
            match Self::read(&path) {
                Ok((h, kfs, skipped)) if frame.horizontal_dist_m(&h.home, &home) <= SAME_HOME_M => {
                    keyframes = kfs;
                    report.loaded = keyframes.len();
                    report.skipped_lines = skipped;
                }
                Ok((h, _, _)) => {
                    report.archived_why = Some(format!(
                        "its home is {:.1} m from the autopilot's (more than {SAME_HOME_M} m)",
                        frame.horizontal_dist_m(&h.home, &home)
                    ));
                    report.archived = Some(archive(dir, wall_s)?);
                }
                Err(e) => {
                    report.archived_why = Some(format!("unreadable: {e}"));
                    report.archived = Some(archive(dir, wall_s)?);
                }
            }
        }
        let fresh = keyframes.is_empty() && report.loaded == 0;
        let mut file = OpenOptions::new()
            .create(true)
            .read(true)
            .append(true)
            .open(&path)?;
        if fresh && file.metadata()?.len() == 0 {
            let header = Header {
                homeward_map: 1,
                home,
                created_wall_s: wall_s,
            };
            writeln!(file, "{}", serde_json::to_string(&header)?)?;
            file.sync_data()?;
            sync_dir(dir);
        } else {
            // A crash may have cut the last line: start on a fresh one.
            let len = file.metadata()?.len();
            if len > 0 {
                let mut last = [0u8; 1];
                file.seek(SeekFrom::Start(len - 1))?;
                file.read_exact(&mut last)?;
                if last[0] != b'\n' {
                    file.write_all(b"\n")?;
                    file.sync_data()?;
                }
            }
        }
        let loaded = keyframes.len();
        let writer = AppendWriter::spawn(
            "map.jsonl",
            Sink::File {
                file,
                durable: true,
            },
            WRITER_QUEUE,
        )?;
        Ok((
            Self {
                frame,
                spacing_m,
                keyframes,
                max_keyframes: 0,
                culled: 0,
                numbered: loaded,
                dir: dir.to_path_buf(),
                writer,
                unsaved: VecDeque::new(),
                queued: 0,
            },
            report,
        ))
    }

    /// Reads a map file: header, keyframes, lines skipped. Each keyframe line ends in a tab
    /// and the CRC-32 of the JSON before it (8 hex digits; lines of maps written before the
    /// checksum have none and are taken as they are), and its home-frame position is
    /// recomputed from the stored WGS84 one: a line whose checksum fails, or whose stored
    /// `enu` disagrees with its position by more than [`ENU_TOLERANCE_M`], is skipped.
    fn read(path: &Path) -> io::Result<(Header, Vec<Keyframe>, usize)> {
        let mut lines = BufReader::new(File::open(path)?).lines();
        let header: Header = match lines.next() {
            Some(Ok(l)) => serde_json::from_str(&l)
                .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("header: {e}")))?,
            _ => return Err(io::Error::new(io::ErrorKind::InvalidData, "no header")),
        };
        let frame = LocalFrame::new(header.home);
        let mut kfs = Vec::new();
        let mut skipped = 0;
        for line in lines {
            match line.ok().and_then(|l| parse_line(&l, &frame)) {
                Some(k) => kfs.push(k),
                None => skipped += 1,
            }
        }
        Ok((header, kfs, skipped))
    }

    /// Starts the map of a new flight: archives the current one (if it has keyframes).
    pub fn new_flight(&mut self, home: LatLonDeg, wall_s: f64) -> io::Result<OpenReport> {
        let had = !self.keyframes.is_empty();
        let moved = self.frame.horizontal_dist_m(&self.frame.origin(), &home) > SAME_HOME_M;
        if !had && !moved {
            return Ok(OpenReport::default());
        }
        let dir = self.dir.clone();
        // Lines still queued land in the archived file (the writer holds its handle).
        self.pump();
        let archived = archive(&dir, wall_s)?;
        let (mut fresh, mut report) = Self::open(&dir, home, self.spacing_m, wall_s)?;
        fresh.max_keyframes = self.max_keyframes;
        *self = fresh;
        report.archived = Some(archived);
        report.archived_why = Some(if moved {
            "home moved".into()
        } else {
            "a new flight".into()
        });
        Ok(report)
    }

    /// Offers a pose: it becomes a keyframe if it is at least the spacing (horizontally) from
    /// the last one. Returns the keyframe made. It is in memory at once and written (and
    /// synced) by the writer thread; [`Self::disk`] tells how that goes.
    pub fn offer(
        &mut self,
        position: LatLonDeg,
        attitude_rad: [f64; 3],
        wall_s: f64,
    ) -> io::Result<Option<Keyframe>> {
        if !position.is_valid() {
            return Ok(None);
        }
        let enu = self.frame.to_enu(&position);
        if let Some(last) = self.keyframes.last()
            && last.enu.horizontal().dist(enu.horizontal()) < self.spacing_m - 1e-3
        {
            return Ok(None);
        }
        let k = Keyframe {
            wall_s,
            position,
            enu,
            roll_rad: attitude_rad[0],
            pitch_rad: attitude_rad[1],
            yaw_rad: attitude_rad[2],
        };
        let line = keyframe_line(&k)?;
        self.keyframes.push(k);
        self.numbered += 1;
        self.unsaved.push_back(line);
        self.pump();
        self.cull_if_full();
        Ok(Some(k))
    }

    /// Holds at most `n` keyframes in memory (0 = no limit), culling at once if there are
    /// more (a map loaded from disk).
    pub fn set_max_keyframes(&mut self, n: usize) {
        self.max_keyframes = n;
        self.cull_if_full();
    }

    fn cull_if_full(&mut self) {
        let max = self.max_keyframes;
        if max > 0 && self.keyframes.len() > max {
            let before = self.keyframes.len();
            cull(&mut self.keyframes, max - max / 10, self.spacing_m);
            self.culled += before - self.keyframes.len();
        }
    }

    /// Keyframes culled from memory so far.
    pub fn culled(&self) -> usize {
        self.culled
    }

    /// The number of the newest keyframe (1 = the first loaded or made; unique whatever
    /// the culling, as the flight record numbers them).
    pub fn numbered(&self) -> usize {
        self.numbered
    }

    /// Hands waiting lines to the writer, in order, as far as its queue takes them.
    pub fn pump(&mut self) {
        while let Some(line) = self.unsaved.pop_front() {
            match self.writer.push(line) {
                Push::Queued => self.queued += 1,
                Push::Full(l) | Push::Closed(l) => {
                    self.unsaved.push_front(l);
                    break;
                }
            }
        }
    }

    /// How the file is doing.
    pub fn disk(&self) -> DiskState {
        let writer = self.writer.status();
        DiskState {
            pending: self.queued.saturating_sub(writer.written),
            unsaved: self.unsaved.len(),
            writer,
        }
    }

    /// Waits up to `limit` until every keyframe is on the disk (tests, shutdown).
    pub fn flush(&mut self, limit: Duration) -> bool {
        let until = Instant::now() + limit;
        loop {
            self.pump();
            let d = self.disk();
            if d.unsaved == 0 && d.pending == 0 {
                return true;
            }
            if Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// The keyframes, in flight order.
    pub fn keyframes(&self) -> &[Keyframe] {
        &self.keyframes
    }

    /// The home frame.
    pub fn frame(&self) -> &LocalFrame {
        &self.frame
    }

    /// Whether [`Self::planner_points`] has a path (without building it).
    pub fn has_way_home(&self) -> bool {
        self.keyframes
            .first()
            .is_some_and(|k| k.enu.horizontal().norm() <= (2.0 * self.spacing_m).max(10.0))
    }

    /// The mapped path for the planner: home first, then the keyframes (horizontal, repeated
    /// points dropped). `None` if the map cannot be trusted as a way home: no keyframe, or the
    /// first keyframe farther than `max(2 x spacing, 10 m)` from home (the daemon started
    /// mid-flight without the earlier map, so the piece from home is not mapped).
    pub fn planner_points(&self) -> Option<Vec<EnuM>> {
        if !self.has_way_home() {
            return None;
        }
        let mut pts = vec![EnuM::new(0.0, 0.0)];
        for k in &self.keyframes {
            let p = k.enu.horizontal();
            if pts.last().is_none_or(|q| q.dist(p) > 1e-3) {
                pts.push(p);
            }
        }
        Some(pts)
    }

    /// Why [`Self::planner_points`] is `None`, for the operator.
    pub fn unusable_reason(&self) -> Option<String> {
        match self.keyframes.first() {
            None => Some("map empty (no keyframe with good GPS yet)".into()),
            Some(k) if self.planner_points().is_none() => Some(format!(
                "map starts {:.0} m from home (started mid-flight without the earlier map)",
                k.enu.horizontal().norm()
            )),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const HOME: LatLonDeg = LatLonDeg {
        lat_deg: 47.397742,
        lon_deg: 8.545594,
        alt_m: 488.0,
    };

    fn north_of_home(m: f64) -> LatLonDeg {
        LocalFrame::new(HOME).to_geodetic(&Enu3M {
            east_m: 0.0,
            north_m: m,
            up_m: 30.0,
        })
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("homeward-map-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn kf(east_m: f64, north_m: f64) -> Keyframe {
        let enu = Enu3M {
            east_m,
            north_m,
            up_m: 30.0,
        };
        Keyframe {
            wall_s: 0.0,
            position: LocalFrame::new(HOME).to_geodetic(&enu),
            enu,
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rad: 0.0,
        }
    }

    /// A lawnmower from home: `legs` legs of `leg_m` north/south, 20 m apart, a keyframe
    /// every 5 m; returns the keyframes and the corners.
    fn lawnmower(legs: usize, leg_m: f64) -> (Vec<Keyframe>, Vec<EnuM>) {
        let (mut kfs, mut corners) = (Vec::new(), vec![EnuM::new(0.0, 0.0)]);
        let steps = (leg_m / 5.0) as usize;
        for leg in 0..legs {
            let e = 20.0 * leg as f64;
            for j in 0..=steps {
                let n = 5.0 * j as f64;
                kfs.push(kf(e, if leg % 2 == 0 { n } else { leg_m - n }));
            }
            corners.push(kfs[kfs.len() - 1].enu.horizontal());
        }
        (kfs, corners)
    }

    fn dist_to_path_m(q: EnuM, path: &[Keyframe]) -> f64 {
        path.windows(2)
            .map(|w| dist_to_segment_m(q, w[0].enu.horizontal(), w[1].enu.horizontal()))
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn culling_keeps_home_the_recent_ground_and_the_shape() {
        // 30 legs of 500 m: 3030 keyframes, culled to 900.
        let (all, corners) = lawnmower(30, 500.0);
        let mut kfs = all.clone();
        cull(&mut kfs, 900, 5.0);
        assert!(kfs.len() <= 900 && kfs.len() > 30, "{}", kfs.len());
        assert_eq!(kfs[0], all[0], "the keyframe at home stays");
        assert_eq!(
            kfs[kfs.len() - 90..],
            all[all.len() - 90..],
            "the newest tenth stays"
        );
        // Straight runs were thinned, not the shape: every corner is still a keyframe and
        // every keyframe removed lies on the culled path (within the 0.5 m tolerance).
        for c in &corners[1..] {
            assert!(
                kfs.iter().any(|k| k.enu.horizontal().dist(*c) < 1e-9),
                "{c:?} lost"
            );
        }
        for k in &all {
            assert!(dist_to_path_m(k.enu.horizontal(), &kfs) <= 0.5, "{k:?}");
        }
    }

    #[test]
    fn a_path_that_cannot_be_simplified_is_thinned_evenly_and_keeps_its_ends() {
        // A zigzag of 10 m teeth every 5 m: no keyframe lies within 10 m of its neighbours'
        // line, so simplifying removes nothing; the older part is thinned instead.
        let all: Vec<_> = (0..2000)
            .map(|i| kf(if i % 2 == 0 { 0.0 } else { 10.0 }, 5.0 * f64::from(i)))
            .collect();
        let mut kfs = all.clone();
        cull(&mut kfs, 450, 5.0);
        assert!(kfs.len() <= 450 && kfs.len() >= 200, "{}", kfs.len());
        assert_eq!(kfs[0], all[0]);
        assert_eq!(kfs[kfs.len() - 45..], all[all.len() - 45..]);
        // Still in flight order.
        assert!(kfs.windows(2).all(|w| w[0].enu.north_m < w[1].enu.north_m));
        // A map within the limit is left alone.
        let mut small = all[..100].to_vec();
        cull(&mut small, 450, 5.0);
        assert_eq!(small, all[..100]);
    }

    #[test]
    fn a_map_over_the_limit_is_culled_as_it_grows_and_when_loaded() {
        let dir = tmp("cull");
        let (mut m, _) = KeyframeMap::open(&dir, HOME, 5.0, 100.0).unwrap();
        m.set_max_keyframes(100);
        for i in 0..=1000 {
            m.offer(north_of_home(5.0 * f64::from(i)), [0.0; 3], 100.0)
                .unwrap();
            assert!(m.keyframes().len() <= 100);
        }
        // A straight line: culled down to its ends and the recent ground.
        assert_eq!(m.numbered(), 1001);
        assert_eq!(m.culled() + m.keyframes().len(), 1001);
        assert!(m.keyframes()[0].enu.north_m.abs() < 0.01);
        assert!((m.keyframes().last().unwrap().enu.north_m - 5000.0).abs() < 0.01);
        assert!(m.has_way_home());
        assert!(m.flush(Duration::from_secs(10)));
        drop(m);
        // The file kept every keyframe; loading it under the limit culls again.
        let (mut m2, r) = KeyframeMap::open(&dir, HOME, 5.0, 200.0).unwrap();
        assert_eq!(r.loaded, 1001);
        m2.set_max_keyframes(100);
        assert!(m2.keyframes().len() <= 100);
        assert_eq!(m2.culled(), 1001 - m2.keyframes().len());
        m2.offer(north_of_home(5010.0), [0.0; 3], 200.0).unwrap();
        assert_eq!(m2.numbered(), 1002, "numbers go on from the loaded ones");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn spacing_and_reload_after_a_restart() {
        let dir = tmp("reload");
        let (mut m, r) = KeyframeMap::open(&dir, HOME, 5.0, 100.0).unwrap();
        assert_eq!(r, OpenReport::default());
        for i in 0..=40 {
            m.offer(north_of_home(f64::from(i)), [0.0; 3], 100.0 + f64::from(i))
                .unwrap();
        }
        // 0, 5, 10, ..., 40 m.
        assert_eq!(m.keyframes().len(), 9);
        let pts = m.planner_points().unwrap();
        assert_eq!(
            pts.len(),
            9,
            "home and the first keyframe coincide: {pts:?}"
        );
        assert!(m.flush(Duration::from_secs(10)));
        drop(m);
        let (m2, r2) = KeyframeMap::open(&dir, HOME, 5.0, 200.0).unwrap();
        assert_eq!(r2.loaded, 9);
        assert_eq!(r2.skipped_lines, 0);
        assert!((m2.keyframes()[8].enu.north_m - 40.0).abs() < 0.01);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_line_cut_by_a_crash_is_skipped_and_appending_goes_on() {
        let dir = tmp("cut");
        let (mut m, _) = KeyframeMap::open(&dir, HOME, 5.0, 0.0).unwrap();
        for i in 0..3 {
            m.offer(north_of_home(10.0 * f64::from(i)), [0.0; 3], 0.0)
                .unwrap();
        }
        assert!(m.flush(Duration::from_secs(10)));
        drop(m);
        // Simulate a crash in the middle of writing a line.
        let mut f = OpenOptions::new()
            .append(true)
            .open(map_path(&dir))
            .unwrap();
        f.write_all(b"{\"wall_s\":1.0,\"posit").unwrap();
        drop(f);
        let (mut m, r) = KeyframeMap::open(&dir, HOME, 5.0, 0.0).unwrap();
        assert_eq!((r.loaded, r.skipped_lines), (3, 1));
        m.offer(north_of_home(30.0), [0.0; 3], 0.0).unwrap();
        assert!(m.flush(Duration::from_secs(10)));
        drop(m);
        let (m, r) = KeyframeMap::open(&dir, HOME, 5.0, 0.0).unwrap();
        assert_eq!((r.loaded, r.skipped_lines), (4, 1));
        assert!((m.keyframes()[3].enu.north_m - 30.0).abs() < 0.01);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn another_home_or_a_new_flight_archives_the_map() {
        let dir = tmp("archive");
        let (mut m, _) = KeyframeMap::open(&dir, HOME, 5.0, 1000.0).unwrap();
        m.offer(north_of_home(0.0), [0.0; 3], 0.0).unwrap();
        assert!(m.flush(Duration::from_secs(10)));
        drop(m);
        let elsewhere = north_of_home(50.0);
        let (m, r) = KeyframeMap::open(&dir, elsewhere, 5.0, 2000.0).unwrap();
        assert_eq!(r.loaded, 0);
        assert!(r.archived.as_ref().is_some_and(|p| p.exists()));
        assert!(m.keyframes().is_empty());
        let (mut m, _) = KeyframeMap::open(&dir, elsewhere, 5.0, 2000.0).unwrap();
        m.offer(elsewhere, [0.0; 3], 0.0).unwrap();
        let r = m.new_flight(elsewhere, 3000.0).unwrap();
        assert!(r.archived.is_some());
        assert!(m.keyframes().is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_full_disk_keeps_every_keyframe_in_memory_and_the_loop_never_waits() {
        // The writer of a map whose file is /dev/full: every write fails (ENOSPC).
        let Ok(full) = OpenOptions::new().append(true).open("/dev/full") else {
            return;
        };
        let dir = tmp("full");
        let (mut m, _) = KeyframeMap::open(&dir, HOME, 5.0, 0.0).unwrap();
        m.writer = AppendWriter::spawn(
            "full",
            Sink::File {
                file: full,
                durable: true,
            },
            4,
        )
        .unwrap();
        let t = Instant::now();
        for i in 0..2000 {
            m.offer(north_of_home(5.0 * f64::from(i)), [0.0; 3], 0.0)
                .unwrap();
        }
        // Before the writer thread, each offer wrote and synced inline, and a failed write
        // dropped the keyframe from memory too.
        assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());
        assert_eq!(m.keyframes().len(), 2000);
        assert!(m.planner_points().is_some());
        let until = Instant::now() + Duration::from_secs(5);
        while m.disk().writer.error.is_none() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10));
        }
        let d = m.disk();
        assert!(d.writer.error.is_some(), "{d:?}");
        assert!(d.unsaved >= 1990, "{d:?}");
        assert!(!m.flush(Duration::from_millis(50)));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_corrupt_or_moved_keyframe_line_is_skipped_not_trusted() {
        let dir = tmp("crc");
        let (mut m, _) = KeyframeMap::open(&dir, HOME, 5.0, 0.0).unwrap();
        for i in 0..4 {
            m.offer(north_of_home(10.0 * f64::from(i)), [0.0; 3], 0.0)
                .unwrap();
        }
        assert!(m.flush(Duration::from_secs(10)));
        drop(m);
        let path = map_path(&dir);
        let text = std::fs::read_to_string(&path).unwrap();
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        // Line 2: a digit of the position changed (the checksum catches it). Line 3: an old
        // map's line without checksum whose `enu` was moved 90 m (recomputed: refused).
        lines[2] = lines[2].replacen("\"lat_deg\":47.", "\"lat_deg\":48.", 1);
        let (json, _) = lines[3].rsplit_once('\t').unwrap();
        let mut v: serde_json::Value = serde_json::from_str(json).unwrap();
        v["enu"]["east_m"] = serde_json::json!(90.0);
        lines[3] = v.to_string();
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
        let (m, r) = KeyframeMap::open(&dir, HOME, 5.0, 0.0).unwrap();
        assert_eq!((r.loaded, r.skipped_lines), (2, 2), "{r:?}");
        assert!(m.keyframes().iter().all(|k| k.enu.east_m.abs() < 0.01));
        // A broken header archives the map and says why.
        lines[0] = "{\"homeward_map\":1,".into();
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
        drop(m);
        let (_, r) = KeyframeMap::open(&dir, HOME, 5.0, 0.0).unwrap();
        assert!(r.archived.is_some());
        assert!(
            r.archived_why
                .as_deref()
                .is_some_and(|w| w.contains("header")),
            "{r:?}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn archives_beyond_the_limit_are_deleted_oldest_first() {
        let dir = tmp("prune");
        std::fs::create_dir_all(&dir).unwrap();
        for i in 0..5 {
            std::fs::write(dir.join(format!("map-{}.jsonl", 1000 + i)), b"x").unwrap();
            std::fs::write(dir.join(format!("vision_map-{}.bin", 1000 + i)), b"x").unwrap();
            std::thread::sleep(Duration::from_millis(20));
        }
        std::fs::write(dir.join("map.jsonl"), b"live").unwrap();
        let deleted = prune_archives(&dir, 2).unwrap();
        assert_eq!(deleted.len(), 6, "{deleted:?}");
        let mut left: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(
            left,
            [
                "map-1003.jsonl",
                "map-1004.jsonl",
                "map.jsonl",
                "vision_map-1003.bin",
                "vision_map-1004.bin"
            ]
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_map_that_does_not_start_at_home_is_not_a_way_home() {
        let dir = tmp("midflight");
        let (mut m, _) = KeyframeMap::open(&dir, HOME, 5.0, 0.0).unwrap();
        assert!(m.unusable_reason().unwrap().contains("empty"));
        m.offer(north_of_home(200.0), [0.0; 3], 0.0).unwrap();
        assert!(m.planner_points().is_none());
        assert!(m.unusable_reason().unwrap().contains("200 m from home"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
