//! `dualpath baseline idm-mobil`: the paper's rule-based row. Plans every frame
//! from its object list (`world.jsonl`) with IDM+MOBIL under constant-velocity
//! prediction (no knowledge of what agents or lights will do next) and writes
//! fast-path predictions that `dualpath eval` scores.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use dualpath_world::dataset::{SceneLine, WorldLine};
use dualpath_world::sim::{constant_velocity_view, rollout, ActionThresholds, ExpertConfig, ExpertState};

/// The baselines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Baseline {
    /// IDM longitudinal + MOBIL lane changes on the object list.
    IdmMobil,
}

/// Arguments of `dualpath baseline`.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Example:\n  dualpath baseline idm-mobil --scenes examples/replay --out out/idm-mobil.jsonl\n  \
    dualpath eval --labels examples/replay/labels.jsonl --predictions out/idm-mobil.jsonl"
)]
pub struct Args {
    /// Which baseline.
    #[arg(value_enum)]
    pub baseline: Baseline,
    /// Dataset folder with scenes.jsonl and world.jsonl.
    #[arg(long)]
    pub scenes: PathBuf,
    /// Predictions file (`-` = standard output).
    #[arg(long, default_value = "-")]
    pub out: PathBuf,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let Baseline::IdmMobil = args.baseline;
    let (scenes, mut errors) =
        dualpath_dataengine::input::read_jsonl::<SceneLine>(&args.scenes.join("scenes.jsonl"))?;
    let (world, e) = dualpath_dataengine::input::read_jsonl::<WorldLine>(&args.scenes.join("world.jsonl"))?;
    errors.extend(e);
    for e in &errors {
        eprintln!("baseline: skipped: {e}");
    }
    let world: std::collections::HashMap<String, WorldLine> =
        world.into_iter().map(|(_, w, _)| (w.id.clone(), w)).collect();
    let mut out: Box<dyn Write> = if args.out.as_os_str() == "-" {
        Box::new(std::io::stdout().lock())
    } else {
        if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        }
        Box::new(std::io::BufWriter::new(
            std::fs::File::create(&args.out)
                .with_context(|| format!("cannot create {}", args.out.display()))?,
        ))
    };
    let (cfg, th) = (ExpertConfig::default(), ActionThresholds::default());
    let (mut written, mut missing) = (0usize, 0usize);
    for (line, scene, _) in &scenes {
        let Some(w) = world.get(&scene.id) else {
            eprintln!(
                "baseline: {}:{line}: no world.jsonl object list for `{}`",
                args.scenes.join("scenes.jsonl").display(),
                scene.id
            );
            missing += 1;
            continue;
        };
        let started = Instant::now();
        let view = constant_velocity_view(&w.scene);
        let (plan, _, _) = rollout(&view, &ExpertState::default(), &cfg, &th);
        let latency_ms = started.elapsed().as_secs_f64() * 1e3;
        let record = serde_json::json!({"id": scene.id, "route": "fast", "output": plan.action.to_string(), "latency_ms": latency_ms});
        writeln!(out, "{record}").context("cannot write predictions")?;
        written += 1;
    }
    out.flush().context("cannot write predictions")?;
    eprintln!(
        "baseline idm-mobil: {written} predictions, {missing} frames without an object list, {} bad lines",
        errors.len()
    );
    Ok(ExitCode::SUCCESS)
}
