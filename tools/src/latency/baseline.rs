//! The yardsticks of `se3 latency`, run right after the stack with the same
//! wait strategy and scheduling:
//! - a bare iceoryx2 ping-pong between this process and a peer process
//!   (`se3 latency --role pong`), through the stack's own `Outlet`/`Inlet`
//!   (publish + notify, listener wake-up, validation) with a payload of the
//!   size of `VehicleTruth`: at the stack's 500 Hz cadence (the honest
//!   per-hop baseline: both sides sleep ~2 ms between messages) and hot
//!   (back to back, the number usually published);
//! - the same over a Unix-domain datagram socket (`--role uds-pong`);
//! - a bare 500 Hz absolute-deadline timer loop (the plant's timer code).
//!
//! One-way latencies are differences of `CLOCK_MONOTONIC` stamps taken in the
//! two processes (one host, one clock).

use std::os::fd::AsRawFd;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{Context, Result};
use iceoryx2::prelude::*;
use se3_core::msg::{Header, Invalid, Message, ProcessKind, VehicleTruth};
use se3_core::time::monotonic_ns;
use se3_core::topics::{PIPELINE_BUFFER, Topic};
use se3_node::latency::{self, LatencyParams, WaitStrategy, WaitWindow};
use se3_node::timer::PeriodicTimer;
use se3_node::{channel, os, ports};

use super::analysis::LatencyHist;

const PAD: usize = size_of::<VehicleTruth>() - size_of::<Header>() - 16;

/// The ping-pong payload: as large as the stack's biggest stream message.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("se3::LatencyPing/1")]
pub struct PingMsg {
    pub header: Header,
    /// Pong: when it received the ping, ns.
    pub ping_receive_ns: u64,
    /// 0 cadence, 1 hot, 2 stop.
    pub mode: u64,
    pub pad: [u8; PAD],
}

impl Default for PingMsg {
    fn default() -> Self {
        Self {
            header: Header::default(),
            ping_receive_ns: 0,
            mode: 0,
            pad: [0; PAD],
        }
    }
}

impl Message for PingMsg {
    const TOPIC: Topic = Topic::Truth;
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn validate(&self) -> Result<(), Invalid> {
        Ok(())
    }
}

const MODE_CADENCE: u64 = 0;
const MODE_HOT: u64 = 1;
const MODE_STOP: u64 = 2;

/// What the baselines measured.
#[derive(Clone, Debug, Default)]
pub struct Baselines {
    /// iceoryx2 one-way hop at 500 Hz (both directions).
    pub iceoryx_cadence: LatencyHist,
    /// iceoryx2 one-way hop back to back.
    pub iceoryx_hot: LatencyHist,
    pub uds_cadence: LatencyHist,
    pub uds_hot: LatencyHist,
    /// Lateness of a bare 500 Hz timer loop.
    pub timer: LatencyHist,
    /// Peer CPU over its cadence phase, % of one core.
    pub iceoryx_peer_cpu_percent: Option<f64>,
    pub scheduling: String,
}

/// How to run the baselines.
#[derive(Clone, Debug)]
pub struct BaselineSetup {
    pub exe: PathBuf,
    pub instance: String,
    pub iceoryx_prefix: String,
    pub latency: LatencyParams,
    pub period_ns: u64,
    /// Cadence phase length, s (the hot phases run a fifth of it).
    pub duration_s: f64,
}

fn peer_command(setup: &BaselineSetup, role: &str) -> Command {
    let mut cmd = Command::new(&setup.exe);
    cmd.args(["latency", "--role", role])
        .args(["--instance", &setup.instance])
        .args(["--iceoryx-prefix", &setup.iceoryx_prefix])
        .args(["--wait", setup.latency.wait.as_str()])
        .args(["--placement", setup.latency.placement.as_str()])
        .arg(format!(
            "--cpus={}",
            setup
                .latency
                .cpus
                .iter()
                .map(|c| c.to_string())
                .collect::<Vec<_>>()
                .join(",")
        ));
    if setup.latency.realtime {
        cmd.arg("--rt");
    }
    cmd.stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    cmd
}

struct Peer(Child);

impl Drop for Peer {
    fn drop(&mut self) {
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        while std::time::Instant::now() < deadline {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Runs every baseline in a thread of its own (which takes the scheduling of
/// the plant under `--rt`), one after the other; `progress` gets a line per phase.
pub fn run_all(setup: &BaselineSetup, progress: &(dyn Fn(&str) + Sync)) -> Result<Baselines> {
    std::thread::scope(|s| {
        s.spawn(|| -> Result<Baselines> {
            let mut out = Baselines {
                scheduling: latency::apply_latency_scheduling(&setup.latency, "plant"),
                ..Default::default()
            };
            progress("baseline 1/3: iceoryx2 ping-pong (500 Hz, then hot)");
            iceoryx_pingpong(setup, &mut out)?;
            progress("baseline 2/3: Unix-domain-socket ping-pong (500 Hz, then hot)");
            uds_pingpong(setup, &mut out)?;
            progress("baseline 3/3: bare 500 Hz timer loop");
            out.timer = timer_loop(setup);
            Ok(out)
        })
        .join()
        .map_err(|_| anyhow::anyhow!("the baseline thread panicked"))?
    })
}

fn iceoryx_pingpong(setup: &BaselineSetup, out: &mut Baselines) -> Result<()> {
    let cfg = channel::iceoryx_config(Some(&setup.iceoryx_prefix))?;
    let node = channel::create_node::<ipc::Service>(&cfg, &setup.instance, ProcessKind::Other)?;
    let (ping_i, pong_i) = pair_instances(&setup.instance);
    let ping_ch = channel::open_channel::<ipc::Service, PingMsg>(&node, &ping_i)?;
    let pong_ch = channel::open_channel::<ipc::Service, PingMsg>(&node, &pong_i)?;
    let mut ping_out = ping_ch.outlet()?;
    let pong_in = pong_ch.inlet(PIPELINE_BUFFER)?;
    let peer = Peer(
        peer_command(setup, "pong")
            .spawn()
            .context("cannot start the ping-pong peer")?,
    );
    let pid = peer.0.id();
    let t0 = std::time::Instant::now();
    while !(ping_ch.subscribers() >= 1 && pong_ch.publishers() >= 1) {
        anyhow::ensure!(
            t0.elapsed() < Duration::from_secs(10),
            "the ping-pong peer did not connect"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(50));
    // The ping ticks like the plant and its peer answers like the sensors (the
    // stack's first hop): the same placement and, per input, the same wait.
    let strategy = setup.latency.wait;
    let reply_wait = setup.latency.input_wait("plant");
    let window = WaitWindow::new(&setup.latency, setup.period_ns);
    let hot_window = WaitWindow {
        period_ns: 0,
        before_ns: 0,
        after_ns: setup.latency.hybrid_after_ns,
    };
    let n = (setup.duration_s * 1e9 / setup.period_ns as f64) as u64;
    let cpu0 = crate::run::live::cpu_seconds(pid);
    let wall0 = monotonic_ns();
    let mut timer = PeriodicTimer::new(monotonic_ns(), setup.period_ns, u64::MAX);
    for k in 0..n {
        timer.wait_with(strategy, setup.latency.hybrid_before_ns, 50, || false);
        let sent = ping_out.publish(
            PingMsg {
                mode: MODE_CADENCE,
                ..Default::default()
            },
            k,
            0,
        )?;
        let deadline = timer.next_deadline_ns().saturating_sub(30_000);
        round_trip(&pong_in, reply_wait, &window, sent, deadline, out, false)?;
    }
    if let (Some(a), Some(b)) = (cpu0, crate::run::live::cpu_seconds(pid)) {
        out.iceoryx_peer_cpu_percent =
            Some(100.0 * (b - a) / ((monotonic_ns() - wall0) as f64 * 1e-9));
    }
    for k in 0..(n / 5).max(1) {
        let sent = ping_out.publish(
            PingMsg {
                mode: MODE_HOT,
                ..Default::default()
            },
            k,
            0,
        )?;
        round_trip(
            &pong_in,
            reply_wait,
            &hot_window,
            sent,
            monotonic_ns() + 100_000_000,
            out,
            true,
        )?;
    }
    ping_out.publish(
        PingMsg {
            mode: MODE_STOP,
            ..Default::default()
        },
        0,
        0,
    )?;
    drop(peer);
    Ok(())
}

fn round_trip(
    pong_in: &ports::Inlet<ipc::Service, PingMsg>,
    strategy: WaitStrategy,
    window: &WaitWindow,
    sent: Header,
    deadline_ns: u64,
    out: &mut Baselines,
    hot: bool,
) -> Result<()> {
    loop {
        while let Some(p) = pong_in.take()? {
            if p.header.tick == sent.tick {
                let h = if hot {
                    &mut out.iceoryx_hot
                } else {
                    &mut out.iceoryx_cadence
                };
                h.add(sent.publish_time_ns, p.ping_receive_ns);
                h.add(p.header.publish_time_ns, pong_in.last_receive_ns());
                return Ok(());
            }
        }
        let now = monotonic_ns();
        if now >= deadline_ns {
            return Ok(());
        }
        pong_in.wait_with(strategy, window, Duration::from_nanos(deadline_ns - now))?;
    }
}

fn pair_instances(instance: &str) -> (String, String) {
    (format!("{instance}-ping"), format!("{instance}-pong"))
}

/// `se3 latency --role pong`: answers every ping until told to stop (or 30 s of silence).
pub fn pong(instance: &str, prefix: &str, latency: &LatencyParams, period_ns: u64) -> Result<()> {
    latency::apply_latency_scheduling(latency, "sensors");
    let cfg = channel::iceoryx_config(Some(prefix))?;
    let node = channel::create_node::<ipc::Service>(&cfg, instance, ProcessKind::Other)?;
    let (ping_i, pong_i) = pair_instances(instance);
    let ping_in =
        channel::open_channel::<ipc::Service, PingMsg>(&node, &ping_i)?.inlet(PIPELINE_BUFFER)?;
    let mut pong_out = channel::open_channel::<ipc::Service, PingMsg>(&node, &pong_i)?.outlet()?;
    let cadence = WaitWindow::new(latency, period_ns);
    let hot = WaitWindow {
        period_ns: 0,
        before_ns: 0,
        after_ns: latency.hybrid_after_ns,
    };
    let mut mode = MODE_CADENCE;
    let mut silent_since = monotonic_ns();
    loop {
        let w = if mode == MODE_HOT { &hot } else { &cadence };
        ping_in.wait_with(latency.input_wait("sensors"), w, Duration::from_millis(100))?;
        while let Some(p) = ping_in.take()? {
            silent_since = monotonic_ns();
            if p.mode == MODE_STOP {
                return Ok(());
            }
            mode = p.mode;
            let reply = PingMsg {
                ping_receive_ns: ping_in.last_receive_ns(),
                mode,
                ..Default::default()
            };
            pong_out.publish(reply, p.header.tick, 0)?;
        }
        if monotonic_ns() - silent_since > 30_000_000_000 {
            return Ok(());
        }
    }
}

/// A datagram: seq, send stamp, the peer's receive stamp, mode, padding.
const UDS_LEN: usize = size_of::<VehicleTruth>();

fn encode(buf: &mut [u8; UDS_LEN], seq: u64, sent_ns: u64, rx_ns: u64, mode: u64) {
    for (i, v) in [seq, sent_ns, rx_ns, mode].iter().enumerate() {
        buf[i * 8..i * 8 + 8].copy_from_slice(&v.to_le_bytes());
    }
}

fn decode(buf: &[u8; UDS_LEN]) -> [u64; 4] {
    let mut out = [0u64; 4];
    for (i, o) in out.iter_mut().enumerate() {
        let mut b = [0u8; 8];
        b.copy_from_slice(&buf[i * 8..i * 8 + 8]);
        *o = u64::from_le_bytes(b);
    }
    out
}

/// Receives one datagram with a wait strategy (the iceoryx2 one's analogue):
/// event = blocking receive with timeout, spin = non-blocking polls,
/// hybrid = block until the window, poll in it, block after it.
fn uds_recv(
    sock: &UnixDatagram,
    buf: &mut [u8; UDS_LEN],
    strategy: WaitStrategy,
    window: &WaitWindow,
    last_rx_ns: u64,
    deadline_ns: u64,
) -> Result<Option<u64>> {
    let poll_until = |until: u64, buf: &mut [u8; UDS_LEN]| -> Result<Option<u64>> {
        sock.set_nonblocking(true)?;
        let r = loop {
            match sock.recv(buf) {
                Ok(_) => break Some(monotonic_ns()),
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if monotonic_ns() >= until {
                        break None;
                    }
                    std::thread::yield_now();
                }
                Err(e) => return Err(e.into()),
            }
        };
        sock.set_nonblocking(false)?;
        Ok(r)
    };
    let block_until = |until: u64, buf: &mut [u8; UDS_LEN]| -> Result<Option<u64>> {
        let now = monotonic_ns();
        if now < until {
            // `ppoll`, µs-exact, as the stack's inlets: the socket's own receive
            // timeout (SO_RCVTIMEO) is rounded up to whole jiffies (4 ms at HZ=250).
            os::wait_readable_raw(sock.as_raw_fd(), until - now);
        }
        poll_until(monotonic_ns(), buf)
    };
    match strategy {
        WaitStrategy::Event => block_until(deadline_ns, buf),
        WaitStrategy::Spin => poll_until(deadline_ns, buf),
        WaitStrategy::Hybrid => {
            if last_rx_ns > 0 {
                let due = last_rx_ns + window.period_ns;
                let from = due.saturating_sub(window.before_ns).min(deadline_ns);
                if monotonic_ns() < from
                    && let Some(t) = block_until(from, buf)?
                {
                    return Ok(Some(t));
                }
                if let Some(t) = poll_until((due + window.after_ns).min(deadline_ns), buf)? {
                    return Ok(Some(t));
                }
            }
            block_until(deadline_ns, buf)
        }
    }
}

fn socket_paths(instance: &str) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir();
    (
        dir.join(format!("se3-{instance}-uds-ping.sock")),
        dir.join(format!("se3-{instance}-uds-pong.sock")),
    )
}

fn bind(path: &Path) -> Result<UnixDatagram> {
    let _ = std::fs::remove_file(path);
    UnixDatagram::bind(path).with_context(|| format!("cannot bind {}", path.display()))
}

fn uds_pingpong(setup: &BaselineSetup, out: &mut Baselines) -> Result<()> {
    let (ping_path, pong_path) = socket_paths(&setup.instance);
    let sock = bind(&ping_path)?;
    let peer = Peer(
        peer_command(setup, "uds-pong")
            .spawn()
            .context("cannot start the UDS peer")?,
    );
    let t0 = std::time::Instant::now();
    while sock.connect(&pong_path).is_err() {
        anyhow::ensure!(
            t0.elapsed() < Duration::from_secs(10),
            "the UDS peer did not bind {}",
            pong_path.display()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let strategy = setup.latency.wait;
    let window = WaitWindow::new(&setup.latency, setup.period_ns);
    let hot_window = WaitWindow {
        period_ns: 0,
        before_ns: 0,
        after_ns: setup.latency.hybrid_after_ns,
    };
    let mut buf = [0u8; UDS_LEN];
    let n = (setup.duration_s * 1e9 / setup.period_ns as f64) as u64;
    let mut timer = PeriodicTimer::new(monotonic_ns(), setup.period_ns, u64::MAX);
    let mut last_rx = 0;
    let total = n + (n / 5).max(1);
    for k in 0..total {
        let hot = k >= n;
        if !hot {
            timer.wait_with(strategy, setup.latency.hybrid_before_ns, 50, || false);
        }
        let sent = monotonic_ns();
        encode(&mut buf, k, sent, 0, u64::from(hot));
        sock.send(&buf)?;
        let deadline = if hot {
            sent + 100_000_000
        } else {
            timer.next_deadline_ns().saturating_sub(30_000)
        };
        let w = if hot { &hot_window } else { &window };
        while let Some(rx) = uds_recv(
            &sock,
            &mut buf,
            setup.latency.input_wait("plant"),
            w,
            last_rx,
            deadline,
        )? {
            last_rx = rx;
            let [seq, pong_sent, ping_rx, _] = decode(&buf);
            if seq == k {
                let h = if hot {
                    &mut out.uds_hot
                } else {
                    &mut out.uds_cadence
                };
                h.add(sent, ping_rx);
                h.add(pong_sent, rx);
                break;
            }
        }
    }
    encode(&mut buf, 0, 0, 0, MODE_STOP);
    let _ = sock.send(&buf);
    drop(peer);
    let _ = std::fs::remove_file(&ping_path);
    Ok(())
}

/// `se3 latency --role uds-pong`.
pub fn uds_pong(instance: &str, latency: &LatencyParams, period_ns: u64) -> Result<()> {
    latency::apply_latency_scheduling(latency, "sensors");
    let (ping_path, pong_path) = socket_paths(instance);
    let sock = bind(&pong_path)?;
    sock.connect(&ping_path)
        .context("cannot connect to the ping socket")?;
    let cadence = WaitWindow::new(latency, period_ns);
    let hot = WaitWindow {
        period_ns: 0,
        before_ns: 0,
        after_ns: latency.hybrid_after_ns,
    };
    let mut buf = [0u8; UDS_LEN];
    let (mut last_rx, mut mode) = (0, MODE_CADENCE);
    let mut silent_since = monotonic_ns();
    loop {
        let w = if mode == MODE_HOT { &hot } else { &cadence };
        if let Some(rx) = uds_recv(
            &sock,
            &mut buf,
            latency.input_wait("sensors"),
            w,
            last_rx,
            monotonic_ns() + 100_000_000,
        )? {
            last_rx = rx;
            silent_since = rx;
            let [seq, _, _, m] = decode(&buf);
            if m == MODE_STOP {
                break;
            }
            mode = m;
            encode(&mut buf, seq, monotonic_ns(), rx, m);
            sock.send(&buf)?;
        } else if monotonic_ns() - silent_since > 30_000_000_000 {
            break;
        }
    }
    let _ = std::fs::remove_file(&pong_path);
    Ok(())
}

/// The bare timer loop: the plant's timer, its wait strategy, nothing else.
fn timer_loop(setup: &BaselineSetup) -> LatencyHist {
    let mut h = LatencyHist::default();
    let n = (setup.duration_s * 1e9 / setup.period_ns as f64) as u64;
    let mut timer = PeriodicTimer::new(monotonic_ns(), setup.period_ns, u64::MAX);
    for _ in 0..n {
        let (_, late) = timer.wait_with(
            setup.latency.wait,
            setup.latency.hybrid_before_ns,
            50,
            || false,
        );
        h.add_ns(late as i64);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ping_payload_is_as_large_as_the_truth() {
        assert_eq!(size_of::<PingMsg>(), size_of::<VehicleTruth>());
        let mut b = [0u8; UDS_LEN];
        encode(&mut b, 1, 2, 3, 4);
        assert_eq!(decode(&b), [1, 2, 3, 4]);
    }
}
