//! Thin wrappers over the OS for the node loops: absolute sleeps, timer slack,
//! `SCHED_FIFO`, CPU affinity, CPU time (rusage), parent-death signal, busy
//! waits and `ppoll` on a listener's descriptor.

#![allow(unsafe_code)] // libc calls; each one is a thin wrapper with a SAFETY note.

use se3_core::time::monotonic_ns;

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns` (absolute, restarts after signals
/// unless `stop` returns true). Returns immediately if the deadline has passed: without
/// entering the kernel, because `clock_nanosleep` on a past deadline is not free (27 µs p50
/// on the 2-vCPU VM of docs/latency.md, which spin and hybrid ticks used to pay after spinning).
pub fn sleep_until_ns(deadline_ns: u64, stop: impl Fn() -> bool) {
    if monotonic_ns() >= deadline_ns {
        return;
    }
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR || stop() {
            return;
        }
    }
}

/// Sets this thread's timer slack (`PR_SET_TIMERSLACK`); 1 ns makes sleeps wake on time.
/// Returns false if the kernel refused.
pub fn set_timer_slack_ns(slack_ns: u64) -> bool {
    // SAFETY: PR_SET_TIMERSLACK takes an unsigned long by value and touches no memory of ours.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, slack_ns as libc::c_ulong, 0, 0, 0) == 0 }
}

/// Moves the calling thread to `SCHED_IDLE`: it runs only when its CPU has
/// nothing else to do, and any other thread that wakes there preempts it at
/// once (for housekeeping that must never delay the pipeline). Any thread may
/// lower itself so; returns false if the kernel refused.
pub fn set_idle_priority() -> bool {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) == 0 }
}

/// What [`try_realtime`] managed to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RealtimeSetup {
    pub fifo: bool,
    pub memory_locked: bool,
}

/// Raises the calling thread to `SCHED_FIFO` at `priority` (1..=99; 0 leaves the
/// scheduling alone) and, if `lock_memory`, calls `mlockall(MCL_CURRENT | MCL_FUTURE)`.
/// Failures are reported, not fatal (unprivileged runs stay at normal priority).
pub fn try_realtime(priority: u32, lock_memory: bool) -> RealtimeSetup {
    let mut out = RealtimeSetup {
        fifo: false,
        memory_locked: false,
    };
    if priority > 0 {
        let param = libc::sched_param {
            sched_priority: priority.min(99) as libc::c_int,
        };
        // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
        out.fifo = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0;
    }
    if lock_memory {
        // SAFETY: mlockall takes flags by value.
        out.memory_locked = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0;
    }
    out
}

/// The CPUs this process may run on (`sched_getaffinity`), ascending.
pub fn allowed_cpus() -> Vec<usize> {
    // SAFETY: an all-zero cpu_set_t is a valid empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `set` is a valid, writable cpu_set_t of the size passed.
    let rc = unsafe { libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        return Vec::new();
    }
    // SAFETY: CPU_ISSET only reads `set`; the index is below CPU_SETSIZE.
    (0..libc::CPU_SETSIZE as usize)
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect()
}

/// Restricts this process (its calling thread and the threads it creates
/// afterwards) to `cpu`. Returns false if the kernel refused.
pub fn pin_to_cpu(cpu: usize) -> bool {
    if cpu >= libc::CPU_SETSIZE as usize {
        return false;
    }
    // SAFETY: an all-zero cpu_set_t is a valid empty set; CPU_SET writes inside it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    unsafe { libc::CPU_SET(cpu, &mut set) };
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 is the calling thread.
    unsafe { libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) == 0 }
}

/// Restricts the calling thread to the `cpus` (e.g. back to what
/// [`allowed_cpus`] returned before a [`pin_to_cpu`]). Returns false if refused.
pub fn set_allowed_cpus(cpus: &[usize]) -> bool {
    // SAFETY: an all-zero cpu_set_t is a valid empty set; CPU_SET writes inside it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in cpus.iter().filter(|&&c| c < libc::CPU_SETSIZE as usize) {
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 is the calling thread.
    !cpus.is_empty()
        && unsafe { libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) == 0 }
}

/// User + system time of `getrusage(who)`, s (NaN if it fails).
fn rusage_cpu_seconds(who: libc::c_int) -> f64 {
    // SAFETY: an all-zero rusage is valid; getrusage writes inside it.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `u` is a valid, writable rusage.
    if unsafe { libc::getrusage(who, &mut u) } != 0 {
        return f64::NAN;
    }
    let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    s(u.ru_utime) + s(u.ru_stime)
}

/// CPU time the whole process has used (all threads, user + system), s (`RUSAGE_SELF`).
pub fn process_cpu_seconds() -> f64 {
    rusage_cpu_seconds(libc::RUSAGE_SELF)
}

/// CPU time another (running) thread of this process has used so far, s
/// (`pthread_getcpuclockid`); NaN if the kernel refuses.
pub fn other_thread_cpu_seconds<T>(thread: &std::thread::JoinHandle<T>) -> f64 {
    use std::os::unix::thread::JoinHandleExt;
    let mut clock: libc::clockid_t = 0;
    // SAFETY: the pthread_t is that of a thread not yet joined; `clock` is writable.
    if unsafe { libc::pthread_getcpuclockid(thread.as_pthread_t(), &mut clock) } != 0 {
        return f64::NAN;
    }
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec.
    if unsafe { libc::clock_gettime(clock, &mut ts) } != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Asks the kernel to send `signal` to this process when its parent dies
/// (`PR_SET_PDEATHSIG`), so children of a killed launcher do not linger.
pub fn die_with_parent(signal: i32) -> bool {
    // SAFETY: PR_SET_PDEATHSIG takes the signal number by value.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, signal as libc::c_ulong, 0, 0, 0) == 0 }
}

/// Busy-waits `ns` (the controller's injected delay; never sleeps, so it costs exactly that CPU).
pub fn busy_wait_ns(ns: u64) {
    if ns == 0 {
        return;
    }
    let until = monotonic_ns() + ns;
    while monotonic_ns() < until {
        std::hint::spin_loop();
    }
}

/// Blocks until `fd` is readable or `timeout_ns` passed (`ppoll`, an hrtimer:
/// precise to the µs with 1 ns timer slack, unlike a socket's `SO_RCVTIMEO`,
/// which the kernel rounds up to whole jiffies, 4 ms at HZ=250). Returns true
/// if readable.
pub fn wait_readable(fd: &iceoryx2::prelude::FileDescriptor, timeout_ns: u64) -> bool {
    // SAFETY: the descriptor stays owned by its listener; we only poll it.
    wait_readable_raw(unsafe { fd.native_handle() }, timeout_ns)
}

/// [`wait_readable`] for any open descriptor (e.g. a Unix socket's `as_raw_fd()`).
pub fn wait_readable_raw(raw: i32, timeout_ns: u64) -> bool {
    let mut pfd = libc::pollfd {
        fd: raw,
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask.
    let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
    rc > 0 && pfd.revents & libc::POLLIN != 0
}

/// Spins (yielding) until `deadline_ns`.
pub fn spin_until_ns(deadline_ns: u64, stop: impl Fn() -> bool) {
    while monotonic_ns() < deadline_ns && !stop() {
        std::thread::yield_now();
    }
}

/// The calling thread's scheduling policy, as text (`SCHED_OTHER`, `SCHED_FIFO 80`, ...).
pub fn scheduling_policy() -> String {
    // SAFETY: sched_getscheduler takes a pid by value (0: the calling thread).
    let policy = unsafe { libc::sched_getscheduler(0) };
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is a valid, writable sched_param.
    let _ = unsafe { libc::sched_getparam(0, &mut param) };
    match policy {
        libc::SCHED_FIFO => format!("SCHED_FIFO {}", param.sched_priority),
        libc::SCHED_RR => format!("SCHED_RR {}", param.sched_priority),
        libc::SCHED_OTHER => "SCHED_OTHER".to_string(),
        libc::SCHED_BATCH => "SCHED_BATCH".to_string(),
        libc::SCHED_IDLE => "SCHED_IDLE".to_string(),
        p => format!("policy {p}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_may_run_on_some_cpu_and_can_be_pinned_to_it() {
        let cpus = allowed_cpus();
        assert!(!cpus.is_empty());
        // Pin a helper thread (not the test harness) and check its affinity.
        let last = *cpus.last().expect("one cpu");
        let pinned =
            std::thread::spawn(move || pin_to_cpu(last) && allowed_cpus() == vec![last]).join();
        assert_eq!(pinned.ok(), Some(true));
        assert!(!pin_to_cpu(1 << 20));
        let restored = std::thread::spawn(move || {
            pin_to_cpu(last) && set_allowed_cpus(&cpus) && allowed_cpus() == cpus
        })
        .join();
        assert_eq!(restored.ok(), Some(true));
        assert!(!set_allowed_cpus(&[]));
    }

    #[test]
    fn a_busy_thread_uses_cpu_time() {
        // The best of 5 tries: the host may take the vCPU away during one of them.
        let best = (0..5)
            .map(|_| {
                let t0 = process_cpu_seconds();
                busy_wait_ns(20_000_000);
                process_cpu_seconds() - t0
            })
            .fold(0.0, f64::max);
        assert!(best > 0.01, "{best} s of CPU for 20 ms of busy waiting");
    }

    #[test]
    fn another_threads_cpu_time_is_read_while_it_runs() {
        let (spun, spun_rx) = std::sync::mpsc::channel::<()>();
        let (done, done_rx) = std::sync::mpsc::channel::<()>();
        let worker = std::thread::spawn(move || {
            busy_wait_ns(100_000_000);
            let _ = spun.send(());
            let _ = done_rx.recv();
        });
        spun_rx.recv().expect("the worker spun");
        let cpu = other_thread_cpu_seconds(&worker);
        done.send(()).expect("the worker waits");
        worker.join().expect("worker");
        // 100 ms of spinning; the bound leaves room for a host stall of 80 ms.
        assert!(
            cpu > 0.02 && cpu < 1.0,
            "{cpu} s of CPU for 100 ms of busy waiting"
        );
    }

    #[test]
    fn sleeping_until_a_past_deadline_returns_at_once() {
        let past = monotonic_ns();
        // The fastest of 5 batches (a host stall hits one batch, not all): 1000
        // kernel sleeps on a past deadline take ≈ 27 ms on the VM of docs/latency.md,
        // 1000 clock reads a few µs.
        let fastest = (0..5)
            .map(|_| {
                let t0 = monotonic_ns();
                for _ in 0..1000 {
                    sleep_until_ns(past, || false);
                }
                monotonic_ns() - t0
            })
            .min()
            .unwrap_or(u64::MAX);
        assert!(fastest < 2_000_000, "{fastest} ns for 1000 calls");
    }

    #[test]
    fn busy_wait_takes_at_least_the_delay() {
        let t0 = monotonic_ns();
        busy_wait_ns(300_000);
        assert!(monotonic_ns() - t0 >= 300_000);
    }
}
