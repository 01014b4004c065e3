//! Reasoning annotations from privileged state: the documented example, and the facts the
//! text states.

use verispace_common::Action;
use verispace_sim::annotate::annotate;
use verispace_sim::world::Role;
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};

fn episode() -> Episode {
    Episode::new(
        Task::Carrot,
        Variant::Nominal,
        1_000_000,
        &EnvConfig::default(),
    )
}

#[test]
fn the_documented_example_is_what_the_annotator_writes() {
    let ep = episode();
    let frame = ep.render();
    let a = expert::act(ep.world());
    let n = annotate(
        Task::Carrot,
        ep.world(),
        ep.camera(),
        Some(&frame.depth),
        &a,
    );
    assert_eq!(
        n.grounding,
        "The carrot is visible in the lower left of the image, at x 55 cm, y -19 cm, 0 cm above \
         the table. The plate is visible in the centre of the image, at x 43 cm, y -9 cm."
    );
    assert_eq!(
        n.relations,
        "Now the carrot is 11 cm in front of and 10 cm right of the plate, 1 cm higher. The \
         gripper is open, 19 cm above and 31 cm from the carrot. Goal: the carrot rests on the \
         plate."
    );
    assert_eq!(
        n.effect,
        "The action moves the gripper 3 cm forward, 3 cm right and 3 cm down, turns it 14 \
         degrees to the left, keeps it open, and brings it from 36 cm to 31 cm from the carrot. \
         Collision risk is low."
    );
}

#[test]
fn once_the_source_is_held_the_next_subgoal_is_the_target() {
    let mut ep = episode();
    while ep.world().held().is_none() && !ep.done() {
        let a = expert::act(ep.world());
        ep.step(&a);
    }
    assert!(ep.world().held().is_some(), "the expert grasps the carrot");
    let a = expert::act(ep.world());
    let n = annotate(Task::Carrot, ep.world(), ep.camera(), None, &a);
    assert!(
        n.relations.contains("The gripper holds the carrot"),
        "{}",
        n.relations
    );
    assert!(n.effect.contains("from the plate"), "{}", n.effect);
    assert!(n.effect.contains("keeps it closed"), "{}", n.effect);
}

#[test]
fn covered_objects_are_not_visible_and_a_dive_into_a_distractor_is_risky() {
    let ep = episode();
    let frame = ep.render();
    // Something 1 cm in front of the lens covers every pixel.
    let covered = vec![0.01; frame.depth.len()];
    let n = annotate(
        Task::Carrot,
        ep.world(),
        ep.camera(),
        Some(&covered),
        &Action::hold(1.0),
    );
    assert!(
        n.grounding.contains("The carrot is not visible"),
        "{}",
        n.grounding
    );
    assert!(
        n.grounding.contains("The plate is not visible"),
        "{}",
        n.grounding
    );
    assert!(
        n.effect.contains("keeps the gripper in place"),
        "{}",
        n.effect
    );

    let world = ep.world();
    let distractor = world
        .objects()
        .iter()
        .position(|o| o.role == Role::Distractor)
        .expect("every layout has a distractor");
    let d = world.object_pose(distractor).translation.vector - world.ee_pose().translation.vector;
    let dive = Action([d.x, d.y, d.z, 0.0, 0.0, 0.0, 1.0]);
    let n = annotate(Task::Carrot, world, ep.camera(), Some(&frame.depth), &dive);
    assert!(
        n.effect.ends_with("Collision risk is high."),
        "{}",
        n.effect
    );
}
