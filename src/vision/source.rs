//! Camera sources behind one trait: an image-sequence directory (replay, the renderer's
//! offline output), the SITL TCP frame stream (protocol v1) and OpenCV `VideoCapture`
//! (V4L2 device, video file, GStreamer pipeline or URL).
//!
//! Sources block (they run on the vision thread, never on the async runtime).

use super::VisionError;
use super::protocol::{PixelFormat, StreamDecoder};
use opencv::core::Mat;
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc, videoio};
use std::io::Read;
use std::net::{TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// One camera frame.
#[derive(Debug)]
pub struct Frame {
    /// Sequence number from the source (a gap = dropped frames).
    pub seq: u64,
    /// Exposure mid-time, microseconds, on the autopilot boot clock (`time_boot_ms` x 1000)
    /// for the SITL stream and replays; see [`VideoCaptureSource`] for live devices.
    pub t_us: u64,
    /// 8-bit grey image (colour sources are converted).
    pub image: Mat,
}

/// The clock a source stamps its frames on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameClock {
    /// The autopilot's boot clock (`time_boot_ms` x 1000): the SITL stream, replays.
    Autopilot,
    /// The host's monotonic clock as microseconds since the daemon's epoch (live devices):
    /// the consumer maps it onto the autopilot clock with the offset it learns from the
    /// telemetry.
    Host,
}

/// Anything that yields frames.
pub trait FrameSource: Send {
    /// For reports.
    fn describe(&self) -> String;
    /// The next frame; `Ok(None)` at the end of the stream (file finished, server closed).
    fn next_frame(&mut self) -> Result<Option<Frame>, VisionError>;
    /// The clock of [`Frame::t_us`].
    fn clock(&self) -> FrameClock {
        FrameClock::Autopilot
    }
    /// Frames dropped so far because a newer one arrived before they were taken (see
    /// [`Newest`]); 0 for sources that deliver every frame.
    fn skipped(&self) -> u64 {
        0
    }
    /// A handle that makes a blocked [`Self::next_frame`] return at once (the daemon
    /// stops), for sources that can be interrupted ([`Newest`]).
    fn interrupter(&self) -> Option<Interrupter> {
        None
    }
}

/// Interrupts the wait of a [`Newest`] source from another thread: its `next_frame` then
/// returns the end of the stream, at once and from then on.
#[derive(Clone)]
pub struct Interrupter(std::sync::Arc<Shared>);

impl std::fmt::Debug for Interrupter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Interrupter")
    }
}

impl Interrupter {
    /// Ends the source's waits.
    pub fn interrupt(&self) {
        self.0
            .interrupted
            .store(true, std::sync::atomic::Ordering::Relaxed);
        // Taking the lock orders the flag before a waiter's check.
        drop(self.0.slot.lock());
        self.0.ready.notify_all();
    }
}

/// What the grabber thread of [`Newest`] left for the consumer.
#[derive(Default)]
struct Slot {
    frame: Option<Frame>,
    /// The source's end or error, after which the grabber stops.
    end: Option<Result<(), VisionError>>,
    skipped: u64,
}

struct Shared {
    slot: std::sync::Mutex<Slot>,
    ready: std::sync::Condvar,
    stop: std::sync::atomic::AtomicBool,
    /// Set by an [`Interrupter`]: the consumer's waits end.
    interrupted: std::sync::atomic::AtomicBool,
}

/// A live source read on a thread of its own, handing over only the **newest** frame: when
/// the pipeline is slower than the camera (a busy CPU), the backlog is dropped instead of
/// growing, so the estimate never falls behind real time (issue 10: on ArduCopter SITL the
/// vision thread handled 11 of 15 frames/s, its backlog grew, and the estimate went stale).
/// Replays (directories, files) are not wrapped: every frame of a replay counts.
pub struct Newest {
    what: String,
    clock: FrameClock,
    shared: std::sync::Arc<Shared>,
    wait: Duration,
    last_skipped: u64,
}

impl std::fmt::Debug for Newest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Newest").field("what", &self.what).finish()
    }
}

impl Newest {
    /// Starts reading `inner` on its own thread. `wait` bounds how long
    /// [`FrameSource::next_frame`] waits for a frame before it reports a timeout.
    pub fn spawn(mut inner: Box<dyn FrameSource>, wait: Duration) -> Result<Self, VisionError> {
        let what = inner.describe();
        let clock = inner.clock();
        let shared = std::sync::Arc::new(Shared {
            slot: std::sync::Mutex::new(Slot::default()),
            ready: std::sync::Condvar::new(),
            stop: std::sync::atomic::AtomicBool::new(false),
            interrupted: std::sync::atomic::AtomicBool::new(false),
        });
        let theirs = shared.clone();
        std::thread::Builder::new()
            .name("camera".into())
            .spawn(move || {
                use std::sync::atomic::Ordering;
                while !theirs.stop.load(Ordering::Relaxed) {
                    let r = inner.next_frame();
                    let Ok(mut slot) = theirs.slot.lock() else {
                        return;
                    };
                    let done = match r {
                        Ok(Some(f)) => {
                            if slot.frame.replace(f).is_some() {
                                slot.skipped += 1;
                            }
                            false
                        }
                        Ok(None) => {
                            slot.end = Some(Ok(()));
                            true
                        }
                        Err(e) => {
                            slot.end = Some(Err(e));
                            true
                        }
                    };
                    drop(slot);
                    theirs.ready.notify_one();
                    if done {
                        return;
                    }
                }
            })
            .map_err(|e| VisionError::Io {
                what: "spawn camera thread".into(),
                source: e,
            })?;
        Ok(Self {
            what,
            clock,
            shared,
            wait,
            last_skipped: 0,
        })
    }
}

impl Drop for Newest {
    fn drop(&mut self) {
        // The grabber ends after its current read (bounded by the source's own timeout).
        self.shared
            .stop
            .store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

impl FrameSource for Newest {
    fn describe(&self) -> String {
        format!("{} (newest frame)", self.what)
    }
    fn clock(&self) -> FrameClock {
        self.clock
    }
    fn skipped(&self) -> u64 {
        self.last_skipped
    }
    fn interrupter(&self) -> Option<Interrupter> {
        Some(Interrupter(self.shared.clone()))
    }
    fn next_frame(&mut self) -> Result<Option<Frame>, VisionError> {
        let poisoned = || VisionError::Frame {
            reason: format!("{}: camera thread failed", self.what),
        };
        let deadline = Instant::now() + self.wait;
        let mut slot = self.shared.slot.lock().map_err(|_| poisoned())?;
        loop {
            self.last_skipped = slot.skipped;
            if self
                .shared
                .interrupted
                .load(std::sync::atomic::Ordering::Relaxed)
            {
                return Ok(None);
            }
            if let Some(f) = slot.frame.take() {
                return Ok(Some(f));
            }
            if let Some(end) = slot.end.take() {
                // Said once; later calls see the end again as "ended".
                slot.end = Some(Ok(()));
                return end.map(|()| None);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(VisionError::Timeout {
                    what: format!("frame from {}", self.what),
                    after: self.wait,
                });
            }
            slot = self
                .shared
                .ready
                .wait_timeout(slot, left)
                .map_err(|_| poisoned())?
                .0;
        }
    }
}

/// How long a live source may stay silent before a read reports a timeout.
const LIVE_FRAME_WAIT: Duration = Duration::from_secs(5);

/// Where the daemon's frames come from (`vision.frames` in the configuration).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameAddress {
    /// `sitl:HOST:PORT`: the SITL renderer's TCP stream.
    Sitl(String),
    /// `dir:PATH`: an image directory (replay; ends when the directory is played).
    Dir(PathBuf),
    /// `device:N`, `gst:PIPELINE`, `file:PATH`: OpenCV `VideoCapture`.
    Capture(CaptureTarget),
}

impl FrameAddress {
    /// Parses an address; the error says which forms exist.
    pub fn parse(s: &str) -> Result<Self, VisionError> {
        let bad = |why: &str| VisionError::Frame {
            reason: format!("frame address {s:?}: {why}"),
        };
        if let Some(a) = s.strip_prefix("sitl:") {
            return match a.rsplit_once(':') {
                Some((host, port)) if !host.is_empty() && port.parse::<u16>().is_ok() => {
                    Ok(Self::Sitl(a.to_string()))
                }
                _ => Err(bad("sitl: needs HOST:PORT, e.g. sitl:127.0.0.1:5610")),
            };
        }
        if let Some(d) = s.strip_prefix("dir:") {
            if d.is_empty() {
                return Err(bad("dir: needs a directory"));
            }
            return Ok(Self::Dir(PathBuf::from(d)));
        }
        if ["device:", "gst:", "file:"]
            .iter()
            .any(|p| s.starts_with(p))
        {
            return CaptureTarget::parse(s).map(Self::Capture);
        }
        Err(bad(
            "expected sitl:HOST:PORT, dir:PATH, device:N, gst:PIPELINE or file:PATH",
        ))
    }

    /// Whether a source that ended or failed is opened again (live sources); a replay
    /// (directory or file) ends for good.
    pub fn reopens(&self) -> bool {
        !matches!(self, Self::Dir(_) | Self::Capture(CaptureTarget::File(_)))
    }

    /// Opens the source. `epoch` is the daemon's start: live devices stamp frames with the
    /// host time since it ([`FrameClock::Host`]), less the camera's delivery `latency`.
    /// `size_px` (width, height) is asked of live devices (a camera that delivers another
    /// size is then refused frame by frame).
    pub fn open(
        &self,
        epoch: Instant,
        size_px: (u32, u32),
        latency: Duration,
    ) -> Result<Box<dyn FrameSource>, VisionError> {
        let src: Box<dyn FrameSource> = match self {
            Self::Sitl(a) => Box::new(SitlStreamSource::connect(a, Duration::from_secs(2))?),
            Self::Dir(d) => Box::new(ImageDirSource::open(d)?),
            Self::Capture(t) => Box::new(VideoCaptureSource::open(
                t.clone(),
                epoch,
                size_px,
                latency,
            )?),
        };
        if self.reopens() {
            // Live: the newest frame only, the backlog dropped.
            Ok(Box::new(Newest::spawn(src, LIVE_FRAME_WAIT)?))
        } else {
            Ok(src)
        }
    }
}

fn to_gray(img: Mat) -> Result<Mat, VisionError> {
    match img.channels() {
        1 => Ok(img),
        3 => {
            let mut g = Mat::default();
            imgproc::cvt_color_def(&img, &mut g, imgproc::COLOR_BGR2GRAY)?;
            Ok(g)
        }
        c => Err(VisionError::Frame {
            reason: format!("{c} channels (expected 1 or 3)"),
        }),
    }
}

/// Replays a directory written by `camera_renderer.py --out DIR`: `timestamps.csv`
/// (`seq,t_us,file`) and the images it names.
#[derive(Debug)]
pub struct ImageDirSource {
    dir: PathBuf,
    rows: Vec<(u64, u64, String)>,
    next: usize,
}

impl ImageDirSource {
    /// Reads `DIR/timestamps.csv`; the images are read lazily.
    pub fn open(dir: &Path) -> Result<Self, VisionError> {
        let csv = dir.join("timestamps.csv");
        let text = std::fs::read_to_string(&csv).map_err(|e| VisionError::Io {
            what: csv.display().to_string(),
            source: e,
        })?;
        let mut rows = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with("seq") || line.starts_with('#') {
                continue;
            }
            let bad = || VisionError::Frame {
                reason: format!(
                    "{}:{}: expected seq,t_us,file: {line:?}",
                    csv.display(),
                    i + 1
                ),
            };
            let mut it = line.splitn(3, ',');
            let seq = it
                .next()
                .and_then(|s| s.trim().parse().ok())
                .ok_or_else(bad)?;
            let t_us = it
                .next()
                .and_then(|s| s.trim().parse().ok())
                .ok_or_else(bad)?;
            let file = it
                .next()
                .map(|s| s.trim().to_string())
                .filter(|s| !s.is_empty());
            let file = file.ok_or_else(bad)?;
            if let Some(&(_, last, _)) = rows.last() {
                if t_us <= last {
                    return Err(VisionError::Frame {
                        reason: format!(
                            "{}:{}: t_us {t_us} not after the previous {last}",
                            csv.display(),
                            i + 1
                        ),
                    });
                }
            }
            rows.push((seq, t_us, file));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            rows,
            next: 0,
        })
    }

    /// Frames listed.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether the directory lists no frame.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
}

impl FrameSource for ImageDirSource {
    fn describe(&self) -> String {
        format!(
            "image directory {} ({} frames)",
            self.dir.display(),
            self.rows.len()
        )
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, VisionError> {
        let Some((seq, t_us, file)) = self.rows.get(self.next).cloned() else {
            return Ok(None);
        };
        self.next += 1;
        let path = self.dir.join(&file);
        let img = imgcodecs::imread(&path.to_string_lossy(), imgcodecs::IMREAD_GRAYSCALE)?;
        if img.empty() {
            return Err(VisionError::Frame {
                reason: format!("{}: unreadable image", path.display()),
            });
        }
        Ok(Some(Frame {
            seq,
            t_us,
            image: img,
        }))
    }
}

/// The SITL renderer's TCP stream (protocol v1), as a client.
#[derive(Debug)]
pub struct SitlStreamSource {
    addr: String,
    stream: TcpStream,
    decoder: StreamDecoder,
    /// Frames whose seq jumped (frames dropped by the renderer for a slow reader).
    pub dropped: u64,
    last_seq: Option<u32>,
    /// The socket's read buffer, kept between frames (a fresh zeroed one per frame was a
    /// tenth of the camera thread's time).
    read_buf: Vec<u8>,
}

/// Bytes read from the SITL stream at a time.
const STREAM_READ_BYTES: usize = 256 * 1024;

impl SitlStreamSource {
    /// Connects to `addr` (HOST:PORT), waiting at most `timeout` for the connection.
    pub fn connect(addr: &str, timeout: Duration) -> Result<Self, VisionError> {
        let io = |e| VisionError::Io {
            what: format!("connect {addr}"),
            source: e,
        };
        let sa = addr
            .to_socket_addrs()
            .map_err(io)?
            .next()
            .ok_or_else(|| VisionError::Frame {
                reason: format!("{addr}: no address"),
            })?;
        let stream = TcpStream::connect_timeout(&sa, timeout).map_err(io)?;
        stream.set_nodelay(true).ok();
        Ok(Self {
            addr: addr.to_string(),
            stream,
            decoder: StreamDecoder::new(),
            dropped: 0,
            last_seq: None,
            read_buf: vec![0; STREAM_READ_BYTES],
        })
    }

    /// Header errors seen so far (each made the decoder resynchronise).
    pub fn protocol_errors(&self) -> u64 {
        self.decoder.errors
    }

    /// Waits at most `timeout` for the next frame (`Ok(None)` if the server closed).
    pub fn next_frame_timeout(&mut self, timeout: Duration) -> Result<Option<Frame>, VisionError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(raw) = self.decoder.next_frame() {
                let h = raw.header;
                if let Some(last) = self.last_seq {
                    self.dropped += u64::from(h.seq.wrapping_sub(last).saturating_sub(1));
                }
                self.last_seq = Some(h.seq);
                // A view of the payload, then one copy: into the grey image itself, or
                // through the colour conversion.
                let flat = Mat::from_slice(&raw.pixels)?;
                let shaped = flat.reshape(h.format.channels() as i32, i32::from(h.height))?;
                let image = match h.format {
                    PixelFormat::Gray8 => shaped.try_clone()?,
                    PixelFormat::Bgr8 => {
                        let mut g = Mat::default();
                        imgproc::cvt_color_def(&shaped, &mut g, imgproc::COLOR_BGR2GRAY)?;
                        g
                    }
                };
                return Ok(Some(Frame {
                    seq: u64::from(h.seq),
                    t_us: h.timestamp_us,
                    image,
                }));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(VisionError::Timeout {
                    what: format!("frame from {}", self.addr),
                    after: timeout,
                });
            }
            self.stream
                .set_read_timeout(Some(left.max(Duration::from_millis(1))))
                .ok();
            match self.stream.read(&mut self.read_buf) {
                Ok(0) => return Ok(None),
                Ok(n) => self.decoder.push(&self.read_buf[..n]),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(VisionError::Io {
                        what: format!("read {}", self.addr),
                        source: e,
                    });
                }
            }
        }
    }
}

impl FrameSource for SitlStreamSource {
    fn describe(&self) -> String {
        format!("SITL camera stream {}", self.addr)
    }
    fn next_frame(&mut self) -> Result<Option<Frame>, VisionError> {
        self.next_frame_timeout(Duration::from_secs(5))
    }
}

/// What `VideoCaptureSource` opens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CaptureTarget {
    /// A V4L2 device index (`/dev/videoN`).
    Device(i32),
    /// A video file or URL (FFmpeg back-end).
    File(String),
    /// A GStreamer pipeline ending in `appsink`.
    Gstreamer(String),
}

impl CaptureTarget {
    /// Parses `device:N`, `gst:PIPELINE`, `file:PATH` or a bare path / URL.
    pub fn parse(s: &str) -> Result<Self, VisionError> {
        if let Some(n) = s.strip_prefix("device:") {
            return n.parse().map(Self::Device).map_err(|_| VisionError::Frame {
                reason: format!("capture target {s:?}: device:N needs an integer index"),
            });
        }
        if let Some(p) = s.strip_prefix("gst:") {
            return Ok(Self::Gstreamer(p.to_string()));
        }
        let f = s.strip_prefix("file:").unwrap_or(s);
        if f.is_empty() {
            return Err(VisionError::Frame {
                reason: "capture target is empty".into(),
            });
        }
        Ok(Self::File(f.to_string()))
    }
}

/// OpenCV `VideoCapture`. Timestamps: for files, the position in the stream
/// (`CAP_PROP_POS_MSEC`); for devices and pipelines, microseconds of the host's monotonic
/// clock since `epoch` when the frame was read, less the device's delivery latency
/// (`camera.latency_ms`: the exposure's middle, as well as it is known), on
/// [`FrameClock::Host`] (the consumer maps them onto the autopilot's clock).
pub struct VideoCaptureSource {
    target: CaptureTarget,
    cap: videoio::VideoCapture,
    epoch: Instant,
    latency: Duration,
    seq: u64,
}

impl std::fmt::Debug for VideoCaptureSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoCaptureSource")
            .field("target", &self.target)
            .field("seq", &self.seq)
            .finish()
    }
}

impl VideoCaptureSource {
    /// Opens the target (asking devices for `size_px`); fails if OpenCV cannot. Live frames
    /// are stamped `latency` before they were read.
    pub fn open(
        target: CaptureTarget,
        epoch: Instant,
        size_px: (u32, u32),
        latency: Duration,
    ) -> Result<Self, VisionError> {
        let mut cap = match &target {
            CaptureTarget::Device(i) => videoio::VideoCapture::new(*i, videoio::CAP_V4L2)?,
            CaptureTarget::File(p) => videoio::VideoCapture::from_file(p, videoio::CAP_ANY)?,
            CaptureTarget::Gstreamer(p) => {
                videoio::VideoCapture::from_file(p, videoio::CAP_GSTREAMER)?
            }
        };
        if !cap.is_opened()? {
            return Err(VisionError::Frame {
                reason: format!("VideoCapture could not open {target:?}"),
            });
        }
        if let CaptureTarget::Device(_) = target {
            // A request: a device that cannot is caught by the frame size check.
            cap.set(videoio::CAP_PROP_FRAME_WIDTH, f64::from(size_px.0))?;
            cap.set(videoio::CAP_PROP_FRAME_HEIGHT, f64::from(size_px.1))?;
        }
        Ok(Self {
            target,
            cap,
            epoch,
            latency,
            seq: 0,
        })
    }
}

// SAFETY-free: VideoCapture is used from one thread at a time (the vision thread); the
// opencv crate marks it Send.
impl FrameSource for VideoCaptureSource {
    fn describe(&self) -> String {
        format!("VideoCapture {:?}", self.target)
    }

    fn clock(&self) -> FrameClock {
        match self.target {
            CaptureTarget::File(_) => FrameClock::Autopilot,
            _ => FrameClock::Host,
        }
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, VisionError> {
        let mut img = Mat::default();
        if !self.cap.read(&mut img)? || img.empty() {
            return Ok(None);
        }
        let t_us = match self.target {
            CaptureTarget::File(_) => {
                let ms = self.cap.get(videoio::CAP_PROP_POS_MSEC)?;
                (ms.max(0.0) * 1000.0).round() as u64
            }
            _ => self
                .epoch
                .elapsed()
                .saturating_sub(self.latency)
                .as_micros() as u64,
        };
        let seq = self.seq;
        self.seq += 1;
        Ok(Some(Frame {
            seq,
            t_us,
            image: to_gray(img)?,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera at `period` per frame, `n` frames, then the end.
    struct Ticker {
        n: u64,
        seq: u64,
        period: Duration,
    }

    impl FrameSource for Ticker {
        fn describe(&self) -> String {
            "ticker".into()
        }
        fn next_frame(&mut self) -> Result<Option<Frame>, VisionError> {
            if self.seq == self.n {
                return Ok(None);
            }
            std::thread::sleep(self.period);
            self.seq += 1;
            Ok(Some(Frame {
                seq: self.seq,
                t_us: self.seq * 1000,
                image: Mat::default(),
            }))
        }
    }

    #[test]
    fn a_slow_consumer_gets_the_newest_frame_and_the_backlog_is_dropped() {
        let cam = Ticker {
            n: 40,
            seq: 0,
            period: Duration::from_millis(2),
        };
        let mut src = Newest::spawn(Box::new(cam), Duration::from_secs(5)).unwrap();
        let mut seen = Vec::new();
        while let Some(f) = src.next_frame().unwrap() {
            seen.push(f.seq);
            // A pipeline ten times slower than the camera.
            std::thread::sleep(Duration::from_millis(20));
        }
        assert!(seen.windows(2).all(|w| w[0] < w[1]), "{seen:?}");
        assert_eq!(
            seen.last(),
            Some(&40),
            "the newest frame is never lost: {seen:?}"
        );
        assert!(seen.len() < 15, "a backlog was delivered: {seen:?}");
        assert_eq!(src.skipped() + seen.len() as u64, 40);
        // The end is reported again, not turned into a hang.
        assert!(src.next_frame().unwrap().is_none());
    }

    #[test]
    fn a_silent_live_camera_times_out_instead_of_blocking() {
        let cam = Ticker {
            n: 2,
            seq: 0,
            period: Duration::from_secs(3),
        };
        let mut src = Newest::spawn(Box::new(cam), Duration::from_millis(50)).unwrap();
        let t = Instant::now();
        assert!(matches!(src.next_frame(), Err(VisionError::Timeout { .. })));
        assert!(t.elapsed() < Duration::from_secs(2));
    }

    #[test]
    fn an_interrupted_wait_ends_at_once() {
        // A camera that went silent, a 5 s frame wait: the daemon stopping must not sit in it.
        let cam = Ticker {
            n: 2,
            seq: 0,
            period: Duration::from_secs(3),
        };
        let mut src = Newest::spawn(Box::new(cam), Duration::from_secs(5)).unwrap();
        let i = src.interrupter().unwrap();
        let t = Instant::now();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(100));
            i.interrupt();
        });
        assert!(src.next_frame().unwrap().is_none());
        assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
        // From then on, the end.
        assert!(src.next_frame().unwrap().is_none());
    }

    #[test]
    fn capture_targets_parse() {
        assert_eq!(
            CaptureTarget::parse("device:0").unwrap(),
            CaptureTarget::Device(0)
        );
        assert!(CaptureTarget::parse("device:x").is_err());
        assert_eq!(
            CaptureTarget::parse("gst:videotestsrc ! appsink").unwrap(),
            CaptureTarget::Gstreamer("videotestsrc ! appsink".into())
        );
        assert_eq!(
            CaptureTarget::parse("/tmp/a.mp4").unwrap(),
            CaptureTarget::File("/tmp/a.mp4".into())
        );
        assert!(CaptureTarget::parse("").is_err());
    }

    #[test]
    fn frame_addresses_parse_and_name_the_problem() {
        assert_eq!(
            FrameAddress::parse("sitl:127.0.0.1:5610").unwrap(),
            FrameAddress::Sitl("127.0.0.1:5610".into())
        );
        assert_eq!(
            FrameAddress::parse("dir:/tmp/seq").unwrap(),
            FrameAddress::Dir("/tmp/seq".into())
        );
        assert_eq!(
            FrameAddress::parse("device:2").unwrap(),
            FrameAddress::Capture(CaptureTarget::Device(2))
        );
        assert!(FrameAddress::parse("device:2").unwrap().reopens());
        assert!(!FrameAddress::parse("dir:/x").unwrap().reopens());
        assert!(!FrameAddress::parse("file:/x.mp4").unwrap().reopens());
        for bad in [
            "sitl:5610",
            "sitl:host:port",
            "dir:",
            "/dev/video0",
            "",
            "udp:1:2",
        ] {
            let e = FrameAddress::parse(bad).unwrap_err().to_string();
            assert!(
                e.contains("frame address") || e.contains("capture"),
                "{bad}: {e}"
            );
        }
    }
}
