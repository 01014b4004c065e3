//! One episode: a world, its camera, the step counter, and the observations a robot publishes.

use std::convert::Infallible;

use nalgebra::Isometry3;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use verispace_common::protocol::PROTOCOL_VERSION;
use verispace_common::{Action, Camera, Depth, Observation, RobotState};

use crate::render::{self, CameraConfig, Frame, PinholeCamera};
use crate::task::{Task, Variant};
use crate::world::{Layout, World, WorldConfig};

/// Everything about an episode except its task, variant and seed.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// The third-person camera.
    pub camera: CameraConfig,
    /// Physics and grasping.
    pub world: WorldConfig,
}

/// How far the sensor-noise variant moves the camera's eye and look-at point, metres per axis.
pub const CAMERA_JITTER_M: f32 = 0.03;

/// The privileged state of one step: what the expert and the reasoning annotations use.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PrivilegedState {
    /// Object names, source first, then target, then distractors.
    pub names: Vec<String>,
    /// Object poses `[x, y, z, qx, qy, qz, qw]` in the base frame, in `names` order.
    pub poses: Vec<[f32; 7]>,
    /// Index of the held object, if any.
    pub held: Option<usize>,
}

/// A running episode. A clone runs on from the same state (see [`Episode::expert_steps_after`]).
#[derive(Clone)]
pub struct Episode {
    pub task: Task,
    pub variant: Variant,
    pub seed: u64,
    world: World,
    camera: PinholeCamera,
    step: usize,
}

impl Episode {
    /// Starts the episode of `task` under `variant` that `seed` determines.
    pub fn new(task: Task, variant: Variant, seed: u64, config: &EnvConfig) -> Episode {
        let layout = Layout::sample(task, variant, seed);
        let camera = if variant == Variant::SensorNoise {
            let mut rng = StdRng::seed_from_u64(seed ^ 0xCA3E_7A);
            PinholeCamera::jittered(&config.camera, CAMERA_JITTER_M, &mut rng)
        } else {
            PinholeCamera::new(&config.camera)
        };
        Episode {
            task,
            variant,
            seed,
            world: World::new(&layout, config.world.clone()),
            camera,
            step: 0,
        }
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// Control steps taken so far.
    pub fn step_index(&self) -> usize {
        self.step
    }

    /// Renders the current state, with depth noise under the sensor-noise variant.
    pub fn render(&self) -> Frame {
        let mut frame = render::render(&self.camera, &self.world.visible_parts());
        if self.variant == Variant::SensorNoise {
            render::add_depth_noise(
                &mut frame,
                self.seed.wrapping_mul(1_000_003) + self.step as u64,
            );
        }
        frame
    }

    /// The proprioception a robot reports.
    pub fn robot_state(&self) -> RobotState {
        let ee = self.world.ee_pose();
        let q = ee.rotation.coords;
        RobotState {
            ee_position: [ee.translation.x, ee.translation.y, ee.translation.z],
            ee_orientation: [q.x, q.y, q.z, q.w],
            gripper: self.world.gripper_opening(),
        }
    }

    /// The observation message for `frame`, as robot `robot` publishes it, with the episode's
    /// step index as its step id.
    pub fn observation(&self, robot: &str, frame: &Frame, stamp_ns: u64) -> Observation {
        // A RealSense reports millimetre u16 depth; the noisy variant does the same so that the
        // fabric's u16 path is exercised out of distribution too.
        let depth = if self.variant == Variant::SensorNoise {
            let raw: Vec<u16> = frame
                .depth
                .iter()
                .map(|d| (d * 1000.0).round().clamp(0.0, u16::MAX as f32) as u16)
                .collect();
            Depth::from_u16(&raw, 0.001)
        } else {
            Depth::from_metres(&frame.depth)
        };
        Observation {
            v: PROTOCOL_VERSION,
            robot: robot.to_string(),
            step: self.step as u64,
            stamp_ns,
            instruction: self.task.instruction().to_string(),
            camera: Camera {
                width: frame.width as u32,
                height: frame.height as u32,
                rgb: frame.rgb.clone(),
                depth,
                intrinsics: self.camera.intrinsics,
                extrinsics: self.camera.extrinsics(),
            },
            wrist_camera: None,
            state: self.robot_state(),
        }
    }

    /// The privileged state of the current step.
    pub fn privileged(&self) -> PrivilegedState {
        let objects = self.world.objects();
        PrivilegedState {
            names: objects.iter().map(|o| o.spec.name.to_string()).collect(),
            poses: (0..objects.len())
                .map(|i| pose7(&self.world.object_pose(i)))
                .collect(),
            held: self.world.held(),
        }
    }

    /// Executes one control step.
    pub fn step(&mut self, action: &Action) {
        self.world.step(action);
        self.step += 1;
    }

    /// Whether the episode is over: the step limit is reached, or a collision failed it.
    pub fn done(&self) -> bool {
        self.step >= self.task.episode_limit() || self.world.failure().is_some()
    }

    /// Whether the source rests on the target now (SimplerEnv reads this at the last step).
    pub fn success(&self) -> bool {
        self.world.source_on_target()
    }

    /// What executing `action` now costs: on a copy of the episode, `action` and then the
    /// scripted expert until the source rests on the target, counting the control steps
    /// (`action`'s included). `None` if the copy reaches the episode's limit or fails first.
    /// The expert recovers from most single steps, so the count measures how much a step
    /// delays the task, or whether it spoils it, rather than how far it lies from the
    /// expert's own action.
    pub fn expert_steps_after(&self, action: &Action) -> Option<usize> {
        let expert = |e: &Episode| Ok::<_, Infallible>(crate::expert::act(e.world()));
        match self.steps_after(action, 0, expert) {
            Ok(cost) => cost,
            Err(never) => match never {},
        }
    }

    /// As [`Episode::expert_steps_after`], but `lead` chooses the `lead_steps` actions after
    /// `action` before the expert takes over (fewer if the task succeeds first). With the
    /// robot's own policy as `lead`, a step that leaves the policy somewhere it cannot go on
    /// from (fingers closed beside the object, say) costs what the policy then does there,
    /// which the expert alone, recovering at once, would hide.
    pub fn steps_after<E>(
        &self,
        action: &Action,
        lead_steps: usize,
        mut lead: impl FnMut(&Episode) -> Result<Action, E>,
    ) -> Result<Option<usize>, E> {
        let mut copy = self.clone();
        copy.step(action);
        let mut steps = 1;
        while !copy.success() {
            if copy.done() {
                return Ok(None);
            }
            let next = if steps <= lead_steps {
                lead(&copy)?
            } else {
                crate::expert::act(copy.world())
            };
            copy.step(&next);
            steps += 1;
        }
        Ok(Some(steps))
    }
}

/// A pose as `[x, y, z, qx, qy, qz, qw]`.
pub fn pose7(p: &Isometry3<f32>) -> [f32; 7] {
    let t = p.translation.vector;
    let q = p.rotation.coords;
    [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
}
