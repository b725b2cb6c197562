//! Disk and console output off the control loop.
//!
//! The daemon's single-threaded loop also streams the setpoints; a `write` + `fdatasync` per
//! keyframe, an event line to a slow journal, or a full disk must never stall it (PX4's
//! offboard-loss failsafe fires after a second without setpoints). Each output file gets an
//! [`AppendWriter`]: a thread of its own fed through a bounded queue.
//!
//! Policies:
//! * **Queue full**: [`AppendWriter::push`] hands the line back ([`Push::Full`]); the caller
//!   decides. The keyframe map keeps such lines in memory and offers them again (nothing is
//!   lost while the daemon lives); the event log drops them and counts them.
//! * **Write error** (disk full, I/O error): the line is retried every second until it goes
//!   through, in order, after cutting the file back to where the failed write started (a
//!   partial line would otherwise corrupt the line written after it). The error is in
//!   [`Status::error`] until a write succeeds, so the daemon says it once and again when it
//!   recovers. Lines behind it wait in the queue (and, when that is full, in the caller's
//!   memory).
//! * **Batching**: the lines queued behind one are written with it in one `write` (one
//!   `fdatasync` for a durable file); a non-durable file's writer then waits [`COALESCE`]
//!   before the next, so that a stream of small lines costs a few syscalls a second.

use std::fs::File;
use std::io::{self, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Where the lines go.
pub enum Sink {
    /// A file opened for appending; `durable`: `fdatasync` after every line.
    File {
        /// The file.
        file: File,
        /// Sync each line to the disk before the next.
        durable: bool,
    },
    /// Standard output (errors, e.g. a closed pipe, are counted and the line dropped: the
    /// same line is in the event log on disk).
    Stdout,
}

/// What a writer has done so far.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Status {
    /// Lines written.
    pub written: u64,
    /// Lines given up (stdout errors only; files retry).
    pub lost: u64,
    /// The current write error, if the last attempt failed.
    pub error: Option<String>,
}

/// The result of [`AppendWriter::push`].
#[derive(Debug, PartialEq, Eq)]
pub enum Push {
    /// Queued for writing.
    Queued,
    /// The queue is full: the line is handed back.
    Full(Vec<u8>),
    /// The writer thread is gone: the line is handed back.
    Closed(Vec<u8>),
}

struct Shared {
    status: Mutex<Status>,
    /// Set when the owner closes the writer: failing writes are not retried any more.
    closing: AtomicBool,
    done: AtomicBool,
}

/// Appends lines on a thread of its own (see the module documentation).
pub struct AppendWriter {
    name: String,
    tx: Option<SyncSender<Vec<u8>>>,
    shared: Arc<Shared>,
}

impl std::fmt::Debug for AppendWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AppendWriter")
            .field("name", &self.name)
            .finish()
    }
}

/// How long a failed write waits before it is tried again.
const RETRY_EVERY: Duration = Duration::from_secs(1);

fn write_line(sink: &mut Sink, line: &[u8]) -> io::Result<()> {
    match sink {
        Sink::File { file, durable } => {
            let start = file.metadata()?.len();
            let r = file.write_all(line).and_then(
                |()| {
                    if *durable { file.sync_data() } else { Ok(()) }
                },
            );
            if r.is_err() {
                // Cut a partial line so that the retry does not leave a corrupt one.
                let _ = file.set_len(start);
            }
            r
        }
        Sink::Stdout => {
            let mut out = io::stdout().lock();
            out.write_all(line).and_then(|()| out.flush())
        }
    }
}

/// A writer to a non-durable file waits this long after each write, so that the lines
/// queued meanwhile go out in one `write` (the flight record's telemetry comes at hundreds of
/// lines a second: one wake-up and one syscall each cost more CPU than the vision). A crash
/// loses what is queued either way; this adds at most this much to it.
const COALESCE: Duration = Duration::from_millis(100);

/// The most bytes joined into one write.
const BATCH_MAX_BYTES: usize = 1 << 20;

fn run(mut sink: Sink, rx: Receiver<Vec<u8>>, shared: Arc<Shared>) {
    let set = |f: &dyn Fn(&mut Status)| {
        if let Ok(mut s) = shared.status.lock() {
            f(&mut s);
        }
    };
    let coalesce = matches!(sink, Sink::File { durable: false, .. });
    while let Ok(first) = rx.recv() {
        // Everything queued behind the first line goes out with it, in order.
        let mut batch = first;
        let mut lines = 1u64;
        while batch.len() < BATCH_MAX_BYTES {
            match rx.try_recv() {
                Ok(line) => {
                    batch.extend_from_slice(&line);
                    lines += 1;
                }
                Err(_) => break,
            }
        }
        loop {
            match write_line(&mut sink, &batch) {
                Ok(()) => {
                    set(&|s| {
                        s.written += lines;
                        s.error = None;
                    });
                    break;
                }
                Err(e) => {
                    let text = e.to_string();
                    let give_up =
                        matches!(sink, Sink::Stdout) || shared.closing.load(Ordering::Relaxed);
                    set(&|s| {
                        s.error = Some(text.clone());
                        if give_up {
                            s.lost += lines;
                        }
                    });
                    if give_up {
                        break;
                    }
                    std::thread::sleep(RETRY_EVERY);
                }
            }
        }
        if coalesce && !shared.closing.load(Ordering::Relaxed) {
            std::thread::sleep(COALESCE);
        }
    }
    shared.done.store(true, Ordering::Release);
}

impl AppendWriter {
    /// Starts a writer with room for `capacity` queued lines.
    pub fn spawn(name: &str, sink: Sink, capacity: usize) -> io::Result<Self> {
        let (tx, rx) = sync_channel(capacity);
        let shared = Arc::new(Shared {
            status: Mutex::new(Status::default()),
            closing: AtomicBool::new(false),
            done: AtomicBool::new(false),
        });
        let theirs = shared.clone();
        std::thread::Builder::new()
            .name(format!("writer {name}"))
            .spawn(move || run(sink, rx, theirs))?;
        Ok(Self {
            name: name.to_string(),
            tx: Some(tx),
            shared,
        })
    }

    /// Queues a line (which should end in a newline); never blocks.
    pub fn push(&self, line: Vec<u8>) -> Push {
        let Some(tx) = &self.tx else {
            return Push::Closed(line);
        };
        match tx.try_send(line) {
            Ok(()) => Push::Queued,
            Err(TrySendError::Full(l)) => Push::Full(l),
            Err(TrySendError::Disconnected(l)) => Push::Closed(l),
        }
    }

    /// What the writer has done so far.
    pub fn status(&self) -> Status {
        self.shared
            .status
            .lock()
            .map(|s| s.clone())
            .unwrap_or_default()
    }

    /// Stops taking lines and waits up to `limit` for the queued ones to be written (a
    /// failing write is tried once more, not retried). Returns whether all were written.
    pub fn close(&mut self, limit: Duration) -> bool {
        self.tx = None;
        self.shared.closing.store(true, Ordering::Relaxed);
        let until = Instant::now() + limit;
        while !self.shared.done.load(Ordering::Acquire) {
            if Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        true
    }
}

impl Drop for AppendWriter {
    fn drop(&mut self) {
        // The thread writes what is queued, then ends (detached).
        self.tx = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("homeward-writer-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d.join("out.jsonl")
    }

    fn open(p: &std::path::Path) -> File {
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(p)
            .unwrap()
    }

    #[test]
    fn lines_arrive_in_order_and_close_waits_for_them() {
        let p = tmp("order");
        let file = open(&p);
        let mut w = AppendWriter::spawn(
            "t",
            Sink::File {
                file,
                durable: true,
            },
            1000,
        )
        .unwrap();
        for i in 0..200 {
            assert_eq!(w.push(format!("{i}\n").into_bytes()), Push::Queued);
        }
        assert!(w.close(Duration::from_secs(10)));
        let text = std::fs::read_to_string(&p).unwrap();
        let got: Vec<u32> = text.lines().map(|l| l.parse().unwrap()).collect();
        assert_eq!(got, (0..200).collect::<Vec<_>>());
        assert_eq!(w.status().written, 200);
        assert!(matches!(w.push(b"x\n".to_vec()), Push::Closed(_)));
    }

    #[test]
    fn a_full_queue_hands_the_line_back_instead_of_blocking() {
        // /dev/full fails every write with ENOSPC: the first line is retried forever, the
        // queue fills, and push still returns at once.
        let Ok(file) = std::fs::OpenOptions::new().append(true).open("/dev/full") else {
            return; // not on this system
        };
        let w = AppendWriter::spawn(
            "full",
            Sink::File {
                file,
                durable: false,
            },
            4,
        )
        .unwrap();
        let t = Instant::now();
        let mut full = 0;
        for i in 0..100 {
            if let Push::Full(l) = w.push(format!("{i}\n").into_bytes()) {
                assert_eq!(l, format!("{i}\n").into_bytes());
                full += 1;
            }
        }
        assert!(
            t.elapsed() < Duration::from_millis(500),
            "{:?}",
            t.elapsed()
        );
        assert!(full >= 90, "{full}");
        let until = Instant::now() + Duration::from_secs(5);
        while w.status().error.is_none() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(w.status().error.is_some(), "{:?}", w.status());
        assert_eq!(w.status().written, 0);
    }
}
