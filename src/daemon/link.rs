//! The MAVLink connection: opened from a connection string, read by one task that hands
//! messages over a channel (so the daemon's `select!` never cancels a half-read frame), and
//! reopened on demand after a link loss.
//!
//! Read errors are sorted as in dora-rs: a corrupt frame is transient (counted, logged at a
//! limited rate, reading goes on); an end of stream or a dead device ends the reader, and the
//! daemon reconnects.

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{AsyncConnection, AsyncMavConnection, MavHeader, MavlinkVersion};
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

/// An open connection and its reader task.
pub struct Link {
    address: String,
    conn: Arc<AsyncConnection<MavMessage>>,
    reader: JoinHandle<()>,
    rx: mpsc::Receiver<Incoming>,
    header: MavHeader,
    /// Corrupt frames seen (transient read errors).
    pub corrupt_frames: u64,
}

fn spawn_reader(
    conn: Arc<AsyncConnection<MavMessage>>,
    tx: mpsc::Sender<Incoming>,
) -> JoinHandle<()> {
    tokio::spawn(async move {
        let mut corrupt: u64 = 0;
        loop {
            match conn.recv().await {
                Ok((h, m)) => {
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

impl Link {
    /// Opens `address` (`udpin:`, `udpout:`, `tcpout:`, `serial:DEV:BAUD`) and starts reading.
    pub async fn connect(address: &str, header: MavHeader) -> std::io::Result<Self> {
        let mut conn = mavlink::connect_async::<MavMessage>(address).await?;
        conn.set_protocol_version(MavlinkVersion::V2);
        let conn = Arc::new(conn);
        let (tx, rx) = mpsc::channel(1024);
        let reader = spawn_reader(conn.clone(), tx);
        Ok(Self {
            address: address.to_string(),
            conn,
            reader,
            rx,
            header,
            corrupt_frames: 0,
        })
    }

    /// Closes and reopens the connection (after a link loss).
    pub async fn reconnect(&mut self) -> std::io::Result<()> {
        self.reader.abort();
        let _ = (&mut self.reader).await;
        let fresh = Self::connect(&self.address, self.header).await?;
        *self = fresh;
        Ok(())
    }

    /// The next incoming item (cancel-safe). `None` if the reader has stopped.
    pub async fn recv(&mut self) -> Option<Incoming> {
        self.rx.recv().await
    }

    /// Sends a message; failures (no peer yet on `udpin`, a full buffer) are logged, not
    /// fatal: the daemon keeps going and the link-loss logic decides about reconnecting.
    pub async fn send(&self, msg: &MavMessage) -> bool {
        match self.conn.send(&self.header, msg).await {
            Ok(_) => true,
            Err(e) => {
                tracing::debug!(error = %e, "send failed");
                false
            }
        }
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.reader.abort();
    }
}
