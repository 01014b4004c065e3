//! Physics, grasping, collisions, episodes and the expert.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use verispace_common::Action;
use verispace_sim::objects;
use verispace_sim::world::{CollisionPolicy, Layout, Role, World, WorldConfig, SOURCE_YAW_JITTER};
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};

fn pose(x: f32, y: f32, z: f32, yaw: f32) -> Isometry3<f32> {
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
    )
}

/// A carrot at (0.4, 0.1) with the given yaw, a plate at (0.45, -0.15) and a red ball at
/// (0.3, 0.0).
fn carrot_layout(yaw: f32) -> Layout {
    let carrot = objects::carrot();
    let plate = objects::plate();
    let ball = objects::distractors().remove(0);
    Layout {
        task: Task::Carrot,
        variant: Variant::Nominal,
        objects: vec![
            (
                carrot.clone(),
                Role::Source,
                pose(0.4, 0.1, carrot.rest_height, yaw),
            ),
            (
                plate.clone(),
                Role::Target,
                pose(0.45, -0.15, plate.rest_height, 0.0),
            ),
            (
                ball.clone(),
                Role::Distractor,
                pose(0.3, 0.0, ball.rest_height, 0.0),
            ),
        ],
        pedestals: vec![],
    }
}

/// Moves the tool centre point to `goal` with the given yaw in steps the per-step limit
/// allows, keeping the gripper at `gripper`.
fn move_to(world: &mut World, goal: Vector3<f32>, yaw: f32, gripper: f32) {
    for _ in 0..40 {
        let p = world.ee_pose().translation.vector;
        let x = world.ee_pose().rotation * Vector3::x();
        let d = goal - p;
        let dyaw = yaw - x.y.atan2(x.x);
        if d.norm() < 1e-4 && dyaw.abs() < 1e-4 {
            return;
        }
        world.step(&Action([
            d.x.clamp(-0.04, 0.04),
            d.y.clamp(-0.04, 0.04),
            d.z.clamp(-0.04, 0.04),
            0.0,
            0.0,
            dyaw.clamp(-0.2, 0.2),
            gripper,
        ]));
    }
}

fn settle(world: &mut World, steps: usize) {
    for _ in 0..steps {
        let opening = world.gripper_opening();
        world.step(&Action::hold(opening));
    }
}

#[test]
fn resting_objects_stay_put_and_a_released_object_falls_onto_its_support() {
    let mut world = World::new(&carrot_layout(0.0), WorldConfig::default());
    let before: Vec<_> = (0..3)
        .map(|i| world.object_pose(i).translation.vector)
        .collect();
    settle(&mut world, 20);
    for (i, b) in before.iter().enumerate() {
        let moved = (world.object_pose(i).translation.vector - b).norm();
        assert!(moved < 0.003, "object {i} drifted {moved} m at rest");
    }
    // Grasp the carrot, carry it over the plate 10 cm up, and let go.
    move_to(&mut world, Vector3::new(0.4, 0.1, 0.1), 0.0, 1.0);
    move_to(&mut world, Vector3::new(0.4, 0.1, 0.011), 0.0, 1.0);
    world.step(&Action::hold(0.0));
    assert_eq!(world.held(), Some(0), "an aligned, centred grasp holds");
    move_to(&mut world, Vector3::new(0.45, -0.15, 0.12), 0.0, 0.0);
    let carried = world.object_pose(0).translation.vector;
    assert!(
        (carried.z - 0.12).abs() < 0.01,
        "the held carrot follows the gripper: {carried}"
    );
    world.step(&Action::hold(1.0));
    assert_eq!(world.held(), None);
    settle(&mut world, 5);
    let z = world.object_pose(0).translation.z;
    let plate_top = 2.0 * objects::plate().rest_height;
    assert!(
        (z - (plate_top + objects::carrot().rest_height)).abs() < 0.004,
        "the released carrot rests on the plate: z = {z}"
    );
    assert!(world.source_on_target());
}

/// A world with the carrot at `carrot_yaw` after the open gripper went to `at` (yaw 0) and
/// closed there.
fn close_on_carrot(carrot_yaw: f32, at: Vector3<f32>) -> World {
    let mut world = World::new(&carrot_layout(carrot_yaw), WorldConfig::default());
    move_to(&mut world, at, 0.0, 1.0);
    world.step(&Action::hold(0.0));
    world
}

#[test]
fn a_grasp_needs_the_object_between_the_fingers_and_aligned() {
    // Off by 3 cm across the fingers, the carrot still fits between them: the closing fingers
    // hold it and push it onto their centre line.
    let world = close_on_carrot(0.0, Vector3::new(0.4, 0.13, 0.011));
    assert_eq!(
        world.held(),
        Some(0),
        "a carrot between the fingers is held"
    );
    let across = world.object_pose(0).translation.y - world.ee_pose().translation.y;
    assert!(
        across.abs() < 1e-3,
        "the held carrot is centred: {across} m off"
    );

    // Off by 7 cm, it lies outside the fingers: they close on air.
    let world = close_on_carrot(0.0, Vector3::new(0.4, 0.17, 0.011));
    assert_eq!(
        world.held(),
        None,
        "an object outside the fingers must not hold"
    );

    // Off by 3 cm along the fingers' width beyond the carrot's grip section: not under them.
    let world = close_on_carrot(0.0, Vector3::new(0.46, 0.1, 0.011));
    assert_eq!(
        world.held(),
        None,
        "an object beside the fingers must not hold"
    );

    // Turned 25 degrees from the fingers, the closing fingers turn it square and hold it.
    let world = close_on_carrot(25f32.to_radians(), Vector3::new(0.4, 0.1, 0.011));
    assert_eq!(world.held(), Some(0), "a slightly turned carrot is held");
    let x = world.object_pose(0).rotation * Vector3::x();
    let yaw = x.y.atan2(x.x);
    assert!(
        yaw.abs() < 1e-3,
        "the held carrot is square to the fingers: yaw {yaw}"
    );

    // Turned 60 degrees, it does not fit between the fingers: no grasp.
    let world = close_on_carrot(std::f32::consts::FRAC_PI_3, Vector3::new(0.4, 0.1, 0.011));
    assert_eq!(
        world.held(),
        None,
        "a misaligned grasp on an elongated object must not hold"
    );

    // The same yaw error on the round ball does not matter.
    let mut world = World::new(&carrot_layout(0.0), WorldConfig::default());
    move_to(
        &mut world,
        Vector3::new(0.3, 0.0, 0.1),
        std::f32::consts::FRAC_PI_3,
        1.0,
    );
    move_to(
        &mut world,
        Vector3::new(0.3, 0.0, 0.02),
        std::f32::consts::FRAC_PI_3,
        1.0,
    );
    world.step(&Action::hold(0.0));
    assert_eq!(
        world.held(),
        Some(2),
        "a centred grasp on the ball holds at any yaw"
    );
}

#[test]
fn sweeping_through_an_object_knocks_it_away_or_fails_the_episode() {
    // Knock: sweep the open gripper low through the ball at (0.3, 0.0).
    let mut world = World::new(&carrot_layout(0.0), WorldConfig::default());
    move_to(&mut world, Vector3::new(0.3, 0.1, 0.02), 0.0, 1.0);
    move_to(&mut world, Vector3::new(0.3, -0.1, 0.02), 0.0, 1.0);
    let ball = world.object_pose(2).translation.vector;
    assert!(
        (ball.xy() - Vector3::new(0.3, 0.0, 0.0).xy()).norm() > 0.02,
        "the ball was not pushed: {ball}"
    );
    assert!(world.collisions() > 0);
    assert!(world.failure().is_none());

    // Fail: the same sweep ends the episode at the first contact.
    let config = WorldConfig {
        collision: CollisionPolicy::Fail,
        ..WorldConfig::default()
    };
    let mut world = World::new(&carrot_layout(0.0), config);
    move_to(&mut world, Vector3::new(0.3, 0.1, 0.02), 0.0, 1.0);
    move_to(&mut world, Vector3::new(0.3, -0.1, 0.02), 0.0, 1.0);
    let reason = world.failure().expect("the collision fails the episode");
    assert!(reason.contains("red ball"), "{reason}");
}

#[test]
fn the_arm_stops_at_the_table_and_a_held_object_pressed_into_it_slips() {
    let mut world = World::new(&carrot_layout(0.0), WorldConfig::default());
    move_to(&mut world, Vector3::new(0.4, 0.1, 0.1), 0.0, 1.0);
    move_to(&mut world, Vector3::new(0.4, 0.1, 0.011), 0.0, 1.0);
    world.step(&Action::hold(0.0));
    assert_eq!(world.held(), Some(0));
    // Tilting while pressing down drives the carrot's end into the table.
    for _ in 0..6 {
        world.step(&Action([0.0, 0.0, -0.05, 0.0, 0.25, 0.0, 0.0]));
    }
    assert_eq!(
        world.held(),
        None,
        "the pressed carrot slipped out of the fingers"
    );
    let z = world.object_pose(0).translation.z;
    assert!(z > 0.0, "the carrot stays above the table: {z}");
}

#[test]
fn the_same_seed_gives_the_same_episode() {
    let run = |seed: u64| {
        let mut ep = Episode::new(Task::Stack, Variant::Nominal, seed, &EnvConfig::default());
        for _ in 0..25 {
            let a = expert::act(ep.world());
            ep.step(&a);
        }
        (ep.render().rgb, ep.privileged())
    };
    let (rgb_a, state_a) = run(7);
    let (rgb_b, state_b) = run(7);
    assert_eq!(
        state_a, state_b,
        "object poses differ between identical runs"
    );
    assert!(rgb_a == rgb_b, "frames differ between identical runs");
    let (_, state_c) = run(8);
    assert_ne!(state_a, state_c, "another seed gives another layout");
}

#[test]
fn a_copied_episode_runs_on_as_the_original_and_counts_what_an_action_costs() {
    let mut ep = Episode::new(Task::Carrot, Variant::Nominal, 3, &EnvConfig::default());
    for _ in 0..8 {
        let a = expert::act(ep.world());
        ep.step(&a);
    }
    // The copy simulates on exactly as the original does, mid-approach.
    let mut copy = ep.clone();
    for _ in 0..12 {
        let a = expert::act(ep.world());
        ep.step(&a);
        copy.step(&a);
    }
    assert_eq!(ep.privileged(), copy.privileged(), "the copy diverged");
    assert_eq!(ep.step_index(), copy.step_index());

    // The expert's own action costs what the rest of its run takes, and asking leaves the
    // episode untouched.
    let before = ep.privileged();
    let a = expert::act(ep.world());
    let cost = ep
        .expert_steps_after(&a)
        .expect("the expert finishes this episode");
    assert_eq!(
        ep.privileged(),
        before,
        "counting stepped the episode itself"
    );
    let mut rest = 0;
    while !ep.success() {
        assert!(!ep.done(), "the expert failed the episode");
        let a = expert::act(ep.world());
        ep.step(&a);
        rest += 1;
    }
    assert_eq!(cost, rest);
}

#[test]
fn a_step_away_from_the_object_costs_the_expert_steps_and_an_early_close_does_not() {
    let ep = Episode::new(Task::Carrot, Variant::Nominal, 3, &EnvConfig::default());
    let a = expert::act(ep.world());
    let expert_cost = ep.expert_steps_after(&a).expect("the expert finishes");
    let mut away = a;
    for d in 0..3 {
        away.0[d] = -a.0[d];
    }
    let away_cost = ep.expert_steps_after(&away).expect("the expert recovers");
    assert!(
        away_cost > expert_cost,
        "a step away cost {away_cost} steps, the expert's own action {expert_cost}"
    );
    // The fingers open again within the next step, so closing far from anything costs the
    // expert nothing: the count measures what a step does to the task, not whether it is
    // the expert's.
    let mut close = a;
    close.0[6] = 0.0;
    assert!(a.0[6] > 0.5, "the expert starts with the gripper open");
    assert_eq!(ep.expert_steps_after(&close), Some(expert_cost));
}

#[test]
fn a_lead_drives_the_steps_after_the_candidate_before_the_expert_finishes() {
    let ep = Episode::new(Task::Carrot, Variant::Nominal, 3, &EnvConfig::default());
    let a = expert::act(ep.world());
    let expert_cost = ep.expert_steps_after(&a).expect("the expert finishes");
    let as_expert = ep.steps_after(&a, 5, |e| Ok::<_, ()>(expert::act(e.world())));
    assert_eq!(
        as_expert,
        Ok(Some(expert_cost)),
        "the expert as its own lead"
    );
    // A lead that holds the arm still delays the expert by exactly its steps.
    let mut led = 0;
    let waited = ep.steps_after(&a, 5, |e| {
        led += 1;
        Ok::<_, ()>(Action::hold(e.world().gripper_opening()))
    });
    assert_eq!(led, 5);
    assert_eq!(waited, Ok(Some(expert_cost + 5)));
    // The lead's error ends the count.
    assert_eq!(
        ep.steps_after(&a, 5, |_| Err("no action")),
        Err("no action")
    );
}

#[test]
fn layouts_have_one_to_three_distractors_and_no_overlaps() {
    for seed in 0..50 {
        let layout = Layout::sample(Task::Spoon, Variant::Nominal, seed);
        let distractors = layout
            .objects
            .iter()
            .filter(|o| o.1 == Role::Distractor)
            .count();
        assert!((1..=3).contains(&distractors), "seed {seed}: {distractors}");
        for (i, a) in layout.objects.iter().enumerate() {
            for b in &layout.objects[i + 1..] {
                let d = (a.2.translation.vector - b.2.translation.vector)
                    .xy()
                    .norm();
                assert!(
                    d > a.0.footprint_radius + b.0.footprint_radius,
                    "seed {seed} overlaps"
                );
            }
        }
    }
}

#[test]
fn the_source_lies_in_one_of_two_orientations_a_quarter_turn_apart() {
    let mut turned = 0;
    for seed in 0..200 {
        let layout = Layout::sample(Task::Carrot, Variant::Nominal, seed);
        let source = layout.objects.iter().find(|o| o.1 == Role::Source).unwrap();
        let (_, _, yaw) = source.2.rotation.euler_angles();
        let quarter = std::f32::consts::FRAC_PI_2;
        let off = if yaw.abs() <= SOURCE_YAW_JITTER {
            yaw
        } else {
            turned += 1;
            yaw - quarter
        };
        assert!(
            off.abs() <= SOURCE_YAW_JITTER,
            "seed {seed}: source yaw {yaw} is neither near 0 nor near a quarter turn"
        );
    }
    assert!(
        (70..=130).contains(&turned),
        "{turned} of 200 layouts turn the source"
    );
}

#[test]
fn out_of_distribution_variants_change_what_they_say() {
    let raised = Layout::sample(Task::Carrot, Variant::RaisedTwo, 3);
    assert_eq!(raised.pedestals.len(), 2);
    let plate = raised.objects.iter().find(|o| o.1 == Role::Target).unwrap();
    let expected = 4.0 * objects::PEDESTAL_HALF[2] + objects::plate().rest_height;
    assert!((plate.2.translation.z - expected).abs() < 1e-6);

    let seen: Vec<&str> = objects::distractors().iter().map(|o| o.name).collect();
    for seed in 0..20 {
        let unseen = Layout::sample(Task::Carrot, Variant::UnseenObjects, seed);
        for o in unseen.objects.iter().filter(|o| o.1 == Role::Distractor) {
            assert!(
                !seen.contains(&o.0.name),
                "{} is a training distractor",
                o.0.name
            );
        }
    }

    let nominal = Episode::new(Task::Carrot, Variant::Nominal, 3, &EnvConfig::default());
    let noisy = Episode::new(Task::Carrot, Variant::SensorNoise, 3, &EnvConfig::default());
    assert_ne!(nominal.camera().extrinsics(), noisy.camera().extrinsics());
    let frame = noisy.render();
    let holes = frame.depth.iter().filter(|d| **d == 0.0).count();
    assert!(holes > 0, "noisy depth has dropouts");
    let obs = noisy.observation("sim-0", &frame, 0);
    assert_eq!(
        obs.camera.depth.encoding,
        verispace_common::DepthEncoding::U16
    );
}

#[test]
fn the_expert_succeeds_on_every_task() {
    // 100 seeds per task, as the issue asks; the expert must reach 95 %.
    for task in Task::ALL {
        let mut successes = 0;
        for seed in 0..100 {
            let mut ep = Episode::new(task, Variant::Nominal, seed, &EnvConfig::default());
            while !ep.done() {
                let a = expert::act(ep.world());
                ep.step(&a);
            }
            successes += ep.success() as usize;
        }
        assert!(successes >= 95, "{task}: expert succeeded {successes}/100");
    }
}

#[test]
fn the_expert_opens_fingers_closed_on_nothing_without_leaving_its_approach() {
    let layout = carrot_layout(0.0);
    let mut closed = World::new(&layout, WorldConfig::default());
    closed.step(&Action([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]));
    assert!(closed.gripper_opening() < 0.5 && closed.held().is_none());
    let open = World::new(&layout, WorldConfig::default());
    let (a, b) = (expert::act(&closed), expert::act(&open));
    assert_eq!(a.0[6], 1.0, "the closed fingers open");
    // (The closing step itself may turn the gripper by a hair, hence the tolerance.)
    assert!(
        a.0[..6]
            .iter()
            .zip(&b.0[..6])
            .all(|(x, y)| (x - y).abs() < 1e-3),
        "the motion is the one the expert makes with open fingers: {a:?} against {b:?}"
    );
    assert!(a.0[2] < 0.0, "the approach descends from home: {a:?}");
}
