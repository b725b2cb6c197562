//! The MAVLink connection: opened from a connection string, read by one task that hands
//! messages over a channel (so the daemon's `select!` never cancels a half-read frame), and
//! reopened on demand after a link loss.
//!
//! Read errors are sorted as in dora-rs: a corrupt frame is transient (counted, logged at a
//! limited rate, reading goes on); an end of stream or a dead device ends the reader, and the
//! daemon reconnects.

use super::record::TlogTap;
use super::udp_pinned::PinnedUdp;
use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{AsyncConnection, AsyncMavConnection, MavHeader, MavlinkVersion, SigningConfig};
use std::sync::Arc;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

/// What the reader hands over.
#[derive(Debug)]
pub enum Incoming {
    /// A message and its header.
    Message(MavHeader, Box<MavMessage>),
    /// The reader stopped: the stream ended or the device failed (reason).
    Closed(String),
}

/// The transport: the mavlink crate's, for `udpin` our own with the peer pinned, or an
/// in-process channel pair (tests with simulated time: see [`Link::in_memory`]).
#[derive(Clone)]
enum Conn {
    Crate(Arc<AsyncConnection<MavMessage>>),
    Pinned(Arc<PinnedUdp>),
    Memory(mpsc::UnboundedSender<(MavHeader, MavMessage)>),
}

/// The autopilot's end of an in-memory link: what it sends reaches the daemon's reader as if
/// read from a wire, and every message the daemon sends arrives on `from_daemon`.
pub struct MemoryPeer {
    /// To the daemon (header as the autopilot would send it).
    pub to_daemon: mpsc::UnboundedSender<(MavHeader, MavMessage)>,
    /// From the daemon, in order.
    pub from_daemon: mpsc::UnboundedReceiver<(MavHeader, MavMessage)>,
}

/// An open connection and its reader task.
pub struct Link {
    address: String,
    /// The autopilot's (system, component): the peer a `udpin` link pins to.
    target: (u8, u8),
    /// `None` while closed (after a failure, until the next reconnect).
    conn: Option<Conn>,
    reader: JoinHandle<()>,
    rx: mpsc::Receiver<Incoming>,
    header: MavHeader,
    signing: Option<SigningConfig>,
    /// Corrupt frames seen (transient read errors).
    pub corrupt_frames: u64,
    /// The flight record's telemetry log: every frame read and sent.
    tap: TlogTap,
}

fn spawn_pinned_reader(
    conn: Arc<PinnedUdp>,
    tx: mpsc::Sender<Incoming>,
    tap: TlogTap,
) -> JoinHandle<()> {
    tokio::spawn(async move {
        let mut buf = vec![0u8; super::udp_pinned::MAX_DATAGRAM];
        loop {
            match conn.recv(&mut buf).await {
                Ok(messages) => {
                    for (h, m) in messages {
                        tap.received(h, &m);
                        if tx.send(Incoming::Message(h, Box::new(m))).await.is_err() {
                            return;
                        }
                    }
                }
                Err(e) => {
                    let _ = tx.send(Incoming::Closed(e.to_string())).await;
                    return;
                }
            }
        }
    })
}

fn spawn_reader(
    conn: Arc<AsyncConnection<MavMessage>>,
    tx: mpsc::Sender<Incoming>,
    tap: TlogTap,
) -> JoinHandle<()> {
    tokio::spawn(async move {
        let mut corrupt: u64 = 0;
        loop {
            match conn.recv().await {
                Ok((h, m)) => {
                    tap.received(h, &m);
                    if tx.send(Incoming::Message(h, Box::new(m))).await.is_err() {
                        return; // the daemon is gone
                    }
                }
                Err(MessageReadError::Io(e))
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::UnexpectedEof
                            | std::io::ErrorKind::ConnectionReset
                            | std::io::ErrorKind::ConnectionAborted
                            | std::io::ErrorKind::BrokenPipe
                            | std::io::ErrorKind::NotConnected
                    ) =>
                {
                    let _ = tx.send(Incoming::Closed(e.to_string())).await;
                    return;
                }
                Err(e) => {
                    corrupt += 1;
                    if corrupt.is_power_of_two() {
                        tracing::warn!(error = %e, count = corrupt, "corrupt or unreadable MAVLink frame");
                    }
                }
            }
        }
    })
}

type Opened = (Conn, JoinHandle<()>, mpsc::Receiver<Incoming>);

async fn open(
    address: &str,
    target: (u8, u8),
    signing: Option<&SigningConfig>,
    tap: TlogTap,
) -> std::io::Result<Opened> {
    if let Some(listen) = address.strip_prefix("udpin:") {
        let conn = Arc::new(PinnedUdp::bind(listen, target, signing.cloned()).await?);
        let (tx, rx) = mpsc::channel(1024);
        let reader = spawn_pinned_reader(conn.clone(), tx, tap);
        return Ok((Conn::Pinned(conn), reader, rx));
    }
    let mut conn = mavlink::connect_async::<MavMessage>(address).await?;
    conn.set_protocol_version(MavlinkVersion::V2);
    // Signed: every frame sent is signed; a frame received without a valid signature (or
    // unsigned, unless allowed) is dropped by the reader as if it had not arrived.
    conn.setup_signing(signing.cloned());
    let conn = Arc::new(conn);
    let (tx, rx) = mpsc::channel(1024);
    let reader = spawn_reader(conn.clone(), tx, tap);
    Ok((Conn::Crate(conn), reader, rx))
}

fn spawn_memory_reader(
    mut from_peer: mpsc::UnboundedReceiver<(MavHeader, MavMessage)>,
    tx: mpsc::Sender<Incoming>,
    tap: TlogTap,
) -> JoinHandle<()> {
    tokio::spawn(async move {
        while let Some((h, m)) = from_peer.recv().await {
            tap.received(h, &m);
            if tx.send(Incoming::Message(h, Box::new(m))).await.is_err() {
                return;
            }
        }
        let _ = tx.send(Incoming::Closed("peer gone".into())).await;
    })
}

impl Link {
    /// A link to an autopilot in the same process (a test's simulated vehicle), over
    /// channels: no socket, so that a paused tokio clock governs the whole exchange. It
    /// cannot be reopened once closed (a reconnect fails).
    pub fn in_memory(header: MavHeader, target: (u8, u8)) -> (Self, MemoryPeer) {
        let (to_daemon, from_peer) = mpsc::unbounded_channel();
        let (to_peer, from_daemon) = mpsc::unbounded_channel();
        let tap = TlogTap::default();
        let (tx, rx) = mpsc::channel(1024);
        let reader = spawn_memory_reader(from_peer, tx, tap.clone());
        let link = Self {
            address: "memory:".into(),
            target,
            conn: Some(Conn::Memory(to_peer)),
            reader,
            rx,
            header,
            signing: None,
            corrupt_frames: 0,
            tap,
        };
        (
            link,
            MemoryPeer {
                to_daemon,
                from_daemon,
            },
        )
    }

    /// Opens `address` (`udpin:`, `udpout:`, `tcpout:`, `serial:DEV:BAUD`) and starts reading;
    /// with `signing`, MAVLink 2 signed both ways.
    pub async fn connect(
        address: &str,
        header: MavHeader,
        target: (u8, u8),
        signing: Option<SigningConfig>,
    ) -> std::io::Result<Self> {
        let tap = TlogTap::default();
        let (conn, reader, rx) = open(address, target, signing.as_ref(), tap.clone()).await?;
        Ok(Self {
            address: address.to_string(),
            target,
            conn: Some(conn),
            reader,
            rx,
            header,
            signing,
            corrupt_frames: 0,
            tap,
        })
    }

    /// The telemetry log tap of this link (shared: attach a file to it to record).
    pub fn tap(&self) -> TlogTap {
        self.tap.clone()
    }

    /// Whether a connection is open (false after [`Self::close`] or a failed reconnect).
    pub fn is_open(&self) -> bool {
        self.conn.is_some()
    }

    /// Closes the connection: the reader stops, sends are dropped, `recv` waits until a
    /// [`Self::reconnect`].
    pub async fn close(&mut self) {
        let old = std::mem::replace(&mut self.reader, tokio::spawn(async {}));
        old.abort();
        let _ = old.await;
        // Our handle on the old connection goes too: a `udpin` socket must be closed before
        // its port can be bound again.
        self.conn = None;
    }

    /// Closes and reopens the connection (after a link loss). On failure the link stays
    /// closed; call again later.
    pub async fn reconnect(&mut self) -> std::io::Result<()> {
        if matches!(self.conn, Some(Conn::Memory(_))) {
            // An in-memory link does not reopen: the reader goes on (it ends with its peer).
            return Ok(());
        }
        self.close().await;
        let (conn, reader, rx) = open(
            &self.address,
            self.target,
            self.signing.as_ref(),
            self.tap.clone(),
        )
        .await?;
        self.conn = Some(conn);
        self.reader = reader; // the placeholder left by close() is finished
        self.rx = rx;
        Ok(())
    }

    /// The next incoming item (cancel-safe). `None` if the reader has stopped. Waits forever
    /// while the link is closed.
    pub async fn recv(&mut self) -> Option<Incoming> {
        if self.conn.is_none() {
            return std::future::pending().await;
        }
        self.rx.recv().await
    }

    /// Sends a message; failures (no peer yet on `udpin`, a full buffer, a closed link) are
    /// logged, not fatal: the daemon keeps going and the link-loss logic reconnects.
    pub async fn send(&self, msg: &MavMessage) -> bool {
        let Some(conn) = &self.conn else {
            return false;
        };
        let sent = match conn {
            Conn::Crate(c) => c.send(&self.header, msg).await.map_err(|e| e.to_string()),
            Conn::Pinned(c) => c.send(&self.header, msg).await.map_err(|e| e.to_string()),
            Conn::Memory(c) => c
                .send((self.header, msg.clone()))
                .map(|()| 0usize)
                .map_err(|e| e.to_string()),
        };
        match sent {
            Ok(_) => {
                self.tap.sent(self.header, msg);
                true
            }
            Err(e) => {
                tracing::debug!(error = %e, "send failed");
                false
            }
        }
    }

    /// Datagrams dropped on a pinned `udpin` link for coming from elsewhere.
    pub fn foreign_datagrams(&self) -> u64 {
        match &self.conn {
            Some(Conn::Pinned(c)) => c.foreign.load(std::sync::atomic::Ordering::Relaxed),
            _ => 0,
        }
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.reader.abort();
    }
}
