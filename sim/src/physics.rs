//! The car in rapier: a dynamic rigid body on a flat world seen from above (rapier2d, gravity
//! off), every rail and prop a fixed collider. Each step a kinematic bicycle model with a speed
//! controller turns the steering command into the body's velocity; rapier integrates it and
//! resolves contacts, and any contact with a fixed collider is a crash.
//!
//! rapier 0.31 is the last release whose public types are nalgebra's, the design's maths
//! library; the world is flat, so the 2-D engine does everything needed at a fraction of the
//! cost of the 3-D one.

use crate::geometry::Footprint;
use crate::track::{PropKind, Track};
use rapier2d::prelude::*;

/// The car's fixed parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CarParams {
    pub footprint: Footprint,
    /// Distance between the axles, metres.
    pub wheelbase: f32,
    /// Front-wheel angle at |steer| = 1, radians.
    pub max_steer: f32,
    /// Speed the controller holds, m/s.
    pub target_speed: f32,
    /// Proportional gain of the speed controller, 1/s.
    pub speed_gain: f32,
    /// Largest acceleration or braking, m/s².
    pub max_accel: f32,
}

impl CarParams {
    pub fn new(target_speed: f32, max_steer_deg: f32) -> Self {
        CarParams {
            footprint: Footprint {
                length: 4.5,
                width: 1.8,
            },
            wheelbase: 2.7,
            max_steer: max_steer_deg.to_radians(),
            target_speed,
            speed_gain: 2.0,
            max_accel: 4.0,
        }
    }
}

/// The car's pose on the ground plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub x: f32,
    pub y: f32,
    /// Heading, radians counter-clockwise from +x.
    pub yaw: f32,
}

/// One environment's physical state: rapier's sets, the car's handles and nothing else.
pub struct PhysicsWorld {
    bodies: RigidBodySet,
    colliders: ColliderSet,
    islands: IslandManager,
    broad_phase: DefaultBroadPhase,
    narrow_phase: NarrowPhase,
    impulse_joints: ImpulseJointSet,
    multibody_joints: MultibodyJointSet,
    ccd: CCDSolver,
    pipeline: PhysicsPipeline,
    integration: IntegrationParameters,
    car: RigidBodyHandle,
    car_collider: ColliderHandle,
}

fn rail_colliders(track: &Track, colliders: &mut ColliderSet) {
    for rail in &track.rails {
        let d = rail.side.sign() * (rail.d_inner + rail.thickness / 2.0);
        let mut pts = Vec::new();
        let mut s = rail.s0;
        while s < rail.s1 {
            let p = track.world(s, d);
            pts.push(point![p.x, p.y]);
            s += 1.0;
        }
        let p = track.world(rail.s1, d);
        pts.push(point![p.x, p.y]);
        if pts.len() >= 2 {
            colliders.insert(ColliderBuilder::polyline(pts, None).build());
        }
    }
}

fn prop_colliders(track: &Track, colliders: &mut ColliderSet) {
    for prop in &track.props {
        let shape = match prop.kind {
            PropKind::Building | PropKind::Bush | PropKind::ParkedCar => {
                ColliderBuilder::cuboid(prop.length / 2.0, prop.width / 2.0)
            }
            PropKind::Tree => ColliderBuilder::ball(0.25),
            PropKind::StreetLight | PropKind::Sign => ColliderBuilder::ball(0.1),
            PropKind::Pedestrian => ColliderBuilder::ball(0.25),
        };
        colliders.insert(
            shape
                .translation(vector![prop.pos.x, prop.pos.y])
                .rotation(prop.yaw)
                .build(),
        );
    }
}

impl PhysicsWorld {
    /// A world for `track` with the car at `pose`, moving at `speed` along its heading.
    pub fn new(track: &Track, car: &CarParams, pose: Pose, speed: f32, dt: f32) -> Self {
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        rail_colliders(track, &mut colliders);
        prop_colliders(track, &mut colliders);
        let body = RigidBodyBuilder::dynamic()
            .translation(vector![pose.x, pose.y])
            .rotation(pose.yaw)
            .linvel(vector![pose.yaw.cos(), pose.yaw.sin()] * speed)
            .ccd_enabled(true)
            .build();
        let car_handle = bodies.insert(body);
        let car_collider = colliders.insert_with_parent(
            ColliderBuilder::cuboid(car.footprint.length / 2.0, car.footprint.width / 2.0)
                .density(100.0)
                .friction(0.3),
            car_handle,
            &mut bodies,
        );
        let integration = IntegrationParameters {
            dt,
            ..IntegrationParameters::default()
        };
        PhysicsWorld {
            bodies,
            colliders,
            islands: IslandManager::new(),
            broad_phase: DefaultBroadPhase::new(),
            narrow_phase: NarrowPhase::new(),
            impulse_joints: ImpulseJointSet::new(),
            multibody_joints: MultibodyJointSet::new(),
            ccd: CCDSolver::new(),
            pipeline: PhysicsPipeline::new(),
            integration,
            car: car_handle,
            car_collider,
        }
    }

    /// The car's pose.
    pub fn pose(&self) -> Pose {
        let body = &self.bodies[self.car];
        Pose {
            x: body.translation().x,
            y: body.translation().y,
            yaw: body.rotation().angle(),
        }
    }

    /// The car's speed along its heading, m/s.
    pub fn speed(&self) -> f32 {
        let body = &self.bodies[self.car];
        let yaw = body.rotation().angle();
        body.linvel().dot(&vector![yaw.cos(), yaw.sin()])
    }

    /// Advances one fixed step with front-wheel angle `steer_angle` (radians, positive turns
    /// left); returns whether the car touches a solid object afterwards.
    pub fn step(&mut self, car: &CarParams, steer_angle: f32) -> bool {
        let dt = self.integration.dt;
        let v = self.speed();
        let accel = (car.speed_gain * (car.target_speed - v)).clamp(-car.max_accel, car.max_accel);
        let v = v + accel * dt;
        let yaw_rate = v * steer_angle.tan() / car.wheelbase;
        let body = &mut self.bodies[self.car];
        // Velocity along the mid-step heading: second-order accurate for the bicycle's arc.
        let mid = body.rotation().angle() + yaw_rate * dt / 2.0;
        body.set_linvel(vector![mid.cos(), mid.sin()] * v, true);
        body.set_angvel(yaw_rate, true);
        self.pipeline.step(
            &vector![0.0, 0.0],
            &self.integration,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.impulse_joints,
            &mut self.multibody_joints,
            &mut self.ccd,
            &(),
            &(),
        );
        self.touching()
    }

    /// Whether the car's collider touches (or penetrates) any other collider.
    pub fn touching(&self) -> bool {
        self.narrow_phase
            .contact_pairs_with(self.car_collider)
            .any(|pair| {
                pair.manifolds
                    .iter()
                    .any(|m| m.points.iter().any(|p| p.dist <= 0.005))
            })
    }
}
