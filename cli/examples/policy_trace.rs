//! Where the greedy base policy goes wrong. For every time it closes its open gripper near the
//! source (within 5 cm in xy) without holding anything, it prints the source's offset in the
//! gripper frame (x along the fingers' width, y across them, z up) and the source's yaw
//! relative to the fingers modulo a half turn: the quantities the grasp rule checks. Each
//! episode ends with a line saying whether it grasped and succeeded and how close in xy the
//! gripper came to the source, each task with a summary. `TRACE_STEPS=1` also prints every
//! step: the gripper's offset from the source (from the target once holding it), the policy's
//! action and the expert's.
//! `cargo run --release --example policy_trace -- CHECKPOINT FIRST_SEED EPISODES`.

use nalgebra::Vector3;
use verispace_sim::world::{wrap, Role};
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let policy = verispace_nn::policy::load_checkpoint(
        std::path::Path::new(&args[1]),
        &candle_core::Device::Cpu,
    )?;
    let first: u64 = args[2].parse()?;
    let episodes: u64 = args[3].parse()?;
    let verbose = std::env::var("TRACE_STEPS").is_ok();
    for task in Task::ALL {
        let mut grasped_eps = 0;
        let mut closes_near = 0;
        let mut closes = 0;
        let mut best_xy_sum = 0.0;
        for seed in first..first + episodes {
            let mut ep = Episode::new(task, Variant::Nominal, seed, &EnvConfig::default());
            let s = ep.world().find(Role::Source);
            let t = ep.world().find(Role::Target);
            let mut grasped = false;
            let mut best_xy = f32::MAX;
            while !ep.done() {
                let frame = ep.render();
                let input =
                    policy.input(&frame.rgb, frame.width, frame.height, task.instruction())?;
                let a = policy.greedy(&input)?;
                let w = ep.world();
                let ee = w.ee_pose();
                let holding = w.held() == Some(s);
                let goal = w.object_pose(if holding { t } else { s });
                let d = ee.translation.vector - goal.translation.vector;
                if !holding {
                    best_xy = best_xy.min(d.xy().norm());
                }
                let open = w.gripper_opening() >= 0.5;
                if open && a.0[6] < 0.5 && w.held().is_none() {
                    closes += 1;
                    if d.xy().norm() < 0.015 {
                        closes_near += 1;
                    }
                    if d.xy().norm() < 0.05 {
                        let local = ee.inverse() * goal;
                        let c = local.translation.vector;
                        let x = local.rotation * Vector3::x();
                        let yaw = wrap(x.y.atan2(x.x), std::f32::consts::PI);
                        println!(
                            "{} {seed} step {} closes: source at ({:+.3},{:+.3},{:+.3}) m, yaw {:+.2} rad",
                            task.slug(), ep.step_index(), c.x, c.y, c.z, yaw
                        );
                    }
                }
                if verbose {
                    let e = expert::act(w);
                    println!(
                        "{} {seed} step {:3} {} d=({:+.3},{:+.3},{:+.3}) a=({:+.3},{:+.3},{:+.3} yaw {:+.2} g {:.0}) e=({:+.3},{:+.3},{:+.3} yaw {:+.2} g {:.0})",
                        task.slug(), ep.step_index(), if holding { "H" } else { "-" },
                        d.x, d.y, d.z, a.0[0], a.0[1], a.0[2], a.0[5], a.0[6],
                        e.0[0], e.0[1], e.0[2], e.0[5], e.0[6]
                    );
                }
                grasped |= holding;
                ep.step(&a);
            }
            grasped_eps += grasped as usize;
            best_xy_sum += best_xy;
            println!(
                "{} seed {seed}: grasped {grasped} success {} failure {:?} closest xy {:.3}",
                task.slug(),
                ep.success(),
                ep.world().failure(),
                best_xy
            );
        }
        println!(
            "== {}: grasped {grasped_eps}/{episodes}, closes {closes} of which within 1.5 cm {closes_near}, mean closest xy {:.3}",
            task.slug(),
            best_xy_sum / episodes as f32
        );
    }
    Ok(())
}
