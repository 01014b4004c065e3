//! The ceiling that any verifier has with the base policy's samples: on the evaluation seeds,
//! each step samples `k` candidates at temperature `tau` and executes the one nearest the
//! scripted expert's action by the distance `verispace train` labels its preference pairs with
//! (`normalised_rmse` over its default `--label-dims`: translation, yaw and gripper), then
//! reports the success per task.
//! `cargo run --release --example oracle_selection -- CHECKPOINT K TAU EPISODES`.

use rand::SeedableRng;
use verispace_cli::bench::sim::EVAL_FIRST_SEED;
use verispace_cli::train::normalised_rmse;
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let policy = verispace_nn::policy::load_checkpoint(
        std::path::Path::new(&args[1]),
        &candle_core::Device::Cpu,
    )?;
    let k: usize = args[2].parse()?;
    let tau: f32 = args[3].parse()?;
    let episodes: u64 = args[4].parse()?;
    let stats = policy.action_tokenizer().stats().clone();
    let label_dims = verispace_cli::train::DEFAULT_LABEL_DIMS;
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut total = 0;
    for task in Task::ALL {
        let mut successes = 0;
        for seed in EVAL_FIRST_SEED..EVAL_FIRST_SEED + episodes {
            let mut ep = Episode::new(task, Variant::Nominal, seed, &EnvConfig::default());
            while !ep.done() {
                let frame = ep.render();
                let input =
                    policy.input(&frame.rgb, frame.width, frame.height, task.instruction())?;
                let candidates = policy.sample(&input, k, tau, &mut rng)?;
                let e = expert::act(ep.world());
                let distance = |a| normalised_rmse(a, &e, &stats, &label_dims);
                let best = candidates
                    .iter()
                    .min_by(|a, b| distance(a).total_cmp(&distance(b)))
                    .expect("k >= 1");
                ep.step(best);
            }
            successes += ep.success() as usize;
        }
        total += successes;
        println!("{}: {successes}/{episodes}", task.slug());
    }
    println!("all: {total}/{}", 4 * episodes);
    Ok(())
}
