//! The visualisation channels, in Foxglove's well-known schemas.
//!
//! Frames: `world` is the viewer's root, ENU (z up); `ned` is the stack's
//! world frame, fixed under `world` by the rotation that maps NED to ENU
//! (`x_e = y_n, y_e = x_n, z_e = −z_n`: 180° about `(1, 1, 0)/√2`); `body`
//! (truth) and `body_estimate` hang under `ned` with the vehicle's position
//! and attitude as the stack has them (FRD body). Every truth and estimate
//! publishes its transform on `/tf` and its pose (at 100 Hz); the scene carries the
//! reference path (a line strip over the whole run), the vehicle (an X frame
//! locked to `body`, its forward arrow, and a ghost on `body_estimate`) and
//! the reference point; `/se3/tracking` has the errors of Fig. 1 and 2.

use std::f64::consts::FRAC_1_SQRT_2;

use foxglove::schemas::{
    ArrowPrimitive, Color, CubePrimitive, FrameTransform, FrameTransforms, LinePrimitive, Point3,
    Pose, PoseInFrame, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, Timestamp, Vector3,
    line_primitive,
};
use nalgebra::Vector3 as V3;
use se3_core::msg::{self, ActuatorCommand, StateEstimate, VehicleTruth};
use se3_core::so3;
use se3_core::topics::Topic;

use super::channels::Channels;
use super::schema;
use crate::scenario::Scenario;
use crate::sim::Loop;

/// The viewer's root frame (ENU).
pub const FRAME_WORLD: &str = "world";
/// The stack's world frame (NED).
pub const FRAME_NED: &str = "ned";
/// The vehicle's true body frame (FRD).
pub const FRAME_BODY: &str = "body";
/// The estimated body frame (FRD).
pub const FRAME_BODY_ESTIMATE: &str = "body_estimate";

/// The rotation of `ned` in `world` (ENU): `R = [[0,1,0],[1,0,0],[0,0,−1]]`.
pub fn ned_in_enu() -> Quaternion {
    Quaternion {
        x: FRAC_1_SQRT_2,
        y: FRAC_1_SQRT_2,
        z: 0.0,
        w: 0.0,
    }
}

/// A NED vector in ENU coordinates.
pub fn ned_to_enu(v: [f64; 3]) -> [f64; 3] {
    [v[1], v[0], -v[2]]
}

fn stamp(ns: u64) -> Timestamp {
    Timestamp::new(
        (ns / 1_000_000_000).min(u64::from(u32::MAX)) as u32,
        (ns % 1_000_000_000) as u32,
    )
}

fn v3(v: msg::Vec3) -> Vector3 {
    Vector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn q(q: msg::Quaternion) -> Quaternion {
    Quaternion {
        x: q.x,
        y: q.y,
        z: q.z,
        w: q.w,
    }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

fn pose_at(x: f64, y: f64, z: f64, yaw: f64) -> Option<Pose> {
    let (s, c) = (0.5 * yaw).sin_cos();
    Some(Pose {
        position: Some(Vector3 { x, y, z }),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: s,
            w: c,
        }),
    })
}

/// The transforms of one frame under `ned` (plus the fixed `world → ned`).
fn transforms(child: &str, p: msg::Vec3, r: msg::Quaternion, t_ns: u64) -> FrameTransforms {
    FrameTransforms {
        transforms: vec![
            FrameTransform {
                timestamp: Some(stamp(t_ns)),
                parent_frame_id: FRAME_WORLD.to_string(),
                child_frame_id: FRAME_NED.to_string(),
                translation: Some(Vector3 {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                }),
                rotation: Some(ned_in_enu()),
            },
            FrameTransform {
                timestamp: Some(stamp(t_ns)),
                parent_frame_id: FRAME_NED.to_string(),
                child_frame_id: child.to_string(),
                translation: Some(v3(p)),
                rotation: Some(q(r)),
            },
        ],
    }
}

fn pose_in(frame: &str, p: msg::Vec3, r: msg::Quaternion, t_ns: u64) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(stamp(t_ns)),
        frame_id: frame.to_string(),
        pose: Some(Pose {
            position: Some(v3(p)),
            orientation: Some(q(r)),
        }),
    }
}

/// The vehicle drawn in `frame` (an X quad, 0.45 m across, nose along body x).
fn vehicle_entity(id: &str, frame: &str, alpha: f64, t_ns: u64) -> SceneEntity {
    let arm = |yaw: f64| CubePrimitive {
        pose: pose_at(0.0, 0.0, 0.0, yaw),
        size: Some(Vector3 {
            x: 0.45,
            y: 0.025,
            z: 0.015,
        }),
        color: color(0.2, 0.2, 0.25, alpha),
    };
    let rotor = |x: f64, y: f64| SpherePrimitive {
        pose: pose_at(x, y, -0.02, 0.0),
        size: Some(Vector3 {
            x: 0.12,
            y: 0.12,
            z: 0.01,
        }),
        color: color(0.3, 0.6, 1.0, 0.6 * alpha),
    };
    let d = 0.225 * FRAC_1_SQRT_2;
    SceneEntity {
        timestamp: Some(stamp(t_ns)),
        frame_id: frame.to_string(),
        id: id.to_string(),
        frame_locked: true,
        cubes: vec![
            arm(std::f64::consts::FRAC_PI_4),
            arm(-std::f64::consts::FRAC_PI_4),
            CubePrimitive {
                pose: pose_at(0.0, 0.0, 0.0, 0.0),
                size: Some(Vector3 {
                    x: 0.1,
                    y: 0.1,
                    z: 0.05,
                }),
                color: color(0.9, 0.9, 0.9, alpha),
            },
        ],
        spheres: vec![rotor(d, d), rotor(-d, d), rotor(d, -d), rotor(-d, -d)],
        arrows: vec![ArrowPrimitive {
            pose: pose_at(0.0, 0.0, 0.0, 0.0),
            shaft_length: 0.25,
            shaft_diameter: 0.015,
            head_length: 0.06,
            head_diameter: 0.04,
            color: color(1.0, 0.2, 0.2, alpha),
        }],
        ..Default::default()
    }
}

/// The truth, estimate and command of each tick, kept until the tick's
/// command meets its truth. The recorder drains one topic after another, so a
/// tick's truth can come a whole queue ahead of its command (in lockstep up to
/// `RECORDER_WINDOW_TICKS`, in realtime whatever piled up while the recorder
/// was not scheduled): the rings are as long as a stream's queue.
struct TickJoin {
    truths: Vec<Option<VehicleTruth>>,
    estimates: Vec<Option<StateEstimate>>,
    /// Commands whose truth had not arrived yet, with their log time.
    commands: Vec<Option<(ActuatorCommand, u64)>>,
}

impl TickJoin {
    fn new() -> Self {
        let ring = Topic::Truth.qos().max_buffer_size;
        Self {
            truths: vec![None; ring],
            estimates: vec![None; ring],
            commands: vec![None; ring],
        }
    }

    fn slot(&self, tick: u64) -> usize {
        (tick % self.truths.len() as u64) as usize
    }

    /// Stores a truth; returns the command of its tick if that came first.
    fn truth(&mut self, m: &VehicleTruth) -> Option<(ActuatorCommand, u64)> {
        let i = self.slot(m.header.tick);
        self.truths[i] = Some(*m);
        self.commands[i]
            .take()
            .filter(|(c, _)| c.header.tick == m.header.tick)
    }

    fn estimate(&mut self, m: &StateEstimate) {
        let i = self.slot(m.header.tick);
        self.estimates[i] = Some(*m);
    }

    /// The command's truth if it is here; otherwise keeps the command for it.
    fn command(&mut self, m: &ActuatorCommand, t_ns: u64) -> Option<VehicleTruth> {
        let truth = self.truth_of(m.header.tick);
        if truth.is_none() {
            let i = self.slot(m.header.tick);
            self.commands[i] = Some((*m, t_ns));
        }
        truth
    }

    fn truth_of(&self, tick: u64) -> Option<VehicleTruth> {
        self.truths[self.slot(tick)].filter(|t| t.header.tick == tick)
    }

    fn estimate_of(&self, tick: u64) -> Option<StateEstimate> {
        self.estimates[self.slot(tick)].filter(|e| e.header.tick == tick)
    }
}

/// Builds the visualisation messages from the stack's.
pub struct Viz {
    reference: Option<Loop>,
    path: Vec<Point3>,
    ticks: TickJoin,
    /// Ticks between transforms and poses (100 Hz).
    pose_every: u64,
    /// Tick of the last scene with the path and vehicles.
    last_scene_tick: Option<u64>,
    /// Ticks between scene refreshes (1 s) and reference-point updates (25 Hz).
    scene_every: u64,
    point_every: u64,
}

impl Viz {
    pub fn new(scenario: Option<&Scenario>) -> Self {
        let reference = scenario.and_then(|s| match Loop::new(s) {
            Ok(l) => Some(l),
            Err(e) => {
                tracing::warn!("the recording has no reference path: {e}");
                None
            }
        });
        let mut path = Vec::new();
        let mut rate = 500.0;
        if let (Some(lp), Some(s)) = (&reference, scenario) {
            rate = 1.0 / lp.dt;
            let duration = s.sim.duration_s;
            let step = (duration / 2000.0).max(0.05);
            let n = (duration / step).ceil() as usize;
            for i in 0..=n {
                let t = (i as f64 * step).min(duration);
                if let Ok(r) = lp.reference(t) {
                    let p = r.rho_r[0];
                    path.push(Point3 {
                        x: p.x,
                        y: p.y,
                        z: p.z,
                    });
                }
            }
        }
        Self {
            reference,
            path,
            ticks: TickJoin::new(),
            pose_every: ((rate / 100.0) as u64).max(1),
            last_scene_tick: None,
            scene_every: (rate as u64).max(1),
            point_every: ((rate / 25.0) as u64).max(1),
        }
    }

    fn scene(&self, t_ns: u64) -> SceneUpdate {
        let mut entities = vec![
            vehicle_entity("vehicle", FRAME_BODY, 1.0, t_ns),
            vehicle_entity("vehicle_estimate", FRAME_BODY_ESTIMATE, 0.3, t_ns),
        ];
        if !self.path.is_empty() {
            entities.push(SceneEntity {
                timestamp: Some(stamp(t_ns)),
                frame_id: FRAME_NED.to_string(),
                id: "reference_path".to_string(),
                lines: vec![LinePrimitive {
                    r#type: line_primitive::Type::LineStrip as i32,
                    thickness: 0.02,
                    points: self.path.clone(),
                    color: color(0.1, 0.8, 0.3, 0.9),
                    ..Default::default()
                }],
                ..Default::default()
            });
        }
        SceneUpdate {
            entities,
            ..Default::default()
        }
    }

    pub(super) fn on_truth(&mut self, m: &VehicleTruth, t_ns: u64, ch: &Channels) {
        let k = m.header.tick;
        if let Some((c, at)) = self.ticks.truth(m) {
            self.tracking(&c, m, at, ch);
        }
        if k.is_multiple_of(self.pose_every) {
            ch.tf.log_with_time(
                &transforms(FRAME_BODY, m.position_m, m.attitude, t_ns),
                t_ns,
            );
            ch.pose_truth
                .log_with_time(&pose_in(FRAME_NED, m.position_m, m.attitude, t_ns), t_ns);
        }
        if self
            .last_scene_tick
            .is_none_or(|l| k < l || k - l >= self.scene_every)
        {
            self.last_scene_tick = Some(k);
            ch.scene.log_with_time(&self.scene(t_ns), t_ns);
        }
        if k.is_multiple_of(self.point_every)
            && let Some(r) = self
                .reference
                .as_ref()
                .and_then(|lp| lp.reference(k as f64 * lp.dt).ok())
        {
            let p = r.rho_r[0];
            let point = SceneEntity {
                timestamp: Some(stamp(t_ns)),
                frame_id: FRAME_NED.to_string(),
                id: "reference_point".to_string(),
                spheres: vec![SpherePrimitive {
                    pose: pose_at(p.x, p.y, p.z, 0.0),
                    size: Some(Vector3 {
                        x: 0.08,
                        y: 0.08,
                        z: 0.08,
                    }),
                    color: color(0.1, 0.9, 0.3, 1.0),
                }],
                ..Default::default()
            };
            ch.scene.log_with_time(
                &SceneUpdate {
                    entities: vec![point],
                    ..Default::default()
                },
                t_ns,
            );
        }
    }

    pub(super) fn on_estimate(&mut self, m: &StateEstimate, t_ns: u64, ch: &Channels) {
        self.ticks.estimate(m);
        if m.header.tick.is_multiple_of(self.pose_every) {
            ch.tf.log_with_time(
                &transforms(FRAME_BODY_ESTIMATE, m.position_m, m.attitude, t_ns),
                t_ns,
            );
            ch.pose_estimate
                .log_with_time(&pose_in(FRAME_NED, m.position_m, m.attitude, t_ns), t_ns);
        }
    }

    /// The tracking errors of the command's tick (needs its truth and the reference).
    pub(super) fn on_command(&mut self, m: &ActuatorCommand, t_ns: u64, ch: &Channels) {
        if let Some(truth) = self.ticks.command(m, t_ns) {
            self.tracking(m, &truth, t_ns, ch);
        }
    }

    /// The tracking errors of the command `m` of the tick of `truth`.
    fn tracking(&self, m: &ActuatorCommand, truth: &VehicleTruth, t_ns: u64, ch: &Channels) {
        let k = m.header.tick;
        let Some(lp) = &self.reference else { return };
        let t = k as f64 * lp.dt;
        let Ok(r) = lp.reference(t) else { return };
        let x = truth.state();
        let e = r.rho_r[0] - x.rho;
        let estimate_error_m = self
            .ticks
            .estimate_of(k)
            .map_or(f64::NAN, |est| (V3::from(est.position_m) - x.rho).norm());
        let tracking = schema::Tracking {
            tick: k,
            t_s: t,
            position_error_m: e.into(),
            position_error_norm_m: e.norm(),
            reference_m: r.rho_r[0].into(),
            att_err_rad: m.attitude_error_rad,
            att_ref_err_rad: so3::angle(&(r.r_r.transpose() * x.r)),
            eps: crate::metrics::epsilon(&x, &r.rho_r[0], &r.r_r, &r.nu_r, &r.omega_r),
            estimate_error_m,
        };
        ch.tracking.log_with_time(&tracking, t_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Quaternion as NQ, UnitQuaternion};

    fn header(tick: u64) -> msg::Header {
        msg::Header {
            tick,
            ..Default::default()
        }
    }

    /// Joins `n` ticks whose truths and estimates all come before their commands.
    fn joined_after_a_backlog(n: u64) -> u64 {
        let mut join = TickJoin::new();
        for k in 0..n {
            let t = VehicleTruth {
                header: header(k),
                ..Default::default()
            };
            assert!(join.truth(&t).is_none());
            join.estimate(&StateEstimate {
                header: header(k),
                ..Default::default()
            });
        }
        (0..n)
            .filter(|&k| {
                let c = ActuatorCommand {
                    header: header(k),
                    ..Default::default()
                };
                join.command(&c, k).is_some() && join.estimate_of(k).is_some()
            })
            .count() as u64
    }

    #[test]
    fn every_command_meets_its_truth_and_estimate_after_a_lockstep_window_of_backlog() {
        let window = msg::RECORDER_WINDOW_TICKS + 600;
        assert_eq!(joined_after_a_backlog(window), window);
    }

    #[test]
    fn a_command_that_comes_before_its_truth_is_joined_when_the_truth_arrives() {
        let mut join = TickJoin::new();
        let c = ActuatorCommand {
            header: header(7),
            ..Default::default()
        };
        assert!(join.command(&c, 123).is_none());
        let other = VehicleTruth {
            header: header(8),
            ..Default::default()
        };
        assert!(join.truth(&other).is_none());
        let t = VehicleTruth {
            header: header(7),
            ..Default::default()
        };
        let (joined, at) = join.truth(&t).expect("the waiting command");
        assert_eq!((joined.header.tick, at), (7, 123));
        // Joined once only.
        assert!(join.truth(&t).is_none());
    }

    #[test]
    fn a_tick_a_whole_ring_old_is_not_mistaken_for_the_current_one() {
        let mut join = TickJoin::new();
        let ring = join.truths.len() as u64;
        join.truth(&VehicleTruth {
            header: header(3),
            ..Default::default()
        });
        assert!(join.truth_of(3).is_some());
        assert!(join.truth_of(3 + ring).is_none());
    }

    #[test]
    fn the_fixed_frame_maps_ned_down_to_enu_down_and_north_to_enu_north() {
        let r = ned_in_enu();
        let uq = UnitQuaternion::from_quaternion(NQ::new(r.w, r.x, r.y, r.z));
        let down_ned = V3::new(0.0, 0.0, 1.0);
        let north_ned = V3::new(1.0, 0.0, 0.0);
        let east_ned = V3::new(0.0, 1.0, 0.0);
        for v in [down_ned, north_ned, east_ned] {
            let by_quaternion = uq * v;
            let by_map = ned_to_enu([v.x, v.y, v.z]);
            for i in 0..3 {
                assert!((by_quaternion[i] - by_map[i]).abs() < 1e-15, "{v:?}");
            }
        }
        // Down is −z (up is +z) in ENU.
        assert!(((uq * down_ned).z + 1.0).abs() < 1e-15);
    }
}
