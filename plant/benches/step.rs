//! `Plant::step` at the paper's 500 Hz period with 4 RKMK4 substeps.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;
use se3_core::{RigidBodyState, Wrench, so3};
use se3_plant::{ActuatorConfig, Plant, PlantConfig};

fn start() -> RigidBodyState {
    RigidBodyState {
        rho: Vector3::new(-1.0, 0.7, 4.0),
        r: so3::exp(&Vector3::new(0.3, -0.5, 1.2)),
        nu: Vector3::new(0.1, -0.8, 0.7),
        omega: Vector3::new(-1.0, 0.3, -2.0),
    }
}

fn bench_step(c: &mut Criterion) {
    let command = Wrench {
        f: 4.6,
        tau: Vector3::new(0.01, -0.02, 0.005),
    };
    let dt = 0.002;
    let cases = [
        ("plant_step_ideal_4_substeps", ActuatorConfig::default()),
        (
            "plant_step_ar_drone_lag_limits_4_substeps",
            ActuatorConfig::ar_drone_2(),
        ),
    ];
    for (name, actuator) in cases {
        let params = PlantConfig {
            actuator,
            ..PlantConfig::default()
        }
        .validate()
        .expect("valid config");
        let mut plant = Plant::new(params, start());
        c.bench_function(name, |b| {
            b.iter(|| {
                // Keep the vehicle near its start so every iteration does the same work.
                if plant.time() > 1.0 {
                    plant = Plant::new(params, start());
                }
                black_box(plant.step(black_box(&command), black_box(dt)))
            })
        });
    }
}

criterion_group!(benches, bench_step);
criterion_main!(benches);
