//! The object catalogue: what each object looks like, how it collides and how it is grasped.
//!
//! Every object is a rigid body built from one or more primitive parts. A part is both a
//! collider and a renderable surface, so what the camera sees is exactly what the physics
//! simulates. Body frames sit at the object's geometric centre, so an object rests on the
//! table with its centre at `rest_height`.

use rapier3d::prelude::{Isometry, SharedShape, Vector};

/// An RGB albedo, each channel in `[0, 1]`.
pub type Colour = [f32; 3];

/// One primitive of an object, in the object's body frame.
#[derive(Clone)]
pub struct Part {
    pub shape: SharedShape,
    pub pose: Isometry<f32>,
    pub colour: Colour,
}

/// How the fingers must meet an object for a grasp to hold.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GraspSymmetry {
    /// Any yaw works (balls, upright cylinders).
    Round,
    /// The fingers must close across the object's narrow side: the gripper's x axis must follow
    /// the object's long x axis within the yaw tolerance, modulo half a turn.
    Elongated,
    /// Box-like: the fingers must close on a pair of faces, modulo a quarter turn.
    Square,
}

/// A kind of object and everything the simulator needs to know about it.
#[derive(Clone)]
pub struct ObjectSpec {
    pub name: &'static str,
    pub parts: Vec<Part>,
    /// Height of the body frame above the surface it rests on.
    pub rest_height: f32,
    /// Radius of the object's footprint, for non-overlapping layouts.
    pub footprint_radius: f32,
    /// Half the object's width across the fingers when grasped as intended.
    pub grip_half_width: f32,
    pub symmetry: GraspSymmetry,
    /// Half extents of the footprint that counts as "on" this object, in its body frame
    /// (used when the object is a target).
    pub support_half_extents: [f32; 2],
    /// Height of the supporting surface above the body frame (the plate's top, the basket's
    /// floor), used when the object is a target.
    pub support_height: f32,
    /// Density in kg/m^3; targets are heavier so that a light touch does not slide them.
    pub density: f32,
}

fn part(shape: SharedShape, pose: Isometry<f32>, colour: Colour) -> Part {
    Part {
        shape,
        pose,
        colour,
    }
}

fn at(x: f32, y: f32, z: f32) -> Isometry<f32> {
    Isometry::translation(x, y, z)
}

/// parry's cylinders and cones stand along their local y axis; this turns them upright.
fn upright(x: f32, y: f32, z: f32) -> Isometry<f32> {
    Isometry::new(
        Vector::new(x, y, z),
        Vector::x() * std::f32::consts::FRAC_PI_2,
    )
}

const WOOD: Colour = [0.62, 0.50, 0.38];

/// The table's top is the plane z = 0 of the robot base frame.
pub fn table() -> Part {
    part(
        SharedShape::cuboid(0.5, 0.6, 0.02),
        at(0.4, 0.0, -0.02),
        WOOD,
    )
}

/// The floor below the table, for the pixels that see past it.
pub fn floor() -> Part {
    part(
        SharedShape::cuboid(3.0, 3.0, 0.01),
        at(0.4, 0.0, -0.76),
        [0.33, 0.33, 0.36],
    )
}

/// The robot's base, behind the workspace (render only).
pub fn robot_base() -> Part {
    part(
        SharedShape::cuboid(0.06, 0.09, 0.06),
        at(-0.04, 0.0, 0.06),
        [0.18, 0.18, 0.2],
    )
}

/// A grey cube that raises a target in the out-of-distribution height variants.
pub const PEDESTAL_HALF: [f32; 3] = [0.045, 0.045, 0.02];

pub fn pedestal() -> Part {
    part(
        SharedShape::cuboid(PEDESTAL_HALF[0], PEDESTAL_HALF[1], PEDESTAL_HALF[2]),
        Isometry::identity(),
        [0.55, 0.55, 0.58],
    )
}

pub fn carrot() -> ObjectSpec {
    ObjectSpec {
        name: "carrot",
        // A rounded box rather than a capsule: rapier has no rolling resistance, and a real
        // carrot's taper keeps it from rolling away.
        parts: vec![part(
            SharedShape::round_cuboid(0.035, 0.005, 0.004, 0.007),
            Isometry::identity(),
            [0.95, 0.45, 0.08],
        )],
        rest_height: 0.011,
        footprint_radius: 0.047,
        grip_half_width: 0.012,
        symmetry: GraspSymmetry::Elongated,
        support_half_extents: [0.047, 0.012],
        support_height: 0.012,
        density: 500.0,
    }
}

pub fn plate() -> ObjectSpec {
    ObjectSpec {
        name: "plate",
        parts: vec![part(
            SharedShape::cylinder(0.006, 0.07),
            upright(0.0, 0.0, 0.0),
            [0.92, 0.92, 0.9],
        )],
        rest_height: 0.006,
        footprint_radius: 0.07,
        grip_half_width: 0.07,
        symmetry: GraspSymmetry::Round,
        support_half_extents: [0.06, 0.06],
        support_height: 0.006,
        density: 2000.0,
    }
}

pub fn eggplant() -> ObjectSpec {
    ObjectSpec {
        name: "eggplant",
        parts: vec![part(
            SharedShape::round_cuboid(0.03, 0.008, 0.006, 0.012),
            Isometry::identity(),
            [0.42, 0.16, 0.48],
        )],
        rest_height: 0.018,
        footprint_radius: 0.05,
        grip_half_width: 0.02,
        symmetry: GraspSymmetry::Elongated,
        support_half_extents: [0.05, 0.02],
        support_height: 0.02,
        density: 500.0,
    }
}

const BASKET_HALF: f32 = 0.075;
const BASKET_WALL: f32 = 0.004;
const BASKET_HALF_HEIGHT: f32 = 0.03;

pub fn yellow_basket() -> ObjectSpec {
    let yellow = [0.95, 0.82, 0.18];
    let inner = BASKET_HALF - BASKET_WALL;
    let floor_z = -BASKET_HALF_HEIGHT + BASKET_WALL;
    let mut parts = vec![part(
        SharedShape::cuboid(BASKET_HALF, BASKET_HALF, BASKET_WALL),
        at(0.0, 0.0, floor_z),
        yellow,
    )];
    for s in [-1.0, 1.0] {
        parts.push(part(
            SharedShape::cuboid(BASKET_HALF, BASKET_WALL, BASKET_HALF_HEIGHT),
            at(0.0, s * inner, 0.0),
            yellow,
        ));
        parts.push(part(
            SharedShape::cuboid(BASKET_WALL, BASKET_HALF, BASKET_HALF_HEIGHT),
            at(s * inner, 0.0, 0.0),
            yellow,
        ));
    }
    ObjectSpec {
        name: "yellow basket",
        parts,
        rest_height: BASKET_HALF_HEIGHT,
        footprint_radius: BASKET_HALF * std::f32::consts::SQRT_2,
        grip_half_width: BASKET_HALF,
        symmetry: GraspSymmetry::Square,
        support_half_extents: [inner - BASKET_WALL, inner - BASKET_WALL],
        support_height: floor_z + BASKET_WALL,
        density: 1500.0,
    }
}

fn block(name: &'static str, half: f32, colour: Colour, density: f32) -> ObjectSpec {
    ObjectSpec {
        name,
        parts: vec![part(
            SharedShape::cuboid(half, half, half),
            Isometry::identity(),
            colour,
        )],
        rest_height: half,
        footprint_radius: half * std::f32::consts::SQRT_2,
        grip_half_width: half,
        symmetry: GraspSymmetry::Square,
        support_half_extents: [half, half],
        support_height: half,
        density,
    }
}

pub fn green_block() -> ObjectSpec {
    block("green block", 0.018, [0.2, 0.7, 0.25], 500.0)
}

pub fn yellow_block() -> ObjectSpec {
    block("yellow block", 0.025, [0.95, 0.82, 0.18], 2000.0)
}

pub fn spoon() -> ObjectSpec {
    let steel = [0.72, 0.74, 0.8];
    ObjectSpec {
        name: "spoon",
        parts: vec![
            part(
                SharedShape::cuboid(0.042, 0.006, 0.004),
                at(-0.012, 0.0, -0.001),
                steel,
            ),
            part(
                SharedShape::cylinder(0.005, 0.016),
                upright(0.04, 0.0, 0.0),
                steel,
            ),
        ],
        rest_height: 0.005,
        footprint_radius: 0.056,
        grip_half_width: 0.016,
        symmetry: GraspSymmetry::Elongated,
        support_half_extents: [0.05, 0.012],
        support_height: 0.005,
        density: 800.0,
    }
}

pub fn towel() -> ObjectSpec {
    ObjectSpec {
        name: "towel",
        parts: vec![part(
            SharedShape::cuboid(0.07, 0.06, 0.004),
            Isometry::identity(),
            [0.25, 0.42, 0.82],
        )],
        rest_height: 0.004,
        footprint_radius: 0.092,
        grip_half_width: 0.06,
        symmetry: GraspSymmetry::Square,
        support_half_extents: [0.07, 0.06],
        support_height: 0.004,
        density: 2000.0,
    }
}

fn ball(name: &'static str, radius: f32, colour: Colour) -> ObjectSpec {
    ObjectSpec {
        name,
        parts: vec![part(
            SharedShape::ball(radius),
            Isometry::identity(),
            colour,
        )],
        rest_height: radius,
        footprint_radius: radius,
        grip_half_width: radius,
        symmetry: GraspSymmetry::Round,
        support_half_extents: [radius, radius],
        support_height: radius,
        density: 500.0,
    }
}

fn cylinder(name: &'static str, radius: f32, half_height: f32, colour: Colour) -> ObjectSpec {
    ObjectSpec {
        name,
        parts: vec![part(
            SharedShape::cylinder(half_height, radius),
            upright(0.0, 0.0, 0.0),
            colour,
        )],
        rest_height: half_height,
        footprint_radius: radius,
        grip_half_width: radius,
        symmetry: GraspSymmetry::Round,
        support_half_extents: [radius, radius],
        support_height: half_height,
        density: 500.0,
    }
}

/// Distractors that appear in the training data.
pub fn distractors() -> Vec<ObjectSpec> {
    vec![
        ball("red ball", 0.02, [0.85, 0.15, 0.15]),
        cylinder("teal can", 0.02, 0.03, [0.1, 0.6, 0.6]),
        {
            let mut b = block("brown box", 0.022, [0.55, 0.35, 0.2], 500.0);
            b.parts[0].shape = SharedShape::cuboid(0.03, 0.022, 0.022);
            b.footprint_radius = 0.038;
            b
        },
        cylinder("white cup", 0.028, 0.035, [0.96, 0.96, 0.96]),
    ]
}

/// Distractors with shapes and colours that never appear in the training data.
pub fn unseen_distractors() -> Vec<ObjectSpec> {
    vec![
        ObjectSpec {
            name: "magenta cone",
            parts: vec![part(
                SharedShape::cone(0.03, 0.025),
                upright(0.0, 0.0, 0.0),
                [0.9, 0.2, 0.8],
            )],
            rest_height: 0.03,
            footprint_radius: 0.025,
            grip_half_width: 0.025,
            symmetry: GraspSymmetry::Round,
            support_half_extents: [0.01, 0.01],
            support_height: 0.03,
            density: 500.0,
        },
        {
            let mut b = block("cyan pillar", 0.015, [0.2, 0.9, 0.95], 500.0);
            b.parts[0].shape = SharedShape::cuboid(0.015, 0.015, 0.045);
            b.rest_height = 0.045;
            b
        },
        ball("black ball", 0.028, [0.1, 0.1, 0.12]),
        ObjectSpec {
            name: "lime capsule",
            parts: vec![part(
                SharedShape::capsule_z(0.02, 0.018),
                Isometry::identity(),
                [0.6, 0.92, 0.1],
            )],
            rest_height: 0.038,
            footprint_radius: 0.018,
            grip_half_width: 0.018,
            symmetry: GraspSymmetry::Round,
            support_half_extents: [0.018, 0.018],
            support_height: 0.038,
            density: 500.0,
        },
    ]
}
