//! The scripted expert: a closed-loop controller on the simulator's privileged state.
//!
//! It is a pure function of the current state (no hidden phase variable), so every
//! demonstration step's action is explained by what the step's image shows, which is what
//! behaviour cloning needs. Its motions are smooth funnels rather than phases with sharp
//! switches: the height it aims for falls in proportion to the remaining horizontal distance
//! to the grasp or release point, so a small position error gives a small change of action.
//! The funnel has a flat bottom as wide as the tolerances it closes and opens within, and
//! those tolerances sit inside the grasp rule's: a policy that imitates it to within what
//! it can see in the image (about a centimetre, a few degrees of yaw) is told to descend and
//! close where the expert itself would, rather than to hover until it is exact.
//! Above the source it aligns and descends, closes, lifts, carries over the target,
//! descends, opens and backs off upwards. Fingers found closed on nothing (a learned policy
//! driving, as in DAgger) open again while the approach goes on.

use nalgebra::Vector3;
use verispace_common::Action;

use crate::objects::GraspSymmetry;
use crate::world::{wrap, Role, World, MAX_STEP_ROTATION, WORKSPACE_MIN};

/// Largest translation the expert commands per step on each axis, metres.
const STEP: f32 = 0.03;
/// Clearance above everything while travelling, metres.
const CLEARANCE: f32 = 0.08;
/// Height of the funnel per metre of horizontal distance: the target height rises this fast
/// with the distance still to go.
const FUNNEL_SLOPE: f32 = 2.5;
/// How close in xy the gripper must be to close or open, metres: the grasp rule holds an
/// object up to 1.5 cm off the fingers' centre along their width (more along an elongated
/// object's grip section).
const XY_READY: f32 = 0.012;
/// How close in yaw to close, radians: half the grasp rule's default tolerance.
const YAW_READY: f32 = 0.3;
/// How close in height to the grasp or release point to close or open, metres: the grasp
/// rule accepts 2 cm.
const Z_READY: f32 = 0.012;
/// Fraction of the yaw error corrected per step.
const YAW_GAIN: f32 = 0.6;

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
    let cmd = |goal: Vector3<f32>, yaw_goal: f32, gripper: f32| {
        let d = goal - p;
        Action([
            d.x.clamp(-STEP, STEP),
            d.y.clamp(-STEP, STEP),
            d.z.clamp(-STEP, STEP),
            (-roll).clamp(-MAX_STEP_ROTATION, MAX_STEP_ROTATION),
            (-pitch).clamp(-MAX_STEP_ROTATION, MAX_STEP_ROTATION),
            (YAW_GAIN * (yaw_goal - ee_yaw)).clamp(-MAX_STEP_ROTATION, MAX_STEP_ROTATION),
            gripper,
        ])
    };
    let travel_z = highest_top(world) + CLEARANCE;
    // The height to aim for at horizontal distance `d` from a point at height `z0`; within
    // `XY_READY` of it, the point's own height.
    let funnel = |z0: f32, d: f32| {
        z0 + (FUNNEL_SLOPE * (d - XY_READY).max(0.0)).min((travel_z - z0).max(CLEARANCE))
    };

    if world.source_on_target() {
        // Done: back off upwards with the gripper open.
        return cmd(Vector3::new(p.x, p.y, travel_z.max(p.z)), ee_yaw, 1.0);
    }

    if world.held() == Some(s) {
        let place_z = tgt.translation.z + tgt_spec.support_height + src_spec.rest_height + 0.01;
        let xy_err = (tgt.translation.vector - p).xy().norm();
        let z_goal = funnel(place_z, xy_err);
        // Lift clear before travelling, so the held object is not dragged through others.
        if p.z < z_goal - 0.03 {
            return cmd(Vector3::new(p.x, p.y, z_goal), ee_yaw, 0.0);
        }
        let ready = xy_err <= XY_READY && p.z <= place_z + Z_READY;
        let goal = Vector3::new(tgt.translation.x, tgt.translation.y, z_goal);
        return cmd(goal, ee_yaw, if ready { 1.0 } else { 0.0 });
    }

    // Holding the wrong object: let go of it, rising off it.
    if world.held().is_some() {
        return cmd(Vector3::new(p.x, p.y, p.z + STEP), ee_yaw, 1.0);
    }
    let src_x = src.rotation * Vector3::x();
    let src_yaw = src_x.y.atan2(src_x.x);
    let yaw_goal = match src_spec.symmetry {
        GraspSymmetry::Round => ee_yaw,
        GraspSymmetry::Elongated => ee_yaw + wrap(src_yaw - ee_yaw, std::f32::consts::PI),
        GraspSymmetry::Square => ee_yaw + wrap(src_yaw - ee_yaw, std::f32::consts::FRAC_PI_2),
    };
    let grasp_z = src.translation.z.max(WORKSPACE_MIN[2]);
    let xy_err = (src.translation.vector - p).xy().norm();
    let yaw_err = (yaw_goal - ee_yaw).abs();
    // Misalignment in yaw beyond the tolerance keeps the gripper a little higher, as
    // distance does.
    let z_goal = funnel(grasp_z, xy_err + 0.05 * (yaw_err - YAW_READY).max(0.0));
    // Fingers closed on nothing open again while the approach goes on. The motion does not
    // depend on the fingers, which a policy sees only as a few pixels: labels that rose here
    // would teach it to rise wherever its fingers might be closed.
    let ready = open && xy_err <= XY_READY && yaw_err <= YAW_READY && p.z <= grasp_z + Z_READY;
    let goal = Vector3::new(src.translation.x, src.translation.y, z_goal);
    cmd(goal, yaw_goal, if ready { 0.0 } else { 1.0 })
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
