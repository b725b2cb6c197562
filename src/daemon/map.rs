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

use super::writer::{AppendWriter, Push, Sink, Status};
use crate::geo::{Enu3M, LatLonDeg, LocalFrame};
use crate::planner::EnuM;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::fs::{File, OpenOptions};
use std::io::{self, BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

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
        let (fresh, mut report) = Self::open(&dir, home, self.spacing_m, wall_s)?;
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
        self.unsaved.push_back(line);
        self.pump();
        Ok(Some(k))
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
