//! Where a verifier's choices lose against the oracle's: on the evaluation seeds, each step
//! samples `k` candidates at temperature `tau`, the verifier picks one and the episode executes
//! it (as VeriSpace does); at every step the chosen candidate is compared with the greedy
//! action, a uniformly random candidate (the mean over all of them), and the oracle (the one
//! nearest the scripted expert's action), by the distance `verispace train` labels with and by
//! the two things that decide a grasp: the gripper command (wrong, and of that, closed where
//! the expert keeps it open) and the translation error. For the verifier's early closes with
//! nothing held it also prints how far the end effector is from the source object.
//! With `GATE` = `greedy` the verifier ranks only the candidates whose gripper command agrees
//! with the greedy action's (all of them when none does); with `majority` the choice is the
//! fabric's `gripper-majority` selection.
//! `cargo run --release --example selection_quality -- POLICY VERIFIER K TAU EPISODES [GATE]`.

use rand::SeedableRng;
use verispace_cli::bench::sim::EVAL_FIRST_SEED;
use verispace_cli::train::normalised_rmse;
use verispace_common::action::GRIPPER;
use verispace_common::selection::{gripper_open, Selection, Selector};
use verispace_common::Action;
use verispace_sim::{expert, EnvConfig, Episode, Task, Variant};

/// Per-selector sums over steps.
#[derive(Default, Clone, Copy)]
struct Tally {
    /// Normalised RMSE to the expert (the training label).
    label: f64,
    /// Steps whose gripper command disagrees with the expert's.
    gripper_wrong: f64,
    /// Of those, the steps that close the gripper where the expert keeps it open.
    closes_early: f64,
    /// Translation error, centimetres.
    translation_cm: f64,
}

impl Tally {
    fn add(&mut self, a: &Action, e: &Action, distance: f32, weight: f64) {
        self.label += distance as f64 * weight;
        // The gripper command is the target opening: 1 open, 0 closed.
        let (open, expert_open) = (a.0[GRIPPER] > 0.5, e.0[GRIPPER] > 0.5);
        self.gripper_wrong += (open != expert_open) as u8 as f64 * weight;
        self.closes_early += (!open && expert_open) as u8 as f64 * weight;
        let t: f32 = (0..3)
            .map(|d| (a.0[d] - e.0[d]).powi(2))
            .sum::<f32>()
            .sqrt();
        self.translation_cm += t as f64 * 100.0 * weight;
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        args.len() == 6 || args.len() == 7,
        "usage: selection_quality POLICY VERIFIER K TAU EPISODES [none|greedy|majority]"
    );
    let gate = args.get(6).map(String::as_str).unwrap_or("none");
    anyhow::ensure!(
        ["none", "greedy", "majority"].contains(&gate),
        "GATE is none, greedy or majority, not {gate}"
    );
    let device = candle_core::Device::Cpu;
    let policy = verispace_nn::policy::load_checkpoint(std::path::Path::new(&args[1]), &device)?;
    let verifier =
        verispace_verifier::model::checkpoint::load(std::path::Path::new(&args[2]), &device)?;
    let k: usize = args[3].parse()?;
    let tau: f32 = args[4].parse()?;
    let episodes: u64 = args[5].parse()?;
    let stats = policy.action_tokenizer().stats().clone();
    let label_dims = verispace_cli::train::DEFAULT_LABEL_DIMS;
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let names = ["greedy", "random", "verifier", "oracle"];
    println!(
        "{:8} {:>9} {:>5} | {}",
        "task",
        "successes",
        "steps",
        names
            .iter()
            .map(|n| format!("{n:>8}: label grip% (closes) cm"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    for task in Task::ALL {
        let (mut successes, mut steps) = (0, 0usize);
        let mut tallies = [Tally::default(); 4];
        let mut oracle_rank_sum = 0usize;
        // Where the verifier's choice closes the gripper against the expert with nothing
        // held: the end effector's offset from the source object, (xy, height) in cm.
        let mut early_closes: Vec<(f32, f32)> = Vec::new();
        for seed in EVAL_FIRST_SEED..EVAL_FIRST_SEED + episodes {
            let mut ep = Episode::new(task, Variant::Nominal, seed, &EnvConfig::default());
            let mut step = 0u64;
            while !ep.done() {
                let frame = ep.render();
                let input =
                    policy.input(&frame.rgb, frame.width, frame.height, task.instruction())?;
                let greedy = policy.greedy(&input)?;
                let candidates = policy.sample(&input, k, tau, &mut rng)?;
                let observation = ep.observation("selection", &frame, step);
                let prefix = verifier.encode_prefix(&observation)?;
                let scores = verifier.score(&prefix, &candidates)?.scores;
                let e = expert::act(ep.world());
                let distance = |a: &Action| normalised_rmse(a, &e, &stats, &label_dims);
                let distances: Vec<f32> = candidates.iter().map(distance).collect();
                let argmax = |v: &[f32], sign: f32| {
                    (0..v.len())
                        .max_by(|&a, &b| (sign * v[a]).total_cmp(&(sign * v[b])))
                        .expect("k >= 1")
                };
                let chosen = match gate {
                    "greedy" => {
                        let agrees = |c: &Action| gripper_open(c) == gripper_open(&greedy);
                        let any = candidates.iter().any(agrees);
                        let gated: Vec<f32> = candidates
                            .iter()
                            .zip(&scores)
                            .map(|(c, &s)| if any && !agrees(c) { f32::MIN } else { s })
                            .collect();
                        argmax(&gated, 1.0)
                    }
                    "majority" => {
                        let scores: Vec<Option<f32>> = scores.iter().copied().map(Some).collect();
                        Selector::new(Selection::GripperMajority, None)
                            .expect("gripper-majority needs nothing")
                            .select(&candidates, &scores)
                            .expect("every candidate is scored")
                    }
                    _ => argmax(&scores, 1.0),
                };
                let privileged = ep.privileged();
                if candidates[chosen].0[GRIPPER] <= 0.5
                    && e.0[GRIPPER] > 0.5
                    && privileged.held.is_none()
                {
                    let ee = ep.robot_state().ee_position;
                    let source = privileged.poses[0];
                    let xy = ((ee[0] - source[0]).powi(2) + (ee[1] - source[1]).powi(2)).sqrt();
                    early_closes.push((100.0 * xy, 100.0 * (ee[2] - source[2])));
                }
                let best = argmax(&distances, -1.0);
                // How many candidates the oracle would rank above the verifier's choice.
                oracle_rank_sum += distances.iter().filter(|&&d| d < distances[chosen]).count();
                tallies[0].add(&greedy, &e, distance(&greedy), 1.0);
                for (c, &d) in candidates.iter().zip(&distances) {
                    tallies[1].add(c, &e, d, 1.0 / k as f64);
                }
                tallies[2].add(&candidates[chosen], &e, distances[chosen], 1.0);
                tallies[3].add(&candidates[best], &e, distances[best], 1.0);
                ep.step(&candidates[chosen]);
                step += 1;
                steps += 1;
            }
            successes += ep.success() as usize;
        }
        let n = steps.max(1) as f64;
        let median = |mut v: Vec<f32>| {
            v.sort_by(f32::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(f32::NAN)
        };
        println!(
            "{:8} the verifier closes early with nothing held at {} steps: median offset from the source {:.1} cm in xy, {:.1} cm in height; {} of them within 2 cm in xy",
            task.slug(),
            early_closes.len(),
            median(early_closes.iter().map(|c| c.0).collect()),
            median(early_closes.iter().map(|c| c.1).collect()),
            early_closes.iter().filter(|c| c.0 < 2.0).count()
        );
        println!(
            "{:8} {:>5}/{:<3} {:>5} | {} | oracle rank of the choice {:.2}",
            task.slug(),
            successes,
            episodes,
            steps,
            tallies
                .iter()
                .map(|t| format!(
                    "{:>8.3} {:>5.1} ({:>4.1}) {:>4.2}",
                    t.label / n,
                    100.0 * t.gripper_wrong / n,
                    100.0 * t.closes_early / n,
                    t.translation_cm / n
                ))
                .collect::<Vec<_>>()
                .join(" | "),
            oracle_rank_sum as f64 / n
        );
    }
    Ok(())
}
