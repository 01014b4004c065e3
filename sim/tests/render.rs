//! The renderer against known geometry, checked through the observation's own conventions.

use nalgebra::{Isometry3, Matrix4, Point3};
use rapier3d::prelude::SharedShape;
use verispace_sim::objects::{self, Part};
use verispace_sim::render::{self, CameraConfig, PinholeCamera};
use verispace_sim::{EnvConfig, Episode, Task, Variant};

/// Back-projects pixel `(u, v)` at depth `d` the way `docs/protocol.md` defines it: through
/// the pixel centre, z-depth along the optical axis, then the camera-to-base extrinsics.
fn back_project(camera: &PinholeCamera, u: usize, v: usize, d: f32) -> Point3<f32> {
    let k = camera.intrinsics;
    let x = (u as f32 + 0.5 - k.cx) / k.fx * d;
    let y = (v as f32 + 0.5 - k.cy) / k.fy * d;
    let t = Matrix4::from_row_slice(&camera.extrinsics());
    t.transform_point(&Point3::new(x, y, d))
}

fn box_part(half: [f32; 3], colour: [f32; 3]) -> Part {
    Part {
        shape: SharedShape::cuboid(half[0], half[1], half[2]),
        pose: Isometry3::identity(),
        colour,
    }
}

#[test]
fn depth_back_projects_onto_the_table_and_a_box_top_within_2_mm() {
    let camera = PinholeCamera::new(&CameraConfig::default());
    let table = objects::table();
    let top_z = 0.05;
    let block_pose = Isometry3::translation(0.4, 0.05, top_z / 2.0);
    let parts = vec![
        (table.clone(), table.pose),
        (
            box_part([0.04, 0.04, top_z / 2.0], [1.0, 0.0, 0.0]),
            block_pose,
        ),
    ];
    let frame = render::render(&camera, &parts);
    let (mut on_table, mut on_block) = (0, 0);
    for v in 0..frame.height {
        for u in 0..frame.width {
            let d = frame.depth[v * frame.width + u];
            if d == 0.0 {
                continue; // past the table's far edge: nothing to hit in this scene
            }
            let p = back_project(&camera, u, v, d);
            let inside_block = (p.x - 0.4).abs() < 0.038 && (p.y - 0.05).abs() < 0.038;
            if inside_block && p.z > 0.01 {
                // The camera looks down on the box, so interior pixels see its top face.
                assert!(
                    (p.z - top_z).abs() < 0.002,
                    "box top at ({u}, {v}): z = {}",
                    p.z
                );
                on_block += 1;
            } else if (p.x - 0.4).abs() > 0.1 || (p.y - 0.05).abs() > 0.1 {
                // Well away from the box, pixels see the table.
                if p.x > -0.09 && p.x < 0.89 && p.y.abs() < 0.59 {
                    assert!(p.z.abs() < 0.002, "table at ({u}, {v}): z = {}", p.z);
                    on_table += 1;
                }
            }
        }
    }
    assert!(on_block > 100, "too few box pixels: {on_block}");
    assert!(on_table > 10_000, "too few table pixels: {on_table}");
}

#[test]
fn an_object_lands_at_the_pixel_its_projection_gives() {
    let camera = PinholeCamera::new(&CameraConfig::default());
    let table = objects::table();
    let centre = Point3::new(0.45, -0.1, 0.02);
    let parts = vec![
        (table.clone(), table.pose),
        (
            Part {
                shape: SharedShape::ball(0.02),
                pose: Isometry3::identity(),
                colour: [0.0, 0.0, 1.0],
            },
            Isometry3::translation(centre.x, centre.y, centre.z),
        ),
    ];
    let frame = render::render(&camera, &parts);
    let (u, v, depth) = camera.project(&centre).expect("in front of the camera");
    let (u, v) = (u.floor() as usize, v.floor() as usize);
    let px = &frame.rgb[(v * frame.width + u) * 3..][..3];
    assert!(
        px[2] > 100 && px[0] < 30 && px[1] < 30,
        "pixel ({u}, {v}) is {px:?}, not blue"
    );
    // The ray through the centre's pixel meets the front of the ball, up to a radius nearer.
    let d = frame.depth[v * frame.width + u];
    assert!(
        d < depth && d > depth - 0.0205,
        "depth {d} vs centre depth {depth}"
    );
    // Pixels 30 px away see the table, not the ball.
    let far = &frame.rgb[(v * frame.width + u + 30) * 3..][..3];
    assert!(far[2] < 150 || far[0] > 100, "{far:?}");
}

#[test]
fn observations_carry_the_renderer_calibration() {
    let ep = Episode::new(Task::Carrot, Variant::Nominal, 0, &EnvConfig::default());
    let frame = ep.render();
    let obs = ep.observation("sim-0", &frame, 42);
    assert_eq!(obs.camera.width as usize, frame.width);
    assert_eq!(obs.camera.rgb.len(), frame.width * frame.height * 3);
    assert_eq!(obs.camera.depth.metres(), frame.depth);
    assert_eq!(obs.camera.extrinsics, ep.camera().extrinsics());
    assert_eq!(obs.instruction, "put carrot on plate");
    verispace_common::validate::check_observation(&obs, &Default::default())
        .expect("the simulator's observations pass the fabric's validation");
}

#[test]
fn a_camera_rebuilt_from_its_calibration_projects_the_same() {
    let mut rng: rand::rngs::StdRng = rand::SeedableRng::seed_from_u64(3);
    let camera = PinholeCamera::jittered(&CameraConfig::default(), 0.03, &mut rng);
    let k = camera.intrinsics;
    let rebuilt = PinholeCamera::from_calibration(
        camera.width,
        camera.height,
        [k.fx, k.fy, k.cx, k.cy],
        &camera.extrinsics(),
    );
    for p in [
        Point3::new(0.45, -0.1, 0.02),
        Point3::new(0.3, 0.2, 0.15),
        Point3::new(0.6, 0.0, 0.0),
    ] {
        let (a, b) = (camera.project(&p).unwrap(), rebuilt.project(&p).unwrap());
        assert!(
            (a.0 - b.0).abs() < 1e-3 && (a.1 - b.1).abs() < 1e-3 && (a.2 - b.2).abs() < 1e-5,
            "{a:?} vs {b:?}"
        );
    }
}

#[test]
fn a_raised_object_casts_a_shadow_that_moves_away_with_its_height() {
    let camera = PinholeCamera::new(&CameraConfig::default());
    let table = objects::table();
    let bare = render::render(&camera, &[(table.clone(), table.pose)]);
    // The shadowed table pixels (seen unoccluded, but darker than on the bare table) and the
    // horizontal distance of their centroid from the box.
    let shadow = |height: f32| {
        let parts = vec![
            (table.clone(), table.pose),
            (
                box_part([0.02, 0.02, 0.02], [0.9, 0.9, 0.9]),
                Isometry3::translation(0.4, 0.0, height),
            ),
        ];
        let frame = render::render(&camera, &parts);
        let (mut n, mut sum) = (0, nalgebra::Vector2::zeros());
        for i in 0..frame.width * frame.height {
            let unoccluded = (frame.depth[i] - bare.depth[i]).abs() < 1e-5 && bare.depth[i] > 0.0;
            if unoccluded && frame.rgb[i * 3] + 10 < bare.rgb[i * 3] {
                let (u, v) = (i % frame.width, i / frame.width);
                let p = back_project(&camera, u, v, frame.depth[i]);
                assert!(p.z.abs() < 0.002, "a shadow off the table at ({u}, {v})");
                n += 1;
                sum += p.xy().coords;
            }
        }
        let centroid = sum / n.max(1) as f32;
        (
            n,
            centroid,
            (centroid - nalgebra::Vector2::new(0.4, 0.0)).norm(),
        )
    };
    let (low_pixels, _, low_offset) = shadow(0.03);
    let (high_pixels, high_centroid, high_offset) = shadow(0.15);
    assert!(
        low_pixels > 30 && high_pixels > 30,
        "{low_pixels} / {high_pixels} shadow pixels"
    );
    assert!(
        high_offset > low_offset + 0.03,
        "the shadow's offset does not grow with height: {low_offset} m at 3 cm, {high_offset} m at 15 cm"
    );
    // Under parallel light a box's shadow is symmetric about its centre's shadow; at 15 cm the
    // box hides none of it from the camera, so the centroid is that point.
    let predicted = render::table_shadow(Point3::new(0.4, 0.0, 0.15));
    assert!(
        (high_centroid - predicted.xy().coords).norm() < 0.005,
        "shadow centroid {high_centroid:?}, table_shadow says {predicted:?}"
    );
}
