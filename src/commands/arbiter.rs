//! `dualpath arbiter init --preset tiny|qwen3vl-4b --out DIR [--seed N]` writes a random
//! Arbiter folder; `dualpath arbiter score --model DIR --features FILE.safetensors ...`
//! prints P_complex for each features file (as `dualpath encode` writes them), one JSON
//! line each.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use dualpath_arbiter::candle_core::Device;
use dualpath_arbiter::{Arbiter, ArbiterConfig, FeatureMaps};

/// Arguments of `dualpath arbiter`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// What to do.
    #[command(subcommand)]
    pub action: Action,
}

/// `dualpath arbiter` actions.
#[derive(Debug, clap::Subcommand)]
pub enum Action {
    /// Write a randomly initialised Arbiter (config.json + model.safetensors).
    #[command(after_help = "Example:\n  dualpath arbiter init --preset tiny --out arbiter/")]
    Init {
        /// tiny (reads the tiny Qwen3-VL's 64-wide features) or qwen3vl-4b (2560-wide).
        #[arg(long)]
        preset: String,
        /// Output folder (created).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the random weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Score feature files: prints {"features": FILE, "p_complex": P, "tokens": [..]} per file.
    #[command(
        after_help = "Example:\n  dualpath arbiter score --model arbiter/ --features f1.safetensors --features f2.safetensors"
    )]
    Score {
        /// Arbiter folder (config.json + model.safetensors).
        #[arg(long)]
        model: PathBuf,
        /// Features files holding the maps named in the config's `feature_names`
        /// (by default `embeds`, `deepstack_0..2`); repeat to score several frames in one batch.
        #[arg(long, required = true)]
        features: Vec<PathBuf>,
    },
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let device = Device::Cpu;
    match args.action {
        Action::Init { preset, out, seed } => {
            let cfg = ArbiterConfig::preset(&preset)?;
            let arbiter = Arbiter::init(cfg, seed, &device)?;
            arbiter.save(&out)?;
            let c = arbiter.config();
            eprintln!(
                "arbiter init: {preset} (K {}, depth {}, d_model {}, M {} x {}; {} parameters) -> {}",
                c.num_queries,
                c.depth,
                c.d_model,
                c.num_levels,
                c.feature_dim,
                arbiter.num_parameters(),
                out.display()
            );
        }
        Action::Score { model, features } => {
            let arbiter = Arbiter::load(&model, &device)
                .with_context(|| format!("cannot load Arbiter from {}", model.display()))?;
            let names = &arbiter.config().feature_names;
            let frames = features
                .iter()
                .map(|p| FeatureMaps::from_safetensors(p, names, &device))
                .collect::<Result<Vec<_>, _>>()?;
            let scores = arbiter.score_batch(&frames)?;
            for ((path, frame), p) in features.iter().zip(&frames).zip(scores) {
                let line = serde_json::json!({
                    "features": path.display().to_string(),
                    "p_complex": p,
                    "tokens": frame.tokens_per_level(),
                });
                println!("{line}");
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
