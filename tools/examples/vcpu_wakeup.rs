//! What a wake-up costs on this machine, without iceoryx2: a Unix-datagram
//! ping-pong between two threads that block in `recv` (the kernel wakes the
//! peer), on one CPU and on two, and a shared-flag ping-pong between two
//! polling threads on two CPUs. docs/latency.md explains why the placement of
//! the stack's processes follows from these numbers.
//!
//! `cargo run --release -p se3-tools --example vcpu_wakeup [ROUND_TRIPS]`

use std::os::unix::net::UnixDatagram;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use se3_core::time::monotonic_ns;
use se3_node::os::{allowed_cpus, pin_to_cpu};

/// Mean one-way time of `n` blocking round trips, ping on `a`, pong on `b`, µs.
fn blocking(n: u64, a: usize, b: usize) -> std::io::Result<f64> {
    let (ping, pong) = UnixDatagram::pair()?;
    let peer = std::thread::spawn(move || -> std::io::Result<()> {
        pin_to_cpu(b);
        let mut buf = [0u8; 8];
        for _ in 0..n {
            pong.recv(&mut buf)?;
            pong.send(&buf)?;
        }
        Ok(())
    });
    pin_to_cpu(a);
    std::thread::sleep(std::time::Duration::from_millis(20));
    let mut buf = [0u8; 8];
    let t0 = monotonic_ns();
    for _ in 0..n {
        ping.send(&buf)?;
        ping.recv(&mut buf)?;
    }
    let dt = monotonic_ns() - t0;
    peer.join()
        .map_err(|_| std::io::Error::other("pong panicked"))??;
    Ok(dt as f64 * 1e-3 / (2 * n) as f64)
}

/// Mean one-way time of `n` round trips through one shared counter, both polling, µs.
fn polling(n: u64, a: usize, b: usize) -> f64 {
    let flag = Arc::new(AtomicU64::new(0));
    let f = flag.clone();
    let peer = std::thread::spawn(move || {
        pin_to_cpu(b);
        for i in (1..2 * n).step_by(2) {
            while f.load(Ordering::Acquire) != i {
                std::hint::spin_loop();
            }
            f.store(i + 1, Ordering::Release);
        }
    });
    pin_to_cpu(a);
    std::thread::sleep(std::time::Duration::from_millis(20));
    let t0 = monotonic_ns();
    for i in (0..2 * n).step_by(2) {
        flag.store(i + 1, Ordering::Release);
        while flag.load(Ordering::Acquire) != i + 2 {
            std::hint::spin_loop();
        }
    }
    let dt = monotonic_ns() - t0;
    let _ = peer.join();
    dt as f64 * 1e-3 / (2 * n) as f64
}

fn main() -> std::io::Result<()> {
    let n: u64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(20_000);
    let cpus = allowed_cpus();
    let (first, last) = match (cpus.first(), cpus.last()) {
        (Some(&f), Some(&l)) => (f, l),
        _ => return Err(std::io::Error::other("no CPU to run on")),
    };
    println!("one-way wake-up, mean of {n} round trips (CPUs {first} and {last}):");
    println!(
        "  blocking, one CPU      {:8.2} µs",
        blocking(n, last, last)?
    );
    if first != last {
        println!(
            "  blocking, two CPUs     {:8.2} µs",
            blocking(n, first, last)?
        );
        println!(
            "  polling,  two CPUs     {:8.2} µs",
            polling(n, first, last)
        );
    } else {
        println!("  (one CPU only: no cross-CPU figures)");
    }
    Ok(())
}
