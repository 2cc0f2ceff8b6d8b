//! The floor of a lockstep tick's hand-overs on this machine, without iceoryx2:
//! four processes in a ring (as plant → sensors → estimator → controller),
//! each waiting for its turn on a shared counter and passing it on, on one
//! CPU, with the turn handed over by `sched_yield` polling (what the lockstep
//! stack does) or by futex wake/wait, no work in between. The pollers keep the
//! order they started in (the stack's off-turn sleeps are not here), so a run
//! of the yield ring costs 4, 8 or 12 switches a round. docs/latency.md
//! compares it with `se3 run --lockstep`.
//!
//! `cargo run --release -p se3-tools --example handoff_ring [TICKS]`

#![allow(unsafe_code)] // fork, mmap and futex calls of a measurement; each has a SAFETY note.

use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Instant;

use se3_node::os::{allowed_cpus, pin_to_cpu};

const STAGES: usize = 4;

fn futex_wait(word: &AtomicU32, seen: u32) {
    // SAFETY: a futex wait on a valid, aligned word of a shared mapping.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAIT,
            seen,
            std::ptr::null::<libc::timespec>(),
        );
    }
}

fn futex_wake(word: &AtomicU32) {
    // SAFETY: as above.
    unsafe {
        libc::syscall(libc::SYS_futex, word.as_ptr(), libc::FUTEX_WAKE, 1);
    }
}

/// One turn counter per stage, 64 bytes apart, in memory the forked stages share.
fn shared_counters() -> std::io::Result<&'static [AtomicU32]> {
    // SAFETY: an anonymous shared mapping, never unmapped (the process ends).
    let p = unsafe {
        libc::mmap(
            std::ptr::null_mut(),
            4096,
            libc::PROT_READ | libc::PROT_WRITE,
            libc::MAP_SHARED | libc::MAP_ANONYMOUS,
            -1,
            0,
        )
    };
    if p == libc::MAP_FAILED {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: 4096 zeroed bytes hold 1024 aligned u32 counters.
    Ok(unsafe { std::slice::from_raw_parts(p as *const AtomicU32, 1024) })
}

/// Mean time per tick (a full round of the ring), µs.
fn ring(ticks: u32, cpu: usize, futex: bool) -> std::io::Result<f64> {
    let words = shared_counters()?;
    let word = |i: usize| &words[(i % STAGES) * 16];
    let mut children = Vec::new();
    for stage in 1..STAGES {
        // SAFETY: the child only touches the shared counters and exits with _exit.
        let pid = unsafe { libc::fork() };
        if pid < 0 {
            return Err(std::io::Error::last_os_error());
        }
        if pid == 0 {
            pin_to_cpu(cpu);
            for k in 1..=ticks {
                wait_turn(word(stage), k, futex);
                pass_on(word(stage + 1), k, futex);
            }
            // SAFETY: ends the child without running the parent's destructors.
            unsafe { libc::_exit(0) };
        }
        children.push(pid);
    }
    pin_to_cpu(cpu);
    std::thread::sleep(std::time::Duration::from_millis(20));
    let start = Instant::now();
    for k in 1..=ticks {
        pass_on(word(1), k, futex);
        wait_turn(word(0), k, futex);
    }
    let elapsed = start.elapsed();
    for pid in children {
        // SAFETY: reaps a child of this process.
        unsafe { libc::waitpid(pid, std::ptr::null_mut(), 0) };
    }
    Ok(elapsed.as_secs_f64() * 1e6 / f64::from(ticks))
}

fn wait_turn(word: &AtomicU32, k: u32, futex: bool) {
    loop {
        let seen = word.load(Ordering::Acquire);
        if seen >= k {
            return;
        }
        if futex {
            futex_wait(word, seen);
        } else {
            std::thread::yield_now();
        }
    }
}

fn pass_on(word: &AtomicU32, k: u32, futex: bool) {
    word.store(k, Ordering::Release);
    if futex {
        futex_wake(word);
    }
}

fn main() -> std::io::Result<()> {
    let ticks: u32 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(20_000);
    let cpu = *allowed_cpus()
        .last()
        .ok_or_else(|| std::io::Error::other("no CPU to run on"))?;
    println!("{STAGES} processes in a ring on CPU {cpu}, {ticks} rounds, no work:");
    println!(
        "  sched_yield polling: {:.2} µs per round",
        ring(ticks, cpu, false)?
    );
    println!(
        "  futex wake/wait:     {:.2} µs per round",
        ring(ticks, cpu, true)?
    );
    Ok(())
}
