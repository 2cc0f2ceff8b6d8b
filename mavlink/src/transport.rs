//! The byte link: a `mavlink` 0.21 connection (MAVLink 2, common dialect)
//! over TCP, UDP or a serial port, with a bounded receive wait so the node
//! loops can watch their shutdown flag. TCP sockets get `TCP_NODELAY`, as in
//! PX4's simulator link: lockstep exchanges small messages and Nagle's
//! algorithm would hold each one back.
//!
//! Frames with a bad CRC are dropped inside the crate's decoder; they show up
//! here as gaps in the peer's sequence numbers ([`Link::lost_frames`]).
//! Frames that pass the CRC but do not decode are counted as
//! [`Link::parse_errors`].

use std::io;
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::time::Duration;

use mavlink::dialects::common::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{Connectable, MavConnection, MavHeader, MavlinkVersion};

use crate::config::Transport;

/// How long one receive call blocks at most.
pub const RECEIVE_WAIT: Duration = Duration::from_millis(50);

/// A connected MAVLink link.
pub struct Link {
    conn: mavlink::Connection<MavMessage>,
    /// Serial ports: `recv` would retry timeouts forever; poll with `try_recv`.
    poll: bool,
    header: MavHeader,
    last_seq: Option<u8>,
    lost_frames: u64,
    parse_errors: u64,
    received: u64,
}

/// What one receive call got (by value: no allocation per message).
#[derive(Debug)]
#[allow(clippy::large_enum_variant)]
pub enum Received {
    Message(MavHeader, MavMessage),
    /// Nothing within [`RECEIVE_WAIT`] (or a frame that did not decode).
    Nothing,
}

fn tcp(stream: TcpStream) -> io::Result<mavlink::Connection<MavMessage>> {
    stream.set_nodelay(true)?;
    stream.set_read_timeout(Some(RECEIVE_WAIT))?;
    mavlink::TcpConfig::from_stream(stream)?.connect::<MavMessage>()
}

impl Link {
    fn new(
        conn: mavlink::Connection<MavMessage>,
        poll: bool,
        system_id: u8,
        component_id: u8,
    ) -> Self {
        let mut conn = conn;
        conn.set_protocol_version(MavlinkVersion::V2);
        conn.set_allow_recv_any_version(true);
        Self {
            conn,
            poll,
            header: MavHeader {
                system_id: u32::from(system_id),
                component_id,
                sequence: 0,
            },
            last_seq: None,
            lost_frames: 0,
            parse_errors: 0,
            received: 0,
        }
    }

    /// Opens `transport` once (no retry): connects (`tcpout`), waits for one
    /// client (`tcpin`, blocking), binds (`udpin`/`udpout`) or opens the port.
    pub fn open(transport: &Transport, system_id: u8, component_id: u8) -> io::Result<Self> {
        let (conn, poll) = match transport {
            Transport::TcpOut(addr) => {
                let mut last = io::Error::new(io::ErrorKind::AddrNotAvailable, "no address");
                let mut stream = None;
                for a in addr.to_socket_addrs()? {
                    match TcpStream::connect_timeout(&a, Duration::from_secs(1)) {
                        Ok(s) => {
                            stream = Some(s);
                            break;
                        }
                        Err(e) => last = e,
                    }
                }
                (tcp(stream.ok_or(last)?)?, false)
            }
            Transport::TcpIn(addr) => {
                let (stream, _) = TcpListener::bind(addr)?.accept()?;
                (tcp(stream)?, false)
            }
            Transport::UdpIn(addr) | Transport::UdpOut(addr) => {
                let mode = if matches!(transport, Transport::UdpIn(_)) {
                    mavlink::UdpMode::Udpin
                } else {
                    mavlink::UdpMode::Udpout
                };
                let cfg = mavlink::UdpConfig::new(addr.clone(), mode).read_timeout(RECEIVE_WAIT);
                (cfg.connect::<MavMessage>()?, false)
            }
            Transport::Serial { device, baud } => {
                let cfg = mavlink::SerialConfig::new(device.clone(), *baud).timeout(RECEIVE_WAIT);
                (cfg.connect::<MavMessage>()?, true)
            }
        };
        Ok(Self::new(conn, poll, system_id, component_id))
    }

    /// A link over an accepted TCP connection (the simulator's side).
    pub fn from_tcp(stream: TcpStream, system_id: u8, component_id: u8) -> io::Result<Self> {
        Ok(Self::new(tcp(stream)?, false, system_id, component_id))
    }

    /// Waits up to [`RECEIVE_WAIT`] for one message. `Err` means the link is
    /// gone (closed by the peer, reset): reconnect.
    pub fn recv(&mut self) -> io::Result<Received> {
        let r = if self.poll {
            self.conn.try_recv()
        } else {
            self.conn.recv()
        };
        match r {
            Ok((h, m)) => {
                if let Some(last) = self.last_seq {
                    self.lost_frames += u64::from(h.sequence.wrapping_sub(last).wrapping_sub(1));
                }
                self.last_seq = Some(h.sequence);
                self.received += 1;
                Ok(Received::Message(h, m))
            }
            Err(MessageReadError::Io(e))
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                ) =>
            {
                Ok(Received::Nothing)
            }
            Err(MessageReadError::Io(e)) => Err(e),
            Err(MessageReadError::Parse(e)) => {
                self.parse_errors += 1;
                tracing::debug!("undecodable MAVLink frame: {e}");
                Ok(Received::Nothing)
            }
        }
    }

    /// Sends one message (MAVLink 2, this end's system and component id).
    pub fn send(&self, msg: &MavMessage) -> io::Result<()> {
        match self.conn.send(&self.header, msg) {
            Ok(_) => Ok(()),
            Err(mavlink::error::MessageWriteError::Io(e)) => Err(e),
            Err(e) => Err(io::Error::other(e.to_string())),
        }
    }

    /// Frames missing from the peer's sequence (lost or dropped for a bad CRC).
    pub fn lost_frames(&self) -> u64 {
        self.lost_frames
    }

    /// Frames with a valid CRC that did not decode.
    pub fn parse_errors(&self) -> u64 {
        self.parse_errors
    }

    /// Messages received.
    pub fn received(&self) -> u64 {
        self.received
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, HIL_SENSOR_DATA};

    fn pair() -> (Link, Link) {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let addr = listener.local_addr().expect("addr").to_string();
        let client = std::thread::spawn(move || {
            Link::open(&Transport::TcpOut(addr), 1, 1).expect("connect")
        });
        let (stream, _) = listener.accept().expect("accept");
        let server = Link::from_tcp(stream, 2, 200).expect("server");
        (client.join().expect("client"), server)
    }

    fn recv_one(link: &mut Link) -> (MavHeader, MavMessage) {
        for _ in 0..40 {
            if let Received::Message(h, m) = link.recv().expect("link up") {
                return (h, m);
            }
        }
        panic!("nothing received in 2 s");
    }

    #[test]
    fn messages_cross_a_tcp_link_and_silence_is_not_an_error() {
        let (mut a, mut b) = pair();
        a.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()))
            .expect("send");
        let (h, m) = recv_one(&mut b);
        assert_eq!((h.system_id, h.component_id), (1, 1));
        assert!(matches!(m, MavMessage::HEARTBEAT(_)));
        let sensor = HIL_SENSOR_DATA {
            time_usec: 123,
            zacc: -9.81,
            ..Default::default()
        };
        b.send(&MavMessage::HIL_SENSOR(sensor.clone()))
            .expect("send");
        match recv_one(&mut a).1 {
            MavMessage::HIL_SENSOR(s) => assert_eq!(s, sensor),
            other => panic!("{other:?}"),
        }
        assert!(matches!(a.recv().expect("up"), Received::Nothing));
        assert_eq!(a.lost_frames(), 0);
    }

    #[test]
    fn a_closed_peer_is_an_error_and_corrupt_bytes_are_skipped() {
        use std::io::Write;
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let addr = listener.local_addr().expect("addr").to_string();
        let client = std::thread::spawn(move || {
            Link::open(&Transport::TcpOut(addr), 1, 1).expect("connect")
        });
        let (mut raw, _) = listener.accept().expect("accept");
        let mut a = client.join().expect("client");
        // Garbage, then a frame whose CRC is broken, then nothing: no message, no error.
        raw.write_all(&[
            0xfd, 9, 0, 0, 0, 1, 1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 0xde, 0xad,
        ])
        .expect("write");
        raw.write_all(b"noise").expect("write");
        for _ in 0..3 {
            assert!(matches!(a.recv().expect("up"), Received::Nothing));
        }
        drop(raw);
        let mut closed = false;
        for _ in 0..20 {
            if a.recv().is_err() {
                closed = true;
                break;
            }
        }
        assert!(closed, "EOF must surface as an error");
    }
}
