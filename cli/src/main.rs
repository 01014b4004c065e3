//! `verispace`: the umbrella command.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use clap::{Parser, Subcommand};
use verispace_cli::bench::{self, instruments};
use verispace_common::config::{self, ConfigArgs};

#[derive(Parser)]
#[command(
    version,
    about = "VeriSpace: test-time 3D-aware verification of robot policy actions"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a zenoh router from a zenohd JSON5 configuration (for machines without zenohd).
    Router {
        /// A zenohd JSON5 configuration file, e.g. deploy/zenohd.json5.
        #[arg(long, short = 'c')]
        config: Option<PathBuf>,
        /// Listen endpoints overriding the file's, e.g. tcp/0.0.0.0:7447.
        #[arg(long)]
        listen: Vec<String>,
    },
    /// Train the tiny configuration's tokenizer and write its tokenizer.json.
    BuildTokenizer {
        /// Where to write it.
        #[arg(long, default_value = "models/tiny/tokenizer.json")]
        out: PathBuf,
        /// Byte-level BPE vocabulary size before the 256 action tokens.
        #[arg(long, default_value_t = verispace_verifier::model::text::TINY_BPE_VOCAB)]
        bpe_vocab: usize,
    },
    /// Write scripted-expert demonstrations from the simulator, one HDF5 file per task in the
    /// robomimic/LIBERO layout.
    Collect {
        /// Tasks, comma-separated (carrot, eggplant, stack, spoon).
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "carrot,eggplant,stack,spoon"
        )]
        tasks: Vec<verispace_sim::Task>,
        /// Successful demonstrations per task.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Seed of each task's first episode.
        #[arg(long, default_value_t = 0)]
        first_seed: u64,
        /// Output directory.
        #[arg(long, default_value = "data/sim")]
        out: PathBuf,
        /// Noise on the executed translation, metres (the recorded action stays the expert's).
        #[arg(long, default_value_t = 0.005)]
        noise: f32,
        /// A base policy checkpoint that drives a share of the steps while the expert labels
        /// them (DAgger); episodes are then kept whether or not they succeed.
        #[arg(long)]
        dagger_policy: Option<PathBuf>,
        /// Probability that a step executes the `--dagger-policy`'s action.
        #[arg(long, default_value_t = 0.5)]
        dagger_share: f32,
        /// Sampling temperature of the `--dagger-policy`'s action; 0 is its greedy action.
        #[arg(long, default_value_t = 0.0)]
        dagger_temperature: f32,
    },
    /// Train the base policy by behaviour cloning on demonstrations (HDF5), with checkpoints
    /// and resume.
    TrainPolicy(verispace_cli::train_policy::TrainPolicyOptions),
    /// Train the VeriSpace verifier (or an ablation, `--variant`) on preference pairs from
    /// the base policy's samples, with SGAR annotations, checkpoints and resume.
    Train(verispace_cli::train::TrainOptions),
    /// Run the whole system on this machine (router, sampler with the shipped base policy,
    /// verifier replicas with the shipped checkpoint, coordinator, simulated robot) and
    /// compare base and VeriSpace success on the four tasks.
    Demo(verispace_cli::demo::DemoOptions),
    /// Measure the paper's tables on the embedded tasks (main, k-scaling, ablations,
    /// out-of-distribution), with 95 % intervals; writes JSON, Markdown and a PNG.
    Eval(verispace_cli::eval::EvalOptions),
    /// Benchmarks that run the real processes.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
    /// A fixed-cost instrument process for the benchmarks (not for deployments).
    #[command(hide = true)]
    BenchInstrument {
        #[command(subcommand)]
        which: InstrumentCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The fabric's overhead and parallel efficiency with fixed-cost instruments.
    Fabric {
        /// Print one JSON object per configuration.
        #[arg(long)]
        json: bool,
        /// Measured steps per configuration.
        #[arg(long, default_value_t = 200)]
        steps: usize,
        /// Candidate counts, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,8,32")]
        k: Vec<u32>,
        /// Replica counts, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
        replicas: Vec<usize>,
    },
    /// Prefix-shared scoring of k candidates with the tiny VeriSpace model on the CPU.
    Verifier {
        /// Print one JSON object per k.
        #[arg(long)]
        json: bool,
        /// Candidate counts, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,2,4,8,16,32")]
        k: Vec<usize>,
        /// Repetitions per k (medians are reported).
        #[arg(long, default_value_t = 15)]
        reps: usize,
        /// The tiny tokenizer.
        #[arg(long, default_value = "models/tiny/tokenizer.json")]
        tokenizer: PathBuf,
    },
    /// The simulator's rendering and physics speed, and the scripted expert's success.
    Sim {
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
        /// Expert episodes per task.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// The base policy checkpoint to evaluate greedily.
        #[arg(long, default_value = verispace_sampler::native::DEFAULT_CHECKPOINT)]
        policy: PathBuf,
        /// Base policy episodes per task (0 skips the base policy).
        #[arg(long, default_value_t = 25)]
        policy_episodes: usize,
        /// The first seed of the base policy's episodes: the evaluation seeds by default;
        /// 500000 for the validation seeds that choose among checkpoints.
        #[arg(long, default_value_t = bench::sim::EVAL_FIRST_SEED)]
        policy_first_seed: u64,
    },
}

#[derive(Subcommand)]
enum InstrumentCommand {
    /// The real sampler around a fixed-cost policy.
    Sampler {
        #[command(flatten)]
        config: ConfigArgs,
        #[arg(long)]
        cost_ms: f64,
    },
    /// A real replica around a fixed-cost scorer.
    Scorer {
        #[command(flatten)]
        config: ConfigArgs,
        #[arg(long)]
        scene_ms: f64,
        #[arg(long)]
        per_candidate_ms: f64,
    },
    /// A queryable answering every query with one byte, for the zenoh round-trip floor.
    Echo {
        #[command(flatten)]
        config: ConfigArgs,
    },
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    verispace_common::telemetry::init_tracing();
    match Cli::parse().command {
        Command::Router { config, listen } => {
            verispace_cli::router::run(
                config.as_deref(),
                &listen,
                verispace_common::telemetry::shutdown_on_signal(),
            )
            .await
        }
        Command::Bench {
            which:
                BenchCommand::Fabric {
                    json,
                    steps,
                    k,
                    replicas,
                },
        } => {
            let options = bench::fabric::Options {
                ks: k,
                replicas,
                steps,
            };
            if !json {
                println!(
                    "{:>4} {:>8} {:>6} {:>8} {:>8} {:>8} {:>9} {:>9} {:>10} {:>9}",
                    "k",
                    "replicas",
                    "steps",
                    "p50_ms",
                    "p99_ms",
                    "ideal_ms",
                    "p50_over",
                    "p99_over",
                    "efficiency",
                    "floor_p50"
                );
            }
            bench::fabric::run(&options, |r| {
                if json {
                    println!("{}", serde_json::to_string(r).expect("row serialises"));
                } else {
                    println!(
                        "{:>4} {:>8} {:>6} {:>8.2} {:>8.2} {:>8.2} {:>9.3} {:>9.3} {:>10.3} {:>9.3}",
                        r.k, r.replicas, r.steps, r.p50_ms, r.p99_ms, r.ideal_ms, r.p50_overhead_ms, r.p99_overhead_ms, r.parallel_efficiency, r.floor_p50_ms
                    );
                }
            })
            .await?;
            Ok(())
        }
        Command::Bench {
            which:
                BenchCommand::Verifier {
                    json,
                    k,
                    reps,
                    tokenizer,
                },
        } => {
            if !json {
                println!(
                    "{:>4} {:>10} {:>10} {:>12} {:>8}",
                    "k", "prefix_ms", "shared_ms", "unshared_ms", "threads"
                );
            }
            tokio::task::block_in_place(|| {
                bench::verifier::run(&tokenizer, &k, reps, |r| {
                    if json {
                        println!("{}", serde_json::to_string(r).expect("row serialises"));
                    } else {
                        println!(
                            "{:>4} {:>10.2} {:>10.2} {:>12.2} {:>8}",
                            r.k, r.prefix_ms, r.shared_ms, r.unshared_ms, r.threads
                        );
                    }
                })
            })?;
            Ok(())
        }
        Command::Bench {
            which:
                BenchCommand::Sim {
                    json,
                    episodes,
                    policy,
                    policy_episodes,
                    policy_first_seed,
                },
        } => {
            let env = verispace_sim::EnvConfig::default();
            let report = tokio::task::block_in_place(|| -> anyhow::Result<_> {
                let mut report = bench::sim::run(episodes, &env);
                if policy_episodes == 0 {
                    // Nothing measured: the report leaves the base policy out.
                } else if policy.join("config.json").exists() {
                    let model =
                        verispace_nn::policy::load_checkpoint(&policy, &candle_core::Device::Cpu)?;
                    let success = bench::sim::policy_success(
                        &model,
                        policy_episodes,
                        policy_first_seed,
                        &env,
                        |task, seed, ok| tracing::info!(%task, seed, ok, "base policy episode"),
                    )?;
                    report.set_base(policy_episodes, policy_first_seed, success);
                } else {
                    tracing::warn!(
                        policy = %policy.display(),
                        "no base policy checkpoint there; its greedy success is not measured \
                         (train one with `verispace train-policy`)"
                    );
                }
                Ok(report)
            })?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "{}x{}: render {:.0} fps, physics {:.0} steps/s, control loop {:.0} steps/s",
                    report.width,
                    report.height,
                    report.render_fps,
                    report.physics_steps_per_s,
                    report.control_steps_per_s
                );
                for (task, rate) in &report.expert_success {
                    println!(
                        "expert {task}: {:.0} % of {}",
                        rate * 100.0,
                        report.expert_episodes
                    );
                }
                for (task, rate) in report.base_greedy_success.iter().flatten() {
                    println!(
                        "base policy (greedy) {task}: {:.0} % of {policy_episodes}",
                        rate * 100.0
                    );
                }
                if let Some(average) = report.base_greedy_average {
                    println!("base policy (greedy) average: {:.1} %", average * 100.0);
                }
            }
            Ok(())
        }
        Command::Collect {
            tasks,
            episodes,
            first_seed,
            out,
            noise,
            dagger_policy,
            dagger_share,
            dagger_temperature,
        } => {
            anyhow::ensure!(
                (0.0..=1.0).contains(&dagger_share),
                "--dagger-share must be within 0..=1, got {dagger_share}"
            );
            verispace_cli::collect::check_dagger_temperature(dagger_temperature)?;
            let dagger = match dagger_policy {
                Some(path) => Some(verispace_cli::collect::Dagger {
                    policy: verispace_nn::policy::load_checkpoint(
                        &path,
                        &candle_core::Device::Cpu,
                    )?,
                    share: dagger_share,
                    temperature: dagger_temperature,
                    chooser: None,
                }),
                None => None,
            };
            let options = verispace_cli::collect::CollectOptions {
                tasks,
                episodes,
                first_seed,
                out_dir: out,
                noise,
                env: verispace_sim::EnvConfig::default(),
                dagger,
                progress: true,
            };
            let summary =
                tokio::task::block_in_place(|| verispace_cli::collect::collect(&options))?;
            println!("{}", serde_json::to_string(&summary)?);
            Ok(())
        }
        Command::TrainPolicy(options) => {
            let report = tokio::task::block_in_place(|| {
                verispace_cli::train_policy::train_policy(&options)
            })?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Command::Train(options) => {
            let report = tokio::task::block_in_place(|| verispace_cli::train::train(&options))?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Command::Demo(options) => {
            let report = verispace_cli::demo::demo(
                &options,
                verispace_common::telemetry::shutdown_on_signal(),
            )
            .await?;
            println!("\n{}", report.table());
            println!("all processes stopped");
            Ok(())
        }
        Command::Eval(options) => {
            let report = tokio::task::block_in_place(|| verispace_cli::eval::eval(&options))?;
            print!("{}", report.markdown(&options.tasks));
            Ok(())
        }
        Command::BenchInstrument { which } => run_instrument(which).await,
        Command::BuildTokenizer { out, bpe_vocab } => {
            let tok = verispace_verifier::model::text::build_tiny_tokenizer(bpe_vocab)?;
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir)?;
            }
            std::fs::write(&out, tok.to_json()? + "\n")?;
            println!(
                "wrote {} ({} ids, the last 256 are action tokens)",
                out.display(),
                tok.vocab_size()
            );
            Ok(())
        }
    }
}

async fn run_instrument(which: InstrumentCommand) -> anyhow::Result<()> {
    let ms = |v: f64| Duration::from_secs_f64(v / 1e3);
    match which {
        InstrumentCommand::Sampler { config, cost_ms } => {
            let config: verispace_sampler::Config = config::load(&config, "VERISPACE_SAMPLER_")?;
            let policy = Arc::new(instruments::FixedCostPolicy { cost: ms(cost_ms) });
            verispace_sampler::run(
                config,
                policy,
                verispace_common::telemetry::shutdown_on_signal(),
            )
            .await?;
        }
        InstrumentCommand::Scorer {
            config,
            scene_ms,
            per_candidate_ms,
        } => {
            let config: verispace_verifier::Config = config::load(&config, "VERISPACE_VERIFIER_")?;
            let scorer = instruments::FixedCostScorer {
                scene_cost: ms(scene_ms),
                per_candidate: ms(per_candidate_ms),
            };
            verispace_verifier::run(
                config,
                move || Ok(scorer),
                verispace_common::telemetry::shutdown_on_signal(),
            )
            .await?;
        }
        InstrumentCommand::Echo { config } => {
            // The echo reuses the sampler's configuration shape for its zenoh and HTTP settings.
            let config: verispace_sampler::Config = config::load(&config, "VERISPACE_SAMPLER_")?;
            instruments::run_echo(
                &config.zenoh,
                config.http_addr,
                bench::fabric::ECHO_KEY,
                verispace_common::telemetry::shutdown_on_signal(),
            )
            .await?;
        }
    }
    Ok(())
}
