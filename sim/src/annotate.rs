//! Reasoning annotations for spatially-grounded action reasoning (SGAR), written from the
//! simulator's privileged state. The paper builds them with Depth-Anything, Grounding DINO and
//! SpatialRGPT; here the object poses are known exactly, so the text is templated from them.
//!
//! Directions are the robot's: forward is +x (away from the base), left is +y, up is +z.
//! Distances are in centimetres, rounded to the nearest one; heights compare object centres.
//! The annotation of the expert's first action on "put carrot on plate", seed 1000000 (checked
//! by `sim/tests/annotate.rs`), reads:
//!
//! ```text
//! The carrot is visible in the lower left of the image, at x 55 cm, y -19 cm, 0 cm above the
//! table. The plate is visible in the centre of the image, at x 43 cm, y -9 cm.
//!
//! Now the carrot is 11 cm in front of and 10 cm right of the plate, 1 cm higher. The gripper
//! is open, 19 cm above and 31 cm from the carrot. Goal: the carrot rests on the plate.
//!
//! The action moves the gripper 3 cm forward, 3 cm right and 3 cm down, turns it 14 degrees to
//! the left, keeps it open, and brings it from 36 cm to 31 cm from the carrot. Collision risk
//! is low.
//! ```

use nalgebra::{Isometry3, Point3, Vector3};
use verispace_common::Action;

use crate::render::PinholeCamera;
use crate::task::Task;
use crate::world::{Role, World};

/// The three steps' text for one candidate.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Annotation {
    /// Step 1: the task's objects, whether each is visible, where.
    pub grounding: String,
    /// Step 2: relations now and in the goal state.
    pub relations: String,
    /// Step 3: what the candidate does to them.
    pub effect: String,
}

fn cm(metres: f32) -> i32 {
    (metres * 100.0).round() as i32
}

/// Where in the image a pixel lies, in words.
fn region(u: f32, v: f32, width: usize, height: usize) -> &'static str {
    let col = ((u / width as f32) * 3.0).floor().clamp(0.0, 2.0) as usize;
    let row = ((v / height as f32) * 3.0).floor().clamp(0.0, 2.0) as usize;
    [
        ["upper left", "upper centre", "upper right"],
        ["left", "centre", "right"],
        ["lower left", "lower centre", "lower right"],
    ][row][col]
}

/// "5 cm behind and 21 cm left of" for the offset `d` of one thing from another.
fn offset_words(d: Vector3<f32>) -> String {
    let mut parts = Vec::new();
    let (x, y) = (cm(d.x), cm(d.y));
    if x != 0 {
        parts.push(format!(
            "{} cm {}",
            x.abs(),
            if x > 0 { "in front of" } else { "behind" }
        ));
    }
    if y != 0 {
        parts.push(format!(
            "{} cm {}",
            y.abs(),
            if y > 0 { "left of" } else { "right of" }
        ));
    }
    if parts.is_empty() {
        "right over".to_string()
    } else {
        parts.join(" and ")
    }
}

fn height_words(dz: f32) -> String {
    match cm(dz) {
        0 => "at the same height".to_string(),
        z if z > 0 => format!("{z} cm higher"),
        z => format!("{} cm lower", -z),
    }
}

/// The goal state of `task` in words.
pub fn goal(task: Task) -> &'static str {
    match task {
        Task::Carrot => "the carrot rests on the plate",
        Task::Eggplant => "the eggplant lies inside the yellow basket",
        Task::Stack => "the green block sits on top of the yellow block",
        Task::Spoon => "the spoon rests on the towel",
    }
}

/// Writes the annotation of `candidate` in `world`, as seen through `camera`; `depth` (the
/// rendered frame's) decides visibility when given: an object is visible when its centre
/// projects into the image and nothing nearer covers that pixel.
pub fn annotate(
    task: Task,
    world: &World,
    camera: &PinholeCamera,
    depth: Option<&[f32]>,
    candidate: &Action,
) -> Annotation {
    let s = world.find(Role::Source);
    let t = world.find(Role::Target);
    let src = world.object_pose(s);
    let tgt = world.object_pose(t);
    let src_name = world.objects()[s].spec.name;
    let tgt_name = world.objects()[t].spec.name;

    let describe = |name: &str, pose: &Isometry3<f32>, rest: f32, with_height: bool| {
        let p = Point3::from(pose.translation.vector);
        let seen = camera.project(&p).filter(|(u, v, z)| {
            let inside =
                *u >= 0.0 && *v >= 0.0 && *u < camera.width as f32 && *v < camera.height as f32;
            inside
                && depth.is_none_or(|d| {
                    let i = v.floor() as usize * camera.width + u.floor() as usize;
                    // Uncovered: the pixel sees the object's front, not something much nearer.
                    d[i] == 0.0 || d[i] > z - 0.05
                })
        });
        let place = format!("at x {} cm, y {} cm", cm(p.x), cm(p.y));
        let lift = if with_height {
            format!(", {} cm above the table", cm(p.z - rest).max(0))
        } else {
            String::new()
        };
        match seen {
            Some((u, v, _)) => format!(
                "The {name} is visible in the {} of the image, {place}{lift}.",
                region(u, v, camera.width, camera.height)
            ),
            None => format!("The {name} is not visible in the image; it is {place}{lift}."),
        }
    };
    let src_rest = world.objects()[s].spec.rest_height;
    let tgt_rest = world.objects()[t].spec.rest_height;
    let grounding = format!(
        "{} {}",
        describe(src_name, &src, src_rest, true),
        describe(tgt_name, &tgt, tgt_rest, false)
    );

    let ee = world.ee_pose().translation.vector;
    let held = world.held() == Some(s);
    let open = world.gripper_opening() >= 0.5;
    let gripper = if held {
        format!("The gripper holds the {src_name}")
    } else {
        let to_src = ee - src.translation.vector;
        format!(
            "The gripper is {}, {} cm above and {} cm from the {src_name}",
            if open { "open" } else { "closed" },
            cm(to_src.z),
            cm(to_src.xy().norm())
        )
    };
    let d = src.translation.vector - tgt.translation.vector;
    let relations = format!(
        "Now the {src_name} is {} the {tgt_name}, {}. {gripper}. Goal: {}.",
        offset_words(d),
        height_words(d.z),
        goal(task)
    );

    // Step 3: the candidate's motion and what it does to the distance to the next subgoal
    // (the source while not holding it, the target once held).
    let a = candidate.0;
    let mut motion = Vec::new();
    for (v, plus, minus) in [
        (a[0], "forward", "back"),
        (a[1], "left", "right"),
        (a[2], "up", "down"),
    ] {
        let c = cm(v);
        if c != 0 {
            motion.push(format!(
                "{} cm {}",
                c.abs(),
                if c > 0 { plus } else { minus }
            ));
        }
    }
    let moves = if motion.is_empty() {
        "keeps the gripper in place".to_string()
    } else {
        format!("moves the gripper {}", join_words(&motion))
    };
    // A positive yaw turns the gripper counter-clockwise seen from above: to the left.
    let yaw = (a[5].to_degrees()).round() as i32;
    let turn = match yaw {
        0 => String::new(),
        y => format!(
            ", turns it {} degree{} to the {}",
            y.abs(),
            if y.abs() == 1 { "" } else { "s" },
            if y > 0 { "left" } else { "right" }
        ),
    };
    let closes = a[6] < 0.5;
    let grip = match (open, closes) {
        (true, true) => "closes it",
        (true, false) => "keeps it open",
        (false, true) => "keeps it closed",
        (false, false) => "opens it",
    };
    let (goal_name, goal_point) = if held {
        (tgt_name, tgt.translation.vector)
    } else {
        (src_name, src.translation.vector)
    };
    let after = ee + Vector3::new(a[0], a[1], a[2]);
    let before_d = cm((ee - goal_point).norm());
    let after_d = cm((after - goal_point).norm());
    // A low gripper that moves sideways, or any motion below the top of an object it is not
    // reaching for, risks a collision.
    let risky = (0..world.objects().len()).any(|i| {
        if i == s || (held && i == t) {
            return false;
        }
        let o = world.object_pose(i).translation.vector;
        let top = o.z + world.objects()[i].spec.rest_height;
        (after - o).xy().norm() < world.objects()[i].spec.footprint_radius + 0.02
            && after.z < top + 0.01
    });
    let effect = format!(
        "The action {moves}{turn}, {grip}, and brings it from {before_d} cm to {after_d} cm from the {goal_name}. Collision risk is {}.",
        if risky { "high" } else { "low" }
    );
    Annotation {
        grounding,
        relations,
        effect,
    }
}

fn join_words(parts: &[String]) -> String {
    match parts {
        [] => String::new(),
        [one] => one.clone(),
        [rest @ .., last] => format!("{} and {last}", rest.join(", ")),
    }
}
