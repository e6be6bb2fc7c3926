//! `dualpath`: the command-line front of the dual-process driving planner.
//!
//! Each subcommand lives in its own module under `src/commands/`; this file only
//! declares them and dispatches.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use dualpath_cli::commands;

/// Dual-process vision-language driving planner: runtime, gates and tooling.
#[derive(Debug, Parser)]
#[command(name = "dualpath", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Validate S-CoT outputs against the nine traffic rules (scot.md section 4).
    Validate(commands::validate::Args),
    /// Score predictions against labels (scot.md section 5).
    Eval(commands::eval::Args),
    /// Verifiable GRPO rewards of completions against labels (docs/rewards.md).
    Reward(commands::reward::Args),
    /// Qwen3-VL image preprocessing: an image to `pixel_values` + `image_grid_thw`.
    Preprocess(commands::preprocess::Args),
    /// Run a Qwen3-VL checkpoint's vision tower: embeddings + DeepStack levels.
    Encode(commands::encode::Args),
    /// One causal prefill of a Qwen3-VL checkpoint over token ids: logits.
    Forward(commands::forward::Args),
    /// Qwen3-VL checkpoints: `model init` writes a random one.
    Model(commands::model::Args),
    /// The scene-complexity Arbiter: `init` writes a random one, `score` runs it, `train` fits
    /// it on a feature dump (risk-weighted loss), `calibrate` chooses tau.
    Arbiter(commands::arbiter::Args),
    /// Feature dumps for Arbiter training: `features dump` writes the M maps (and the fast
    /// decoder's answer) of every frame of a scenes folder to safetensors shards, resumably.
    Features(commands::features::Args),
    /// Generate a synthetic dataset: images, masks, depth, priors, ground truth (docs/world.md).
    Datagen(commands::datagen::Args),
    /// Run the data engine: facts, complexity labels, S-CoT annotation, splits, audit (docs/dataengine.md).
    Annotate(commands::annotate::Args),
    /// Action-anchored labels over the planner's own decoded facts: its environment, objects
    /// and lanes kept, the logged action's rationale written, rule breakers dropped.
    Reanchor(commands::reanchor::Args),
    /// Dense per-visual-token training targets of a dataset folder on the planner's token grid:
    /// class, light state, depth bin, ego path and motion per token (docs/dense-targets.md).
    Targets(commands::targets::Args),
    /// Rule-based baselines that `dualpath eval` scores (`idm-mobil`).
    Baseline(commands::baseline::Args),
    /// Run the planner on a replay folder: the stage processes under the supervisor (five;
    /// four with `[decoder] layout = "shared"`) or `--monolithic`, decisions.jsonl +
    /// summary.json (docs/pipeline.md).
    Run(commands::run::Args),
    /// Serve camera frames live until SIGTERM: the same stages and supervisor as `run`, frames
    /// in over iceoryx2 (`dualpath/<instance>/frames`), decisions out
    /// (`dualpath/<instance>/decisions`); docs/serve.md.
    Serve(commands::serve::Args),
}

fn main() -> ExitCode {
    commands::init_tracing();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Validate(args) => commands::validate::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Reward(args) => commands::reward::run(args),
        Command::Preprocess(args) => commands::preprocess::run(args),
        Command::Encode(args) => commands::encode::run(args),
        Command::Forward(args) => commands::forward::run(args),
        Command::Model(args) => commands::model::run(args),
        Command::Arbiter(args) => commands::arbiter::run(args),
        Command::Features(args) => commands::features::run(args),
        Command::Datagen(args) => commands::datagen::run(args),
        Command::Annotate(args) => commands::annotate::run(args),
        Command::Reanchor(args) => commands::reanchor::run(args),
        Command::Targets(args) => commands::targets::run(args),
        Command::Baseline(args) => commands::baseline::run(args),
        Command::Run(args) => commands::run::run(args),
        Command::Serve(args) => commands::serve::run(args),
    };
    match result {
        Ok(code) => code,
        Err(err) => {
            eprintln!("dualpath: error: {err:#}");
            ExitCode::from(2)
        }
    }
}
