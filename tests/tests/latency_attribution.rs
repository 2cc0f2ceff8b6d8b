//! The latency tool attributes a known, injected delay to the right
//! hop. The controller busy-waits 500 µs per estimate; compared with a run
//! without it, the estimate → command hop and the end-to-end p50 grow by
//! 500 µs (± 150 µs) and no other hop moves by more than 150 µs. No absolute
//! timing is asserted (the machine is a shared 2-vCPU VM).

use std::sync::atomic::AtomicBool;

use se3_tests::stack;
use se3_tools::latency::{self, LatencyArgs};

fn measure(delay_us: f64) -> latency::LatencyReport {
    let args = LatencyArgs {
        config: Some(stack::config("stack.toml")),
        duration: 4.0,
        baseline_duration: 0.0,
        inject_delay_us: delay_us,
        iceoryx_prefix: Some(stack::prefix_of(&stack::unique("latattr"))),
        bin_dir: Some(stack::ensure_binaries()),
        ..Default::default()
    };
    let stop = AtomicBool::new(false);
    latency::measure(&args, &stop)
        .unwrap_or_else(|e| panic!("se3 latency failed: {e:#}"))
        .report
}

#[test]
fn an_injected_controller_delay_shows_in_its_hop_and_end_to_end_only() {
    let base = measure(0.0);
    let slow = measure(500.0);
    let p50 = |r: &latency::LatencyReport, i: usize| r.hops[i].total.p50_us;
    for i in 0..base.hops.len() {
        eprintln!(
            "{:<46} p50 {:8.1} -> {:8.1} µs",
            base.hops[i].name,
            p50(&base, i),
            p50(&slow, i)
        );
    }
    eprintln!(
        "end to end p50 {:.1} -> {:.1} µs",
        base.end_to_end.p50_us, slow.end_to_end.p50_us
    );
    assert!(
        base.ticks > 1500 && slow.ticks > 1500,
        "{} {}",
        base.ticks,
        slow.ticks
    );
    let controller_hop = base
        .hops
        .iter()
        .position(|h| h.name.starts_with("estimator → controller"))
        .expect("the estimate → command hop");
    for i in 0..base.hops.len() {
        let d = p50(&slow, i) - p50(&base, i);
        if i == controller_hop {
            assert!(
                (d - 500.0).abs() < 150.0,
                "{}: +{d:.1} µs",
                base.hops[i].name
            );
        } else {
            assert!(d.abs() < 150.0, "{}: {d:+.1} µs", base.hops[i].name);
        }
    }
    // The delay is compute, not wake-up.
    let c = |r: &latency::LatencyReport| {
        r.hops[controller_hop]
            .compute
            .expect("controller compute")
            .p50_us
    };
    assert!((c(&slow) - c(&base) - 500.0).abs() < 150.0);
    let d = slow.end_to_end.p50_us - base.end_to_end.p50_us;
    assert!((d - 500.0).abs() < 150.0, "end to end: +{d:.1} µs");
    // Nothing went unaccounted.
    for r in [&base, &slow] {
        assert_eq!(r.end_to_end.negative + r.end_to_end.absurd, 0);
        assert_eq!(r.sequence["se3-controller (estimate)"].reordered, 0);
    }
}

/// `--placement` pins every process where it says, and a hybrid wait polls only
/// for an input that comes from another CPU (what each process reports it got).
#[test]
fn the_placement_pins_each_process_and_hybrid_polls_only_across_cpus() {
    let cpus = se3_node::os::allowed_cpus();
    let (first, last) = (cpus[0], cpus[cpus.len() - 1]);
    let run = |placement| {
        let args = LatencyArgs {
            config: Some(stack::config("stack.toml")),
            duration: 2.0,
            baseline_duration: 0.0,
            wait: latency::WaitArg::Hybrid,
            placement,
            iceoryx_prefix: Some(stack::prefix_of(&stack::unique("latplace"))),
            bin_dir: Some(stack::ensure_binaries()),
            ..Default::default()
        };
        latency::measure(&args, &AtomicBool::new(false))
            .unwrap_or_else(|e| panic!("se3 latency failed: {e:#}"))
            .report
    };
    let split = run(latency::PlacementArg::Split);
    eprintln!("{:#?}", split.scheduling);
    assert_eq!(split.placement, "split");
    let sched = |r: &latency::LatencyReport, p: &str| r.scheduling[p].clone();
    assert!(
        sched(&split, "se3-plant").contains(&format!("cpu {first}, wait hybrid (command hybrid)")),
        "{}",
        sched(&split, "se3-plant")
    );
    assert!(sched(&split, "se3-sensors").ends_with(&format!("cpu {last}, wait hybrid")));
    for p in ["se3-estimator", "se3-controller"] {
        assert!(
            sched(&split, p).ends_with(&format!("cpu {last}, wait event")),
            "{p}: {}",
            sched(&split, p)
        );
    }
    // On one CPU nothing polls for an input; only the plant's tick spins its last 150 µs.
    let one = run(latency::PlacementArg::OneCpu);
    for (p, s) in &one.scheduling {
        let wait = if p == "se3-plant" {
            "wait hybrid (command event)"
        } else {
            "wait event"
        };
        assert!(s.ends_with(&format!("cpu {last}, {wait}")), "{p}: {s}");
    }
    assert!(one.cpu_percent.contains_key("se3 (launcher)"));
}
