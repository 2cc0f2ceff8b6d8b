//! The byte link: a `mavlink` 0.21 connection (MAVLink 2, common dialect)
//! over TCP, UDP or a serial port, with a bounded receive wait so the node
//! loops can watch their shutdown flag. TCP sockets get `TCP_NODELAY`, as in
//! PX4's simulator link: lockstep exchanges small messages and Nagle's
//! algorithm would hold each one back.
//!
//! Frames with a bad CRC are dropped inside the crate's decoder; they show up
//! here as gaps in the peer's sequence numbers ([`Link::lost_frames`]).
//! Frames that pass the CRC but do not decode are counted as
//! [`Link::parse_errors`]. The sequence number is one byte, compared in
//! serial-number arithmetic ([`SequenceCounter`]): a repeated one is a
//! duplicate, one slightly behind the newest a late (reordered) frame, not
//! 255 or 254 frames lost.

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
    sequence: SequenceCounter,
    parse_errors: u64,
    received: u64,
}

/// What the peer's sequence numbers say about the frames of one link
/// (RFC 1982 serial-number arithmetic on the `u8`): a number 1–127 ahead of
/// the newest moves it on, and the numbers skipped are lost until they come
/// late; 0 ahead is a duplicate; 1–127 behind is a late frame (reordered: it
/// was counted lost and is not any more) or, if it came already, a duplicate.
/// 128 ahead is ambiguous and counted as 127 lost.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SequenceCounter {
    newest: Option<u8>,
    /// Bit `i`: frame `newest − i` came (bit 0: the newest).
    seen: u128,
    /// Frames skipped by the sequence and not come since.
    pub lost: u64,
    /// Frames whose number came before (the same frame twice).
    pub duplicates: u64,
    /// Frames that came after a newer one (counted lost first, then not).
    pub reordered: u64,
}

impl SequenceCounter {
    /// One received frame's sequence number.
    pub fn on_frame(&mut self, seq: u8) {
        let Some(newest) = self.newest else {
            (self.newest, self.seen) = (Some(seq), 1);
            return;
        };
        match seq.wrapping_sub(newest) {
            0 => self.duplicates += 1,
            ahead @ 1..=128 => {
                self.lost += u64::from(ahead - 1);
                self.seen = self.seen.checked_shl(u32::from(ahead)).unwrap_or(0) | 1;
                self.newest = Some(seq);
            }
            _ => {
                let behind = newest.wrapping_sub(seq);
                let bit = 1u128 << behind;
                if self.seen & bit != 0 {
                    self.duplicates += 1;
                } else {
                    self.seen |= bit;
                    self.reordered += 1;
                    self.lost = self.lost.saturating_sub(1);
                }
            }
        }
    }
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
            sequence: SequenceCounter::default(),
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
                self.sequence.on_frame(h.sequence);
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
        self.sequence.lost
    }

    /// Frames whose sequence number came before (repeated by the peer or the path).
    pub fn duplicate_frames(&self) -> u64 {
        self.sequence.duplicates
    }

    /// Frames that came after a newer one.
    pub fn reordered_frames(&self) -> u64 {
        self.sequence.reordered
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

    fn count(seqs: impl IntoIterator<Item = u8>) -> SequenceCounter {
        let mut c = SequenceCounter::default();
        for s in seqs {
            c.on_frame(s);
        }
        c
    }

    #[test]
    fn a_repeated_sequence_number_is_a_duplicate_not_255_lost_frames() {
        let c = count([7, 8, 8, 9, 9, 9, 10]);
        assert_eq!((c.lost, c.duplicates, c.reordered), (0, 3, 0));
    }

    #[test]
    fn a_slightly_reordered_frame_is_late_not_a_wrap_around_loss() {
        // 12 overtakes 11: counted lost when 12 came, found when 11 came.
        let c = count([10, 12, 11, 13]);
        assert_eq!((c.lost, c.duplicates, c.reordered), (0, 0, 1));
        // Across the wrap: 255, 1, 0, 2.
        let c = count([254, 255, 1, 0, 2]);
        assert_eq!((c.lost, c.duplicates, c.reordered), (0, 0, 1));
        // An old frame that came already is a duplicate, not a reorder.
        let c = count([1, 2, 3, 4, 2]);
        assert_eq!((c.lost, c.duplicates, c.reordered), (0, 1, 0));
    }

    #[test]
    fn gaps_in_the_sequence_are_lost_frames_also_across_the_wrap() {
        let c = count([250, 251, 255, 3]);
        assert_eq!((c.lost, c.duplicates, c.reordered), (3 + 3, 0, 0));
        // A whole wrap of frames in order: nothing lost.
        let c = count((0..600u32).map(|i| (i % 256) as u8));
        assert_eq!((c.lost, c.duplicates, c.reordered), (0, 0, 0));
        // Half the range ahead is taken as a loss.
        let c = count([0, 128]);
        assert_eq!(c.lost, 127);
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
