//! Sign agreement of the greedy base policy's translation with the scripted expert over the first
//! 12 steps of 20 seeds per task, stepping with the expert's actions (steps where the expert moves
//! more than 1 cm on an axis). The first table of
//! `docs/experiments/base-policy.md` comes from it:
//! `cargo run --release --example policy_probe -- CHECKPOINT FIRST_SEED`.

use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let policy = verispace_nn::policy::load_checkpoint(
        std::path::Path::new(&args[1]),
        &candle_core::Device::Cpu,
    )?;
    let (mut agree, mut n) = ([0; 3], [0; 3]);
    for task in Task::ALL {
        let base: u64 = args[2].parse()?;
        for seed in base..base + 20 {
            let mut ep = Episode::new(task, Variant::Nominal, seed, &EnvConfig::default());
            for _ in 0..12 {
                let frame = ep.render();
                let input =
                    policy.input(&frame.rgb, frame.width, frame.height, task.instruction())?;
                let a = policy.greedy(&input)?;
                let e = expert::act(ep.world());
                for d in 0..3 {
                    if e.0[d].abs() > 0.01 {
                        n[d] += 1;
                        if a.0[d].signum() == e.0[d].signum() {
                            agree[d] += 1;
                        }
                    }
                }
                ep.step(&e);
            }
        }
    }
    println!(
        "sign agreement dx {}/{} dy {}/{} dz {}/{}",
        agree[0], n[0], agree[1], n[1], agree[2], n[2]
    );
    Ok(())
}
