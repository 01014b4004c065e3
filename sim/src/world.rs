//! The physical world: a table, the task's objects, distractors and a kinematic gripper,
//! simulated with rapier.
//!
//! The end effector is position-controlled, as the WidowX's is: each control step moves it to
//! the commanded pose over `substeps` physics steps, pushing whatever it touches. Grasping is a
//! rule rather than friction, because a rule is what makes the outcome deterministic and
//! explainable: when the fingers close, the object between them is held if it fits between
//! the open fingers, lies under them within the position tolerance and, for elongated or
//! box-like objects, is aligned within the yaw tolerance; the closing fingers centre it and
//! turn it square to them, as a parallel-jaw gripper does. A held object follows the gripper;
//! an opened gripper releases it and it falls onto whatever lies below.

use std::collections::HashMap;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};
use verispace_common::Action;

use crate::objects::{self, GraspSymmetry, ObjectSpec, Part};
use crate::task::{Task, Variant};

/// What happens when the gripper, or the object it holds, runs into something.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CollisionPolicy {
    /// Physics decides: objects are knocked away, the arm stops at the table, and a held
    /// object pressed into the table slips out of the fingers.
    #[default]
    Knock,
    /// The episode fails at the first such collision.
    Fail,
}

/// Physical and grasping parameters.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldConfig {
    /// Physics time step in seconds.
    pub physics_dt: f32,
    /// Physics steps per control step (the default 20 x 10 ms gives the 5 Hz control rate).
    pub substeps: usize,
    /// Consequence of collisions of the gripper or the held object.
    pub collision: CollisionPolicy,
    /// How far, in metres, an object's centre may be from the middle of the fingers along
    /// their width for a grasp to hold (across the fingers, the object only has to fit
    /// between them).
    pub grasp_position_tolerance: f32,
    /// How far, in radians, the gripper's yaw may be from an elongated or box-like object's
    /// for the closing fingers to turn it square and hold it.
    pub grasp_yaw_tolerance: f32,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            physics_dt: 0.01,
            substeps: 20,
            collision: CollisionPolicy::Knock,
            grasp_position_tolerance: 0.015,
            grasp_yaw_tolerance: 0.6,
        }
    }
}

/// The reachable workspace of the end effector's tool centre point, metres, base frame.
pub const WORKSPACE_MIN: [f32; 3] = [0.1, -0.4, 0.006];
pub const WORKSPACE_MAX: [f32; 3] = [0.75, 0.4, 0.4];
/// Largest translation per control step on each axis, metres.
pub const MAX_STEP_TRANSLATION: f32 = 0.05;
/// Largest rotation per control step about each axis, radians.
pub const MAX_STEP_ROTATION: f32 = 0.25;
/// Largest roll and pitch away from pointing straight down, radians.
pub const MAX_TILT: f32 = 0.5;
/// Where every episode starts: above the workspace, gripper open, pointing down.
pub const HOME: [f32; 3] = [0.3, 0.0, 0.2];

/// Finger geometry, metres, in the gripper frame (z up along the approach axis, fingers
/// closing along y). The tool centre point is the frame's origin, between the fingertips.
const FINGER_HALF: [f32; 3] = [0.012, 0.005, 0.025];
const FINGER_CENTRE_Z: f32 = 0.02;
const MIN_HALF_GAP: f32 = 0.003;
const MAX_HALF_GAP: f32 = 0.045;
const PALM_HALF: [f32; 3] = [0.02, 0.06, 0.01];
const PALM_CENTRE_Z: f32 = 0.055;
/// Penetration into the table or a pedestal beyond which the gripper or the held object
/// counts as pressed into it, metres.
const PRESSED_DEPTH: f32 = 0.003;

/// An object's role in the episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Role {
    Source,
    Target,
    Distractor,
}

/// Where every object of an episode starts.
#[derive(Clone)]
pub struct Layout {
    pub task: Task,
    pub variant: Variant,
    pub objects: Vec<(ObjectSpec, Role, Isometry3<f32>)>,
    /// Pedestal cube poses (the raised-target variants).
    pub pedestals: Vec<Isometry3<f32>>,
}

/// How far, in radians, the source's yaw may be from its layout orientation (0 or a quarter
/// turn) either way.
pub const SOURCE_YAW_JITTER: f32 = 0.25;

/// The region objects are placed in.
const LAYOUT_MIN: [f32; 2] = [0.3, -0.2];
const LAYOUT_MAX: [f32; 2] = [0.56, 0.2];

impl Layout {
    /// A random layout for `task`: source, target and one to three distractors, none
    /// overlapping. The target and distractors have random yaws; the source lies in one of
    /// two orientations a quarter turn apart, each jittered by up to [`SOURCE_YAW_JITTER`],
    /// as SimplerEnv's episode configurations place it (its spoon lies at 0 or 90 degrees,
    /// its block at 0). The same seed gives the same layout. The task is mixed into the seed,
    /// so that a task's demonstrations from seeds `0..n` do not place its source where every
    /// other task's demonstrations from the same seeds place theirs: a policy trained on all
    /// four then sees `4n` source positions, not `n`.
    pub fn sample(task: Task, variant: Variant, seed: u64) -> Layout {
        let task_stream = (task as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut rng = StdRng::seed_from_u64(seed ^ task_stream);
        let pool = if variant == Variant::UnseenObjects {
            objects::unseen_distractors()
        } else {
            objects::distractors()
        };
        let n_distractors = rng.random_range(1..=3);
        let mut specs = vec![(task.source(), Role::Source), (task.target(), Role::Target)];
        let mut pool_idx: Vec<usize> = (0..pool.len()).collect();
        for _ in 0..n_distractors {
            let i = pool_idx.remove(rng.random_range(0..pool_idx.len()));
            specs.push((pool[i].clone(), Role::Distractor));
        }
        let raise = variant.pedestal_cubes() as f32 * 2.0 * objects::PEDESTAL_HALF[2];
        'attempt: loop {
            let mut placed: Vec<(f32, f32, f32)> = Vec::new();
            for (spec, role) in &specs {
                let r = if *role == Role::Target && raise > 0.0 {
                    spec.footprint_radius.max(objects::PEDESTAL_HALF[0] * 1.5)
                } else {
                    spec.footprint_radius
                };
                let mut found = None;
                for _ in 0..200 {
                    let x = rng.random_range(LAYOUT_MIN[0]..LAYOUT_MAX[0]);
                    let y = rng.random_range(LAYOUT_MIN[1]..LAYOUT_MAX[1]);
                    let clear = placed.iter().all(|&(px, py, pr)| {
                        ((x - px).powi(2) + (y - py).powi(2)).sqrt() > r + pr + 0.03
                    });
                    if clear {
                        found = Some((x, y));
                        break;
                    }
                }
                match found {
                    Some((x, y)) => placed.push((x, y, r)),
                    None => continue 'attempt,
                }
            }
            let mut objects = Vec::new();
            let mut pedestals = Vec::new();
            for ((spec, role), (x, y, _)) in specs.into_iter().zip(placed) {
                let yaw = if role == Role::Source {
                    let quarter_turns = rng.random_range(0..2) as f32;
                    quarter_turns * std::f32::consts::FRAC_PI_2
                        + rng.random_range(-SOURCE_YAW_JITTER..SOURCE_YAW_JITTER)
                } else {
                    rng.random_range(-std::f32::consts::FRAC_PI_2..std::f32::consts::FRAC_PI_2)
                };
                let mut z = spec.rest_height;
                if role == Role::Target {
                    for c in 0..variant.pedestal_cubes() {
                        pedestals.push(Isometry3::translation(
                            x,
                            y,
                            objects::PEDESTAL_HALF[2] * (2 * c + 1) as f32,
                        ));
                    }
                    z += raise;
                }
                let pose = Isometry3::from_parts(
                    Translation3::new(x, y, z),
                    UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
                );
                objects.push((spec, role, pose));
            }
            return Layout {
                task,
                variant,
                objects,
                pedestals,
            };
        }
    }
}

/// What a collider belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Owner {
    Table,
    Pedestal,
    Object(usize),
    Gripper,
}

/// One object in the simulation.
#[derive(Clone)]
pub struct SimObject {
    pub spec: ObjectSpec,
    pub role: Role,
    body: RigidBodyHandle,
    colliders: Vec<ColliderHandle>,
}

#[derive(Clone)]
struct Held {
    object: usize,
    /// The object's pose in the gripper frame, fixed while held.
    offset: Isometry3<f32>,
}

/// The simulated world.
pub struct World {
    config: WorldConfig,
    pipeline: PhysicsPipeline,
    gravity: Vector3<f32>,
    params: IntegrationParameters,
    islands: IslandManager,
    broad_phase: DefaultBroadPhase,
    narrow_phase: NarrowPhase,
    bodies: RigidBodySet,
    colliders: ColliderSet,
    impulse_joints: ImpulseJointSet,
    multibody_joints: MultibodyJointSet,
    ccd: CCDSolver,
    owners: HashMap<ColliderHandle, Owner>,
    objects: Vec<SimObject>,
    pedestals: Vec<Isometry3<f32>>,
    gripper_body: RigidBodyHandle,
    fingers: [ColliderHandle; 2],
    gripper_colliders: [ColliderHandle; 3],
    /// The tool centre point's pose.
    ee: Isometry3<f32>,
    /// Commanded opening, `1` open and `0` closed.
    opening: f32,
    held: Option<Held>,
    failure: Option<String>,
    collisions: u64,
    physics_steps: u64,
}

/// A copy that simulates on from the same state, as the original would: what lets the
/// training data try several actions from one step. Everything but the physics pipeline is
/// state; the pipeline holds only scratch buffers, so the copy gets a fresh one.
impl Clone for World {
    fn clone(&self) -> World {
        World {
            config: self.config.clone(),
            pipeline: PhysicsPipeline::new(),
            gravity: self.gravity,
            params: self.params,
            islands: self.islands.clone(),
            broad_phase: self.broad_phase.clone(),
            narrow_phase: self.narrow_phase.clone(),
            bodies: self.bodies.clone(),
            colliders: self.colliders.clone(),
            impulse_joints: self.impulse_joints.clone(),
            multibody_joints: self.multibody_joints.clone(),
            ccd: self.ccd.clone(),
            owners: self.owners.clone(),
            objects: self.objects.clone(),
            pedestals: self.pedestals.clone(),
            gripper_body: self.gripper_body,
            fingers: self.fingers,
            gripper_colliders: self.gripper_colliders,
            ee: self.ee,
            opening: self.opening,
            held: self.held.clone(),
            failure: self.failure.clone(),
            collisions: self.collisions,
            physics_steps: self.physics_steps,
        }
    }
}

impl World {
    /// Builds the world of `layout` and lets it settle.
    pub fn new(layout: &Layout, config: WorldConfig) -> World {
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        let mut owners = HashMap::new();

        let table = objects::table();
        let table_body = bodies.insert(RigidBodyBuilder::fixed().position(table.pose));
        let h = colliders.insert_with_parent(
            ColliderBuilder::new(table.shape).friction(0.8),
            table_body,
            &mut bodies,
        );
        owners.insert(h, Owner::Table);

        for pose in &layout.pedestals {
            let p = objects::pedestal();
            let body = bodies.insert(RigidBodyBuilder::fixed().position(*pose));
            let h = colliders.insert_with_parent(
                ColliderBuilder::new(p.shape).friction(0.8),
                body,
                &mut bodies,
            );
            owners.insert(h, Owner::Pedestal);
        }

        let mut objects = Vec::new();
        for (i, (spec, role, pose)) in layout.objects.iter().enumerate() {
            let body = bodies.insert(
                RigidBodyBuilder::dynamic()
                    .position(*pose)
                    .linear_damping(0.5)
                    // Rapier has no rolling resistance; strong angular damping stands in for it,
                    // so that a carrot lying on the table does not roll away on its own.
                    .angular_damping(8.0),
            );
            let mut handles = Vec::new();
            for part in &spec.parts {
                let h = colliders.insert_with_parent(
                    ColliderBuilder::new(part.shape.clone())
                        .position(part.pose)
                        .density(spec.density)
                        .friction(0.9)
                        .restitution(0.0),
                    body,
                    &mut bodies,
                );
                owners.insert(h, Owner::Object(i));
                handles.push(h);
            }
            objects.push(SimObject {
                spec: spec.clone(),
                role: *role,
                body,
                colliders: handles,
            });
        }

        let ee = Isometry3::translation(HOME[0], HOME[1], HOME[2]);
        let gripper_body = bodies.insert(RigidBodyBuilder::kinematic_position_based().position(ee));
        let mut gripper_collider = |shape: SharedShape, pose: Isometry3<f32>| {
            let h = colliders.insert_with_parent(
                ColliderBuilder::new(shape)
                    .position(pose)
                    .friction(0.9)
                    .active_collision_types(kinematic_collision_types()),
                gripper_body,
                &mut bodies,
            );
            owners.insert(h, Owner::Gripper);
            h
        };
        let palm = gripper_collider(
            SharedShape::cuboid(PALM_HALF[0], PALM_HALF[1], PALM_HALF[2]),
            Isometry3::translation(0.0, 0.0, PALM_CENTRE_Z),
        );
        let finger = || SharedShape::cuboid(FINGER_HALF[0], FINGER_HALF[1], FINGER_HALF[2]);
        let left = gripper_collider(finger(), finger_pose(1.0, MAX_HALF_GAP));
        let right = gripper_collider(finger(), finger_pose(-1.0, MAX_HALF_GAP));

        let mut world = World {
            params: IntegrationParameters {
                dt: config.physics_dt,
                ..Default::default()
            },
            config,
            pipeline: PhysicsPipeline::new(),
            gravity: Vector3::new(0.0, 0.0, -9.81),
            islands: IslandManager::new(),
            broad_phase: DefaultBroadPhase::new(),
            narrow_phase: NarrowPhase::new(),
            bodies,
            colliders,
            impulse_joints: ImpulseJointSet::new(),
            multibody_joints: MultibodyJointSet::new(),
            ccd: CCDSolver::new(),
            owners,
            objects,
            pedestals: layout.pedestals.clone(),
            gripper_body,
            fingers: [left, right],
            gripper_colliders: [palm, left, right],
            ee,
            opening: 1.0,
            held: None,
            failure: None,
            collisions: 0,
            physics_steps: 0,
        };
        // Objects are placed at their resting height; a few steps let contacts settle.
        for _ in 0..10 {
            world.physics_step();
        }
        world
    }

    fn physics_step(&mut self) {
        self.pipeline.step(
            &self.gravity,
            &self.params,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.impulse_joints,
            &mut self.multibody_joints,
            &mut self.ccd,
            None,
            &(),
            &(),
        );
        self.physics_steps += 1;
    }

    /// Executes one control step: applies the gripper command, then moves the end effector by
    /// the action's deltas (clipped to the per-step limits and the workspace) while the world
    /// simulates, so that a released object has fallen by the next observation.
    pub fn step(&mut self, action: &Action) {
        if self.failure.is_some() {
            return;
        }
        let a = action.0;
        let gripper = if a[6].is_finite() {
            a[6].clamp(0.0, 1.0)
        } else {
            self.opening
        };
        self.set_gripper(gripper);
        let clip = |v: f32, m: f32| if v.is_finite() { v.clamp(-m, m) } else { 0.0 };
        let mut p = self.ee.translation.vector;
        for i in 0..3 {
            p[i] =
                (p[i] + clip(a[i], MAX_STEP_TRANSLATION)).clamp(WORKSPACE_MIN[i], WORKSPACE_MAX[i]);
        }
        let delta = UnitQuaternion::from_euler_angles(
            clip(a[3], MAX_STEP_ROTATION),
            clip(a[4], MAX_STEP_ROTATION),
            clip(a[5], MAX_STEP_ROTATION),
        );
        let (roll, pitch, yaw) = (delta * self.ee.rotation).euler_angles();
        let rotation = UnitQuaternion::from_euler_angles(
            roll.clamp(-MAX_TILT, MAX_TILT),
            pitch.clamp(-MAX_TILT, MAX_TILT),
            yaw,
        );
        let start = self.ee;
        let goal = Isometry3::from_parts(Translation3::from(p), rotation);

        let n = self.config.substeps.max(1);
        let mut blocked = false;
        for i in 1..=n {
            let previous = self.ee;
            if !blocked {
                self.ee = start.lerp_slerp(&goal, i as f32 / n as f32);
            }
            self.move_kinematics();
            self.physics_step();
            if let Some(stop) = self.resolve_contacts() {
                match stop {
                    Contact::Blocked => {
                        // The arm stops where it last was free, as a compliant controller would.
                        self.ee = previous;
                        blocked = true;
                        self.teleport_kinematics();
                    }
                    Contact::Failed(reason) => {
                        self.failure = Some(reason);
                        return;
                    }
                }
            }
        }
    }

    fn move_kinematics(&mut self) {
        self.bodies[self.gripper_body].set_next_kinematic_position(self.ee);
        if let Some(held) = &self.held {
            let body = self.objects[held.object].body;
            self.bodies[body].set_next_kinematic_position(self.ee * held.offset);
        }
    }

    fn teleport_kinematics(&mut self) {
        self.bodies[self.gripper_body].set_position(self.ee, true);
        if let Some(held) = &self.held {
            let body = self.objects[held.object].body;
            self.bodies[body].set_position(self.ee * held.offset, true);
        }
    }

    /// What `collider` touches now, with the deepest penetration of each contact (metres,
    /// positive when the shapes overlap).
    fn active_contacts(&self, collider: ColliderHandle) -> Vec<(Owner, f32)> {
        self.narrow_phase
            .contact_pairs_with(collider)
            .filter(|pair| pair.has_any_active_contact)
            .filter_map(|pair| {
                let other = if pair.collider1 == collider {
                    pair.collider2
                } else {
                    pair.collider1
                };
                let depth = pair
                    .manifolds
                    .iter()
                    .flat_map(|m| m.points.iter())
                    .map(|p| -p.dist)
                    .fold(0.0f32, f32::max);
                self.owners.get(&other).map(|o| (*o, depth))
            })
            .collect()
    }

    /// Applies the collision policy to this physics step's contacts: first the gripper's, then
    /// the held object's.
    fn resolve_contacts(&mut self) -> Option<Contact> {
        let held = self.held.as_ref().map(|h| h.object);
        let source = self.objects.iter().position(|o| o.role == Role::Source);
        let target = self.objects.iter().position(|o| o.role == Role::Target);
        let mut groups = vec![(None, self.gripper_colliders.to_vec())];
        if let Some(h) = held {
            groups.push((Some(h), self.objects[h].colliders.clone()));
        }
        let mut outcome = None;
        for (holding, colliders) in groups {
            for c in colliders {
                for (other, depth) in self.active_contacts(c) {
                    // The fingers may touch the object they are about to grasp or hold, and a
                    // held object its target. Anything lifted off the table still touches it
                    // for a moment, so only a contact pressed into a fixed surface counts.
                    let harmless = match (holding, other) {
                        (_, Owner::Gripper) => true,
                        (None, Owner::Object(i)) => Some(i) == held || Some(i) == source,
                        (Some(_), Owner::Object(i)) => Some(i) == target,
                        (_, Owner::Table | Owner::Pedestal) => depth < PRESSED_DEPTH,
                    };
                    if harmless {
                        continue;
                    }
                    self.collisions += 1;
                    let who = match holding {
                        Some(h) => format!("held {}", self.objects[h].spec.name),
                        None => "gripper".to_string(),
                    };
                    match (self.config.collision, other, holding) {
                        (CollisionPolicy::Fail, _, _) => {
                            return Some(Contact::Failed(format!(
                                "{who} collided with {}",
                                self.owner_name(other)
                            )))
                        }
                        (CollisionPolicy::Knock, Owner::Table | Owner::Pedestal, None) => {
                            outcome = Some(Contact::Blocked)
                        }
                        (CollisionPolicy::Knock, Owner::Table | Owner::Pedestal, Some(_)) => {
                            // Pressed into a fixed surface, the object slips out of the fingers.
                            self.release();
                            return outcome;
                        }
                        (CollisionPolicy::Knock, _, _) => {}
                    }
                }
            }
        }
        outcome
    }

    fn owner_name(&self, owner: Owner) -> String {
        match owner {
            Owner::Table => "the table".into(),
            Owner::Pedestal => "a pedestal".into(),
            Owner::Object(i) => format!("the {}", self.objects[i].spec.name),
            Owner::Gripper => "itself".into(),
        }
    }

    fn set_gripper(&mut self, opening: f32) {
        let was_closed = self.opening < 0.5;
        let closed = opening < 0.5;
        let gap_before = half_gap(self.opening);
        self.opening = opening;
        if closed && !was_closed && self.held.is_none() {
            if let Some((object, offset)) = self.find_graspable(gap_before) {
                let body = self.objects[object].body;
                self.bodies[body].set_body_type(RigidBodyType::KinematicPositionBased, true);
                for c in self.objects[object].colliders.clone() {
                    self.colliders[c].set_active_collision_types(kinematic_collision_types());
                }
                self.held = Some(Held { object, offset });
            }
        } else if !closed && self.held.is_some() {
            self.release();
        }
        let gap = self.finger_half_gap();
        for (side, c) in [(1.0, self.fingers[0]), (-1.0, self.fingers[1])] {
            self.colliders[c].set_position_wrt_parent(finger_pose(side, gap));
        }
    }

    fn release(&mut self) {
        if let Some(held) = self.held.take() {
            let body = self.objects[held.object].body;
            let b = &mut self.bodies[body];
            b.set_body_type(RigidBodyType::Dynamic, true);
            b.set_linvel(Vector3::zeros(), true);
            b.set_angvel(Vector3::zeros(), true);
            for c in self.objects[held.object].colliders.clone() {
                self.colliders[c].set_active_collision_types(ActiveCollisionTypes::default());
            }
        }
    }

    /// The object the closing fingers would hold, with its pose in the gripper frame once
    /// they have closed on it.
    ///
    /// The rule follows a parallel-jaw gripper: the object must lie between the open fingers
    /// (its extent across them, at its yaw relative to the fingers, fits in the gap), under the
    /// fingers along their width (within the position tolerance, plus the length of an
    /// elongated object's grip section) and at the fingers' height, and an elongated or
    /// box-like object must be within the yaw tolerance. Closing fingers then push it onto the
    /// fingers' centre line and turn it square to them, so the held pose is centred across the
    /// fingers and aligned in yaw.
    fn find_graspable(&self, half_gap_before: f32) -> Option<(usize, Isometry3<f32>)> {
        let tol = self.config.grasp_position_tolerance;
        self.objects
            .iter()
            .enumerate()
            .filter_map(|(i, o)| {
                let pose = *self.bodies[o.body].position();
                let local = self.ee.inverse() * pose;
                let c = local.translation.vector;
                let local_x = local.rotation * Vector3::x();
                let yaw = local_x.y.atan2(local_x.x);
                let spec = &o.spec;
                // The yaw error modulo the object's symmetry, and the object's half extent
                // across the fingers at that error.
                let (yaw_err, across) = match spec.symmetry {
                    GraspSymmetry::Round => (0.0, spec.grip_half_width),
                    GraspSymmetry::Elongated => {
                        let e = wrap(yaw, std::f32::consts::PI);
                        let across = spec.footprint_radius * e.sin().abs()
                            + spec.grip_half_width * e.cos().abs();
                        (e, across)
                    }
                    GraspSymmetry::Square => {
                        let e = wrap(yaw, std::f32::consts::FRAC_PI_2);
                        (e, spec.grip_half_width * (e.sin().abs() + e.cos().abs()))
                    }
                };
                let along = match spec.symmetry {
                    GraspSymmetry::Elongated => spec.footprint_radius - spec.grip_half_width,
                    _ => 0.0,
                };
                let between = c.y.abs() + across <= half_gap_before;
                let under = c.x.abs() <= tol + along && c.z.abs() <= 0.02;
                let aligned = yaw_err.abs() <= self.config.grasp_yaw_tolerance;
                (between && under && aligned).then(|| {
                    let squared = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -yaw_err)
                        * local.rotation;
                    let centred = Isometry3::from_parts(Translation3::new(c.x, 0.0, c.z), squared);
                    (i, centred, c.norm())
                })
            })
            .min_by(|a, b| a.2.total_cmp(&b.2))
            .map(|(i, held, _)| (i, held))
    }

    /// The tool centre point's pose.
    pub fn ee_pose(&self) -> Isometry3<f32> {
        self.ee
    }

    /// The commanded gripper opening, `1` open and `0` closed.
    pub fn gripper_opening(&self) -> f32 {
        self.opening
    }

    /// The half gap between the fingers, metres.
    pub fn finger_half_gap(&self) -> f32 {
        match &self.held {
            Some(h) => self.objects[h.object]
                .spec
                .grip_half_width
                .max(MIN_HALF_GAP),
            None => half_gap(self.opening),
        }
    }

    /// The index of the held object, if any.
    pub fn held(&self) -> Option<usize> {
        self.held.as_ref().map(|h| h.object)
    }

    pub fn objects(&self) -> &[SimObject] {
        &self.objects
    }

    /// The current pose of object `i`.
    pub fn object_pose(&self, i: usize) -> Isometry3<f32> {
        *self.bodies[self.objects[i].body].position()
    }

    pub fn pedestals(&self) -> &[Isometry3<f32>] {
        &self.pedestals
    }

    /// The index of the object with `role` (the first, for distractors).
    pub fn find(&self, role: Role) -> usize {
        self.objects
            .iter()
            .position(|o| o.role == role)
            .expect("every layout has a source and a target")
    }

    /// Why the episode failed early, under the `fail` collision policy.
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    /// Collisions of the gripper or held object so far.
    pub fn collisions(&self) -> u64 {
        self.collisions
    }

    /// Physics steps simulated so far.
    pub fn physics_steps(&self) -> u64 {
        self.physics_steps
    }

    /// Whether the source rests on the target as SimplerEnv counts it: released, its centre's
    /// xy within the target's support footprint, above the support, and in contact with it.
    pub fn source_on_target(&self) -> bool {
        let s = self.find(Role::Source);
        let t = self.find(Role::Target);
        if self.held() == Some(s) || self.failure.is_some() {
            return false;
        }
        let target_pose = self.object_pose(t);
        let local = target_pose
            .inverse_transform_point(&Point3::from(self.object_pose(s).translation.vector));
        let [hx, hy] = self.objects[t].spec.support_half_extents;
        let within = local.x.abs() <= hx && local.y.abs() <= hy;
        let above = local.z > self.objects[t].spec.support_height;
        let touching = self.objects[s].colliders.iter().any(|c| {
            self.active_contacts(*c)
                .iter()
                .any(|(o, _)| *o == Owner::Object(t))
        });
        within && above && touching
    }

    /// Every renderable part with its world pose: table, robot, gripper, objects.
    pub fn visible_parts(&self) -> Vec<(Part, Isometry3<f32>)> {
        let mut parts = Vec::new();
        for p in [objects::floor(), objects::table(), objects::robot_base()] {
            let pose = p.pose;
            parts.push((p, pose));
        }
        for pose in &self.pedestals {
            parts.push((objects::pedestal(), *pose));
        }
        for o in &self.objects {
            let body = *self.bodies[o.body].position();
            for p in &o.spec.parts {
                parts.push((p.clone(), body * p.pose));
            }
        }
        let dark = [0.15, 0.15, 0.17];
        // Bright fingers stand out against the dark palm, the objects and their own shadow.
        let metal = [0.8, 0.8, 0.85];
        let finger = SharedShape::cuboid(FINGER_HALF[0], FINGER_HALF[1], FINGER_HALF[2]);
        let gap = self.finger_half_gap();
        for side in [1.0, -1.0] {
            parts.push((
                Part {
                    shape: finger.clone(),
                    pose: Isometry3::identity(),
                    colour: metal,
                },
                self.ee * finger_pose(side, gap),
            ));
        }
        parts.push((
            Part {
                shape: SharedShape::cuboid(PALM_HALF[0], PALM_HALF[1], PALM_HALF[2]),
                pose: Isometry3::identity(),
                colour: dark,
            },
            self.ee * Isometry3::translation(0.0, 0.0, PALM_CENTRE_Z),
        ));
        // The forearm above the wrist, so that the camera sees where the arm is.
        parts.push((
            Part {
                shape: SharedShape::cylinder(0.1, 0.018),
                pose: Isometry3::identity(),
                colour: dark,
            },
            self.ee
                * Isometry3::new(
                    Vector3::new(0.0, 0.0, PALM_CENTRE_Z + PALM_HALF[2] + 0.1),
                    Vector3::x() * std::f32::consts::FRAC_PI_2,
                ),
        ));
        parts
    }
}

enum Contact {
    Blocked,
    Failed(String),
}

/// Contact types for the kinematic gripper and a held object: the defaults plus contacts with
/// fixed bodies, which rapier skips by default, so that the table and pedestals register.
fn kinematic_collision_types() -> ActiveCollisionTypes {
    ActiveCollisionTypes::default() | ActiveCollisionTypes::KINEMATIC_FIXED
}

fn half_gap(opening: f32) -> f32 {
    MIN_HALF_GAP + opening.clamp(0.0, 1.0) * (MAX_HALF_GAP - MIN_HALF_GAP)
}

fn finger_pose(side: f32, half_gap: f32) -> Isometry3<f32> {
    Isometry3::translation(0.0, side * (half_gap + FINGER_HALF[1]), FINGER_CENTRE_Z)
}

/// `angle` wrapped into `[-period / 2, period / 2)`.
pub fn wrap(angle: f32, period: f32) -> f32 {
    (angle + period / 2.0).rem_euclid(period) - period / 2.0
}
