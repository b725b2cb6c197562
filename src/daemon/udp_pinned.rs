//! `udpin` with the peer pinned: the daemon listens on a UDP port and, once a message with the
//! autopilot's ids (and, with signing, a valid signature) arrives, talks to that sender only.
//! Datagrams from any other address are dropped before they are parsed (counted), and the
//! daemon's messages go to the pinned address, never to "whoever sent last" (the mavlink
//! crate's `udpin`, where a flood of 1-byte datagrams from elsewhere diverted about half the
//! setpoints). Before the autopilot is heard nothing is sent. A reconnect (after
//! `link.link_timeout_s` of silence) opens a fresh socket, which pins again: an autopilot or a
//! router that restarted on another port is found again.

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion, SigningConfig, SigningData};
use std::net::SocketAddr;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use tokio::net::UdpSocket;

/// The largest UDP payload.
pub const MAX_DATAGRAM: usize = 65_536;

/// A listening UDP socket pinned to the autopilot's address once it is heard.
pub struct PinnedUdp {
    socket: UdpSocket,
    target: (u8, u8),
    signing: Option<SigningData>,
    peer: Mutex<Option<SocketAddr>>,
    sequence: AtomicU8,
    /// Datagrams dropped because they came from another address than the pinned one.
    pub foreign: AtomicU64,
}

impl std::fmt::Debug for PinnedUdp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PinnedUdp")
            .field("peer", &self.peer())
            .finish()
    }
}

impl PinnedUdp {
    /// Binds `address` (`HOST:PORT`); pins to the first sender of a message from
    /// `target` = (system, component).
    pub async fn bind(
        address: &str,
        target: (u8, u8),
        signing: Option<SigningConfig>,
    ) -> std::io::Result<Self> {
        Ok(Self {
            socket: UdpSocket::bind(address).await?,
            target,
            signing: signing.map(SigningData::from_config),
            peer: Mutex::new(None),
            sequence: AtomicU8::new(0),
            foreign: AtomicU64::new(0),
        })
    }

    /// The pinned address, if the autopilot has been heard.
    pub fn peer(&self) -> Option<SocketAddr> {
        self.peer.lock().ok().and_then(|p| *p)
    }

    /// The local address (for tests).
    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// Waits for the next datagram from the pinned peer (or, before pinning, from anyone)
    /// and returns the messages in it that parse (and verify, with signing). An error is the
    /// socket's own. `buf` is the caller's, kept across calls ([`MAX_DATAGRAM`] bytes: a
    /// fresh zeroed 64 KiB per datagram cost more CPU than parsing it).
    pub async fn recv(&self, buf: &mut [u8]) -> std::io::Result<Vec<(MavHeader, MavMessage)>> {
        loop {
            let (n, from) = self.socket.recv_from(buf).await?;
            let pinned = self.peer();
            if pinned.is_some_and(|p| p != from) {
                self.foreign.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            let mut reader = MavlinkReader::new(&buf[..n]);
            let mut out = Vec::new();
            loop {
                match reader.read_any_message_signed::<MavMessage>(self.signing.as_ref()) {
                    Ok(m) => out.push(m),
                    Err(MessageReadError::Io(_)) => break, // the end of the datagram
                    Err(MessageReadError::Parse(_)) => {}  // an unknown message: the next one
                }
            }
            if pinned.is_none()
                && out.iter().any(|(h, _)| {
                    (h.system_id, h.component_id) == (u32::from(self.target.0), self.target.1)
                })
                && let Ok(mut p) = self.peer.lock()
            {
                *p = Some(from);
                tracing::info!(peer = %from, "udpin: autopilot heard, link pinned to it");
            }
            if pinned.is_none() && self.peer().is_none() {
                // Not the autopilot: nothing it says is for us before the autopilot is heard.
                continue;
            }
            if !out.is_empty() {
                return Ok(out);
            }
        }
    }

    /// Sends one message to the pinned peer (signed with a key); an error before the
    /// autopilot has been heard.
    pub async fn send(&self, header: &MavHeader, msg: &MavMessage) -> std::io::Result<usize> {
        let Some(peer) = self.peer() else {
            return Err(std::io::Error::new(
                std::io::ErrorKind::NotConnected,
                "the autopilot has not been heard yet",
            ));
        };
        let header = MavHeader {
            sequence: self.sequence.fetch_add(1, Ordering::Relaxed),
            ..*header
        };
        let mut buf = Vec::with_capacity(280);
        mavlink::write_versioned_msg_signed(
            &mut buf,
            MavlinkVersion::V2,
            header,
            msg,
            self.signing.as_ref(),
        )
        .map_err(|e| std::io::Error::other(e.to_string()))?;
        self.socket.send_to(&buf, peer).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{
        HEARTBEAT_DATA, MavAutopilot, MavModeFlag, MavState, MavType,
    };

    fn heartbeat_frame(system: u8, component: u8) -> Vec<u8> {
        let mut buf = Vec::new();
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        let h = MavHeader {
            system_id: u32::from(system),
            component_id: component,
            sequence: 0,
        };
        mavlink::write_versioned_msg(&mut buf, MavlinkVersion::V2, h, &msg).unwrap();
        buf
    }

    async fn received(s: &UdpSocket) -> usize {
        let mut buf = [0u8; 512];
        let mut n = 0;
        while let Ok(Ok(_)) =
            tokio::time::timeout(std::time::Duration::from_millis(200), s.recv_from(&mut buf)).await
        {
            n += 1;
        }
        n
    }

    #[tokio::test]
    async fn the_link_pins_to_the_autopilot_and_ignores_everyone_else() {
        let link = PinnedUdp::bind("127.0.0.1:0", (1, 1), None).await.unwrap();
        let at = link.local_addr().unwrap();
        let ours = MavHeader {
            system_id: 1,
            component_id: 191,
            sequence: 0,
        };
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
        let autopilot = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let stranger = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        // Nobody heard yet: nothing can be sent; a ground station's HEARTBEAT does not pin.
        assert!(link.send(&ours, &hb).await.is_err());
        stranger
            .send_to(&heartbeat_frame(255, 190), at)
            .await
            .unwrap();
        autopilot.send_to(&heartbeat_frame(1, 1), at).await.unwrap();
        let got = link.recv(&mut vec![0; MAX_DATAGRAM]).await.unwrap();
        assert_eq!(
            got[0].0.system_id, 1,
            "the stranger's message was passed on"
        );
        assert_eq!(link.peer(), Some(autopilot.local_addr().unwrap()));
        // A flood of 1-byte datagrams and a forged HEARTBEAT with the autopilot's ids from
        // elsewhere: dropped, and the daemon's messages still go to the autopilot only.
        for _ in 0..50 {
            stranger.send_to(&[0u8], at).await.unwrap();
        }
        stranger.send_to(&heartbeat_frame(1, 1), at).await.unwrap();
        autopilot.send_to(&heartbeat_frame(1, 1), at).await.unwrap();
        let got = link.recv(&mut vec![0; MAX_DATAGRAM]).await.unwrap();
        assert_eq!(got.len(), 1);
        for _ in 0..5 {
            link.send(&ours, &hb).await.unwrap();
        }
        assert_eq!(received(&autopilot).await, 5);
        assert_eq!(received(&stranger).await, 0);
        assert_eq!(link.foreign.load(Ordering::Relaxed), 51);
    }

    #[tokio::test]
    async fn with_signing_an_unsigned_message_with_the_autopilots_ids_does_not_pin() {
        let key = [7u8; 32];
        let link = PinnedUdp::bind(
            "127.0.0.1:0",
            (1, 1),
            Some(SigningConfig::new(key, 1, true, false)),
        )
        .await
        .unwrap();
        let at = link.local_addr().unwrap();
        let forger = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        forger.send_to(&heartbeat_frame(1, 1), at).await.unwrap();
        // The signed autopilot: a frame signed with the key.
        let autopilot = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let signing = SigningData::from_config(SigningConfig::new(key, 0, true, false));
        let mut buf = Vec::new();
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
        mavlink::write_versioned_msg_signed(&mut buf, MavlinkVersion::V2, h, &hb, Some(&signing))
            .unwrap();
        autopilot.send_to(&buf, at).await.unwrap();
        let got = link.recv(&mut vec![0; MAX_DATAGRAM]).await.unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(link.peer(), Some(autopilot.local_addr().unwrap()));
    }
}
