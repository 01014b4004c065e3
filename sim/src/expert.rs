//! The scripted expert: a closed-loop controller on the simulator's privileged state.
//!
//! It is a pure function of the current state (no hidden phase variable), so every
//! demonstration step's action is explained by what the step's image shows, which is what
//! behaviour cloning needs: above the source, align and descend; close; lift; carry over the
//! target; descend; open; back off.

use nalgebra::Vector3;
use verispace_common::Action;

use crate::objects::GraspSymmetry;
use crate::world::{wrap, Role, World, MAX_STEP_ROTATION};

/// Largest translation the expert commands per step on each axis, metres.
const STEP: f32 = 0.03;
/// Clearance above everything while travelling, metres.
const CLEARANCE: f32 = 0.08;
/// How close in xy the gripper must be before it descends, metres.
const XY_READY: f32 = 0.006;
/// How close in yaw, radians.
const YAW_READY: f32 = 0.06;
/// How close in height to the grasp or release point before acting, metres.
const Z_READY: f32 = 0.006;

/// The expert's action for the world's current state.
pub fn act(world: &World) -> Action {
    let ee = world.ee_pose();
    let p = ee.translation.vector;
    let ee_x = ee.rotation * Vector3::x();
    let ee_yaw = ee_x.y.atan2(ee_x.x);
    let (roll, pitch, _) = ee.rotation.euler_angles();
    let s = world.find(Role::Source);
    let t = world.find(Role::Target);
    let src = world.object_pose(s);
    let tgt = world.object_pose(t);
    let src_spec = &world.objects()[s].spec;
    let tgt_spec = &world.objects()[t].spec;
    let open = world.gripper_opening() >= 0.5;

    // Level the gripper if anything tilted it.
    let level = [-roll, -pitch];
    let cmd = |goal: Vector3<f32>, yaw_goal: f32, gripper: f32| {
        let d = goal - p;
        Action([
            d.x.clamp(-STEP, STEP),
            d.y.clamp(-STEP, STEP),
            d.z.clamp(-STEP, STEP),
            level[0].clamp(-MAX_STEP_ROTATION, MAX_STEP_ROTATION),
            level[1].clamp(-MAX_STEP_ROTATION, MAX_STEP_ROTATION),
            (yaw_goal - ee_yaw).clamp(-MAX_STEP_ROTATION, MAX_STEP_ROTATION),
            gripper,
        ])
    };
    let travel_z = highest_top(world) + CLEARANCE;

    if world.source_on_target() {
        // Done: back off upwards with the gripper open.
        return cmd(Vector3::new(p.x, p.y, travel_z.max(p.z)), ee_yaw, 1.0);
    }

    if world.held() == Some(s) {
        let place_z = tgt.translation.z + tgt_spec.support_height + src_spec.rest_height + 0.01;
        let over = Vector3::new(tgt.translation.x, tgt.translation.y, 0.0);
        let xy_err = (over - Vector3::new(p.x, p.y, 0.0)).norm();
        if xy_err > XY_READY * 2.0 {
            // Lift first, then carry at travel height.
            let z = travel_z.max(place_z + CLEARANCE);
            if p.z < z - 0.02 {
                return cmd(Vector3::new(p.x, p.y, z), ee_yaw, 0.0);
            }
            return cmd(Vector3::new(over.x, over.y, z), ee_yaw, 0.0);
        }
        if p.z > place_z + Z_READY {
            return cmd(Vector3::new(over.x, over.y, place_z), ee_yaw, 0.0);
        }
        return cmd(Vector3::new(over.x, over.y, p.z), ee_yaw, 1.0);
    }

    // Not holding the source: open if closed (on nothing, or on the wrong object), rising.
    if !open || world.held().is_some() {
        return cmd(Vector3::new(p.x, p.y, p.z + STEP), ee_yaw, 1.0);
    }
    let src_x = src.rotation * Vector3::x();
    let src_yaw = src_x.y.atan2(src_x.x);
    let yaw_goal = match src_spec.symmetry {
        GraspSymmetry::Round => ee_yaw,
        GraspSymmetry::Elongated => ee_yaw + wrap(src_yaw - ee_yaw, std::f32::consts::PI),
        GraspSymmetry::Square => ee_yaw + wrap(src_yaw - ee_yaw, std::f32::consts::FRAC_PI_2),
    };
    let grasp_z = src.translation.z.max(crate::world::WORKSPACE_MIN[2]);
    let xy_err = ((src.translation.vector - p).xy()).norm();
    let yaw_err = (yaw_goal - ee_yaw).abs();
    if xy_err > XY_READY || yaw_err > YAW_READY {
        // Approach from above; only go down once roughly over the source.
        let z = if xy_err > 0.03 {
            travel_z.max(grasp_z + CLEARANCE)
        } else {
            p.z.max(grasp_z)
        };
        if p.z < z - 0.02 && xy_err > 0.03 {
            return cmd(Vector3::new(p.x, p.y, z), yaw_goal, 1.0);
        }
        return cmd(
            Vector3::new(src.translation.x, src.translation.y, z),
            yaw_goal,
            1.0,
        );
    }
    if p.z > grasp_z + Z_READY {
        return cmd(
            Vector3::new(src.translation.x, src.translation.y, grasp_z),
            yaw_goal,
            1.0,
        );
    }
    cmd(
        Vector3::new(src.translation.x, src.translation.y, grasp_z),
        yaw_goal,
        0.0,
    )
}

/// The height of the highest point of any object or pedestal, the held object aside.
fn highest_top(world: &World) -> f32 {
    let objects = (0..world.objects().len())
        .filter(|&i| world.held() != Some(i))
        .map(|i| world.object_pose(i).translation.z + world.objects()[i].spec.rest_height);
    let pedestals = world
        .pedestals()
        .iter()
        .map(|p| p.translation.z + crate::objects::PEDESTAL_HALF[2]);
    objects.chain(pedestals).fold(0.0, f32::max)
}
