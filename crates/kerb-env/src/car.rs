//! The car (spec §4): a hull and four wheels as rapier2d bodies tied by steering joints, and the
//! reference's per-wheel tyre model (engine, brake, slip force inside a friction circle) in f64.
//!
//! Nothing collides: every collider has empty interaction groups and exists only to give its
//! body the reference's mass properties. Which tiles a wheel touches is decided outside (the
//! env's own overlap test) and handed to [`Car::update`] as per-wheel friction limits.

use super::constants::{
    BRAKE_FORCE, CAR_SIZE, DT, ENGINE_POWER, FORCE_GAIN, GAS_RAMP, HULL_DENSITY, HULL_POLYGONS_PX,
    STEER_LIMIT, STEER_MOTOR_TORQUE, WHEEL_DENSITY, WHEEL_MOMENT_OF_INERTIA, WHEEL_POS, WHEEL_R,
    WHEEL_W,
};
use super::render::{CarView, Pose, WheelView};
use super::tiles::Convex;
use rapier2d::prelude::*;

/// The speed cap Box2D imposes through `b2_maxTranslation` (2 units per 1/50 s step).
pub(crate) const MAX_SPEED: f64 = 100.0;
/// Steering motor gain: rad/s of motor speed per rad of steering error.
const STEER_GAIN: f64 = 50.0;
/// Steering motor speed limit (rad/s).
const STEER_MAX_SPEED: f64 = 3.0;
/// Brake values from here on lock the wheels.
const BRAKE_LOCK: f64 = 0.9;
/// Engine soft start: the constant-power model divides by (|ω| + this).
const ENGINE_SOFT_START: f64 = 5.0;
/// Motor damping: large enough that the velocity motor is a hard constraint bounded only by
/// its torque, as Box2D's motor.
const MOTOR_DAMPING: f32 = 1.0e6;
/// Substeps of rapier's solver. Box2D runs 180 velocity iterations; rapier's soft TGS solver
/// converges with far fewer (see docs/PHYSICS.md for the tuning).
const SOLVER_SUBSTEPS: usize = 8;

/// Where the wheels are created at reset.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WheelPlacement {
    /// The reference's quirk (spec §4.1): wheels at the anchor offsets NOT rotated by the start
    /// angle; the joints pull them into place during the reset step.
    #[default]
    Reference,
    /// Wheels at their rotated anchors, so the car starts at rest (a deliberate deviation).
    Rotated,
}

/// Per-wheel state that is not rigid-body state (spec §4.1).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct WheelState {
    /// Engine throttle, rear wheels only, ramped by at most 0.1 per step.
    pub gas: f64,
    /// Brake input (≥ 0.9 locks the wheel).
    pub brake: f64,
    /// Steering target angle (rad) for the joint motor.
    pub steer: f64,
    /// Spin rate (rad/s).
    pub omega: f64,
    /// Rolling phase (rad), for drawing.
    pub phase: f64,
}

/// Mass properties of one body, for the unit tests' checks against the reference (spec §1.2).
#[cfg(test)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct MassInfo {
    /// Mass.
    pub mass: f64,
    /// Centre of mass in the body frame.
    pub local_com: [f64; 2],
    /// Rotational inertia about the centre of mass.
    pub inertia: f64,
}

/// The car's rapier world: its own bodies, joints and solver state.
struct World {
    pipeline: PhysicsPipeline,
    params: IntegrationParameters,
    islands: IslandManager,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    bodies: RigidBodySet,
    colliders: ColliderSet,
    joints: ImpulseJointSet,
    multibody_joints: MultibodyJointSet,
    soft_bodies: SoftBodySet,
    ccd: CCDSolver,
}

impl World {
    fn new() -> World {
        let mut params = IntegrationParameters {
            dt: DT as f32,
            num_solver_iterations: SOLVER_SUBSTEPS,
            warmstart_joints: true,
            ..IntegrationParameters::default()
        };
        // Box2D's b2_maxTranslation: the speed is clamped before positions are integrated.
        params.normalized_max_linear_velocity = MAX_SPEED as f32;
        World {
            pipeline: PhysicsPipeline::new(),
            params,
            islands: IslandManager::new(),
            broad_phase: BroadPhaseBvh::new(),
            narrow_phase: NarrowPhase::new(),
            bodies: RigidBodySet::new(),
            colliders: ColliderSet::new(),
            joints: ImpulseJointSet::new(),
            multibody_joints: MultibodyJointSet::new(),
            soft_bodies: SoftBodySet::new(),
            ccd: CCDSolver::new(),
        }
    }

    /// Adds a dynamic body with the mass properties of `shapes` but no colliders: the car
    /// never collides (the reference's shapes only give it mass), and without colliders
    /// rapier's broad and narrow phases have nothing to do each step.
    fn add_body(
        &mut self,
        x: f64,
        y: f64,
        angle: f64,
        shapes: Vec<ColliderBuilder>,
    ) -> RigidBodyHandle {
        let mass = shapes
            .into_iter()
            .fold(MassProperties::default(), |sum, shape| {
                sum + shape.build().mass_properties()
            });
        let body = RigidBodyBuilder::dynamic()
            .translation(Vector::new(x as f32, y as f32))
            .rotation(angle as f32)
            .additional_mass_properties(mass)
            .can_sleep(false)
            .build();
        let handle = self.bodies.insert(body);
        // Rapier folds the additional mass in at the first step; do it now so the mass
        // reads right before any step.
        self.bodies[handle].recompute_mass_properties_from_colliders(&self.colliders);
        handle
    }

    fn step(&mut self) {
        self.pipeline.step(
            Vector::ZERO,
            &self.params,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.joints,
            &mut self.multibody_joints,
            &mut self.soft_bodies,
            &mut self.ccd,
            &(),
            &(),
        );
    }
}

/// The hull's four convex polygons in units (hull frame).
pub(crate) fn hull_polygons() -> [Vec<[f64; 2]>; 4] {
    HULL_POLYGONS_PX.map(|poly| {
        poly.iter()
            .map(|&[x, y]| [x * CAR_SIZE, y * CAR_SIZE])
            .collect()
    })
}

/// The wheel box corners in the wheel frame, counter-clockwise.
pub(crate) const WHEEL_BOX: [[f64; 2]; 4] = [
    [-WHEEL_W, -WHEEL_R],
    [WHEEL_W, -WHEEL_R],
    [WHEEL_W, WHEEL_R],
    [-WHEEL_W, WHEEL_R],
];

fn hull_shapes() -> Vec<ColliderBuilder> {
    hull_polygons()
        .iter()
        .map(|poly| {
            let points: Vec<Vector> = poly
                .iter()
                .map(|&[x, y]| Vector::new(x as f32, y as f32))
                .collect();
            ColliderBuilder::convex_hull(&points)
                .expect("the hull polygons are fixed, convex and non-degenerate")
                .density(HULL_DENSITY as f32)
        })
        .collect()
}

fn steering_joint(anchor: [f64; 2]) -> RevoluteJointBuilder {
    RevoluteJointBuilder::new()
        .local_anchor1(Vector::new(anchor[0] as f32, anchor[1] as f32))
        .local_anchor2(Vector::ZERO)
        .limits([-STEER_LIMIT as f32, STEER_LIMIT as f32])
        .motor_model(MotorModel::ForceBased)
        .motor_velocity(0.0, MOTOR_DAMPING)
        .motor_max_force(STEER_MOTOR_TORQUE as f32)
        .contacts_enabled(false)
}

/// Rotates a body-frame vector into the world.
fn rotate(angle_cos: f64, angle_sin: f64, [x, y]: [f64; 2]) -> [f64; 2] {
    [angle_cos * x - angle_sin * y, angle_sin * x + angle_cos * y]
}

/// The car: rapier bodies plus the reference's wheel model.
pub(crate) struct Car {
    world: World,
    hull: RigidBodyHandle,
    wheels: [RigidBodyHandle; 4],
    joints: [ImpulseJointHandle; 4],
    state: [WheelState; 4],
    /// The hull polygons in the hull frame, counter-clockwise, for overlap tests.
    hull_local: [Convex; 4],
}

impl Car {
    /// Builds the car with its hull origin at (x, y), heading `angle` (0 = nose towards +y).
    pub(crate) fn new(x: f64, y: f64, angle: f64, placement: WheelPlacement) -> Car {
        let mut world = World::new();
        let hull = world.add_body(x, y, angle, hull_shapes());
        let (c, s) = (angle.cos(), angle.sin());
        let mut joints = Vec::with_capacity(4);
        let wheels = WHEEL_POS.map(|anchor| {
            let offset = match placement {
                WheelPlacement::Reference => anchor,
                WheelPlacement::Rotated => rotate(c, s, anchor),
            };
            let shape = ColliderBuilder::cuboid(WHEEL_W as f32, WHEEL_R as f32)
                .density(WHEEL_DENSITY as f32);
            let wheel = world.add_body(x + offset[0], y + offset[1], angle, vec![shape]);
            joints.push(
                world
                    .joints
                    .insert(hull, wheel, steering_joint(anchor), true),
            );
            wheel
        });
        Car {
            world,
            hull,
            wheels,
            joints: joints.try_into().expect("one joint per wheel"),
            state: [WheelState::default(); 4],
            hull_local: hull_polygons().map(|poly| Convex::hull(&poly)),
        }
    }

    /// Maps body-frame points of `handle` into the world.
    fn to_world(&self, handle: RigidBodyHandle) -> impl Fn([f64; 2]) -> [f64; 2] {
        let body = &self.world.bodies[handle];
        let (rot, t) = (body.rotation(), body.translation());
        let (c, s) = (f64::from(rot.cos()), f64::from(rot.sin()));
        let (tx, ty) = (f64::from(t.x), f64::from(t.y));
        move |p| {
            let [x, y] = rotate(c, s, p);
            [x + tx, y + ty]
        }
    }

    /// The hull's four polygons at its current pose.
    pub(crate) fn hull_parts_world(&self) -> [Convex; 4] {
        let f = self.to_world(self.hull);
        self.hull_local.map(|poly| poly.map(&f))
    }

    /// Wheel i's box at its current pose, counter-clockwise.
    pub(crate) fn wheel_world(&self, i: usize) -> [[f64; 2]; 4] {
        WHEEL_BOX.map(self.to_world(self.wheels[i]))
    }

    /// Sets the steering target of the front wheels (spec §4.2; the env passes −steer).
    pub(crate) fn steer(&mut self, target: f64) {
        self.state[0].steer = target;
        self.state[1].steer = target;
    }

    /// Opens the throttle of the rear wheels towards `gas` (clipped to [0, 1]), rising by at
    /// most 0.1 per call and dropping at once.
    pub(crate) fn gas(&mut self, gas: f64) {
        let gas = gas.clamp(0.0, 1.0);
        for wheel in &mut self.state[2..] {
            wheel.gas += (gas - wheel.gas).min(GAS_RAMP);
        }
    }

    /// Sets every wheel's brake.
    pub(crate) fn brake(&mut self, brake: f64) {
        for wheel in &mut self.state {
            wheel.brake = brake;
        }
    }

    /// The per-wheel scalar state (for the unit tests).
    #[cfg(test)]
    fn wheel_states(&self) -> &[WheelState; 4] {
        &self.state
    }

    /// One car update (spec §4.3): steering motors, engine, brake and tyre forces, given each
    /// wheel's friction limit (400 on road, 240 on grass). Forces replace last step's.
    pub(crate) fn update(&mut self, friction_limits: [f64; 4]) {
        let hull_rot = *self.world.bodies[self.hull].rotation();
        for (i, &friction_limit) in friction_limits.iter().enumerate() {
            let wheel = &self.world.bodies[self.wheels[i]];
            let rot = *wheel.rotation();
            let v = wheel.linvel();
            let joint_angle = f64::from((hull_rot.inverse() * rot).angle());
            let steer_error = self.state[i].steer - joint_angle;
            let motor_speed =
                steer_error.signum() * (STEER_GAIN * steer_error.abs()).min(STEER_MAX_SPEED);
            let motor_speed = if steer_error == 0.0 { 0.0 } else { motor_speed };
            if let Some(joint) = self.world.joints.get_mut(self.joints[i], true) {
                joint
                    .data
                    .set_motor_velocity(JointAxis::AngX, motor_speed as f32, MOTOR_DAMPING);
            }
            let (c, s) = (f64::from(rot.cos()), f64::from(rot.sin()));
            let forward = rotate(c, s, [0.0, 1.0]);
            let side = rotate(c, s, [1.0, 0.0]);
            let v = [f64::from(v.x), f64::from(v.y)];
            let force = tyre_force(&mut self.state[i], friction_limit, forward, side, v);
            let body = &mut self.world.bodies[self.wheels[i]];
            body.reset_forces(false);
            body.add_force(Vector::new(force[0] as f32, force[1] as f32), true);
        }
    }

    /// Advances the rapier world by one 1/50 s step.
    pub(crate) fn step_physics(&mut self) {
        self.world.step();
    }

    fn pose(&self, handle: RigidBodyHandle) -> Pose {
        let body = &self.world.bodies[handle];
        let t = body.translation();
        Pose {
            x: f64::from(t.x),
            y: f64::from(t.y),
            angle: f64::from(body.rotation().angle()),
        }
    }

    /// The hull body's origin and angle.
    pub(crate) fn hull_pose(&self) -> Pose {
        self.pose(self.hull)
    }

    /// Wheel i's pose.
    pub(crate) fn wheel_pose(&self, i: usize) -> Pose {
        self.pose(self.wheels[i])
    }

    /// |hull linear velocity|.
    pub(crate) fn speed(&self) -> f64 {
        f64::from(self.world.bodies[self.hull].linvel().length())
    }

    /// Front-left wheel's steering joint angle (wheel angle − hull angle).
    pub(crate) fn steering_angle(&self) -> f64 {
        let hull = self.world.bodies[self.hull].rotation();
        let wheel = self.world.bodies[self.wheels[0]].rotation();
        f64::from((hull.inverse() * *wheel).angle())
    }

    /// What the renderer needs to draw the car and its indicator bars.
    pub(crate) fn view(&self) -> CarView {
        let hull = &self.world.bodies[self.hull];
        CarView {
            hull: self.hull_pose(),
            wheels: std::array::from_fn(|i| WheelView {
                pose: self.wheel_pose(i),
                phase: self.state[i].phase,
                omega: self.state[i].omega,
            }),
            speed: self.speed(),
            angular_velocity: f64::from(hull.angvel()),
            steering_angle: self.steering_angle(),
        }
    }

    /// Mass properties of the hull and of wheel 0, as rapier computed them from the densities
    /// (for the unit tests).
    #[cfg(test)]
    fn mass_info(&self) -> (MassInfo, MassInfo) {
        let info = |handle: RigidBodyHandle| {
            let props = &self.world.bodies[handle].mass_properties().local_mprops;
            MassInfo {
                mass: f64::from(props.mass()),
                local_com: [f64::from(props.local_com.x), f64::from(props.local_com.y)],
                inertia: f64::from(props.principal_inertia()),
            }
        };
        (info(self.hull), info(self.wheels[0]))
    }

    /// Moves the whole car rigidly by (dx, dy) and gives every body the velocity `v`; for tests
    /// that need the car somewhere specific (the unit tests, and the `test-hooks` feature).
    #[cfg(any(test, feature = "test-hooks"))]
    pub(crate) fn teleport(&mut self, dx: f64, dy: f64, v: [f64; 2]) {
        let handles = std::iter::once(self.hull).chain(self.wheels);
        for handle in handles {
            let body = &mut self.world.bodies[handle];
            let t = body.translation();
            body.set_translation(Vector::new(t.x + dx as f32, t.y + dy as f32), true);
            body.set_linvel(Vector::new(v[0] as f32, v[1] as f32), true);
        }
    }
}

/// Spec §4.3 steps 4–11 for one wheel: spins the wheel, returns the world force on it.
fn tyre_force(
    wheel: &mut WheelState,
    friction_limit: f64,
    forward: [f64; 2],
    side: [f64; 2],
    v: [f64; 2],
) -> [f64; 2] {
    let vf = forward[0] * v[0] + forward[1] * v[1];
    let vs = side[0] * v[0] + side[1] * v[1];
    wheel.omega += DT * ENGINE_POWER * wheel.gas
        / WHEEL_MOMENT_OF_INERTIA
        / (wheel.omega.abs() + ENGINE_SOFT_START);
    if wheel.brake >= BRAKE_LOCK {
        wheel.omega = 0.0;
    } else if wheel.brake > 0.0 {
        let cut = (BRAKE_FORCE * wheel.brake).min(wheel.omega.abs());
        wheel.omega -= wheel.omega.signum() * cut;
    }
    wheel.phase += wheel.omega * DT;
    let vr = wheel.omega * WHEEL_R;
    let mut f_force = (vr - vf) * FORCE_GAIN;
    let mut p_force = -vs * FORCE_GAIN;
    let force = (f_force * f_force + p_force * p_force).sqrt();
    if force > friction_limit {
        f_force = f_force / force * friction_limit;
        p_force = p_force / force * friction_limit;
    }
    wheel.omega -= DT * f_force * WHEEL_R / WHEEL_MOMENT_OF_INERTIA;
    [
        p_force * side[0] + f_force * forward[0],
        p_force * side[1] + f_force * forward[1],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn mass_properties_match_box2d() {
        let car = Car::new(0.0, 0.0, 0.0, WheelPlacement::Rotated);
        let (hull, wheel) = car.mass_info();
        assert!(close(hull.mass, 7.06, 1e-4), "{hull:?}");
        assert!(close(hull.local_com[0], 0.0, 1e-5), "{hull:?}");
        assert!(close(hull.local_com[1], -0.0825309, 1e-5), "{hull:?}");
        assert!(close(hull.inertia, 18.21228, 1e-3), "{hull:?}");
        assert!(close(wheel.mass, 0.06048, 1e-6), "{wheel:?}");
        assert!(close(wheel.inertia, 0.0074592, 1e-6), "{wheel:?}");
        assert!(close(hull.mass + 4.0 * wheel.mass, 7.30192, 1e-4));
    }

    #[test]
    fn gas_ramps_up_and_drops_at_once() {
        let mut car = Car::new(0.0, 0.0, 0.0, WheelPlacement::Rotated);
        car.gas(1.0);
        car.gas(1.0);
        assert!(close(car.wheel_states()[2].gas, 0.2, 1e-12));
        assert_eq!(car.wheel_states()[0].gas, 0.0);
        // Dropping is gas += (target − gas) as in the reference, so it lands within rounding.
        car.gas(0.05);
        assert!(close(car.wheel_states()[3].gas, 0.05, 1e-15));
    }

    #[test]
    fn slip_force_is_clipped_to_the_friction_circle() {
        let mut wheel = WheelState {
            omega: 100.0,
            ..WheelState::default()
        };
        let f = tyre_force(&mut wheel, 400.0, [0.0, 1.0], [1.0, 0.0], [3.0, 0.0]);
        assert!(close(f[0].hypot(f[1]), 400.0, 1e-9));
        // The reaction slows the spin by dt·F_f·r/I.
        assert!(wheel.omega < 100.0);
    }

    #[test]
    fn brake_locks_from_point_nine() {
        let mut wheel = WheelState {
            omega: 40.0,
            brake: 0.9,
            ..WheelState::default()
        };
        tyre_force(&mut wheel, 400.0, [0.0, 1.0], [1.0, 0.0], [0.0, 0.0]);
        assert_eq!(wheel.omega, 0.0);
        let mut wheel = WheelState {
            omega: 40.0,
            brake: 0.8,
            ..WheelState::default()
        };
        // Rolling without slip (vr = 40·0.54 = 21.6): the brake takes 12 rad/s off, and the
        // slip that creates pulls the spin back up only partly.
        tyre_force(&mut wheel, 400.0, [0.0, 1.0], [1.0, 0.0], [0.0, 21.6]);
        assert!(wheel.omega > 28.0 && wheel.omega < 40.0, "{}", wheel.omega);
    }

    #[test]
    fn full_steer_reaches_the_limit_and_holds_it() {
        let mut car = Car::new(0.0, 0.0, 0.3, WheelPlacement::Rotated);
        car.steer(-1.0);
        let mut angles = Vec::new();
        for _ in 0..12 {
            car.update([400.0; 4]);
            car.step_physics();
            angles.push(car.steering_angle());
        }
        assert!(close(angles[0], -0.06, 0.01), "{angles:?}");
        let last = *angles.last().unwrap();
        assert!(last < -0.38 && last > -0.43, "{angles:?}");
    }

    #[test]
    fn hull_speed_is_capped() {
        let mut car = Car::new(0.0, 0.0, 0.0, WheelPlacement::Rotated);
        car.teleport(0.0, 0.0, [0.0, 150.0]);
        car.update([400.0; 4]);
        car.step_physics();
        assert!(car.speed() <= MAX_SPEED + 1e-3, "{}", car.speed());
    }
}
