//! `dualpath model init --preset tiny|small|mid|2b|4b --out DIR [--seed N]`: writes a random
//! Qwen3-VL checkpoint in Hugging Face's format and tensor naming.

use std::path::PathBuf;
use std::process::ExitCode;

use dualpath_qwen3vl::{init_checkpoint, Preset};

/// Arguments of `dualpath model`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// What to do.
    #[command(subcommand)]
    pub action: Action,
}

/// `dualpath model` actions.
#[derive(Debug, clap::Subcommand)]
pub enum Action {
    /// Write a random checkpoint (config.json, model.safetensors, tokenizer.json, ...).
    #[command(after_help = "Example:\n  dualpath model init --preset tiny --out ckpt/")]
    Init {
        /// tiny (tests, the shipped planner), small (tiny's depths, text 128 and vision 96 wide),
        /// mid (benchmarks), 2b or 4b (real shapes; large).
        #[arg(long)]
        preset: String,
        /// Output folder (created).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the random weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    match args.action {
        Action::Init { preset, out, seed } => {
            let p: Preset = preset.parse()?;
            let cfg = init_checkpoint(p, &out, seed)?;
            eprintln!(
                "model init: {preset} ({} text layers x {}, vision {} x {}) -> {}",
                cfg.text_config.num_hidden_layers,
                cfg.text_config.hidden_size,
                cfg.vision_config.depth,
                cfg.vision_config.hidden_size,
                out.display()
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
